"""The Kalman loop's work set: every array :func:`magpipe.solvers.kf_track.kf_track` writes
per sample, by name, allocated once per batch by :func:`kf_work`.

The loop takes the set through :func:`magpipe.solvers.borrow.borrow_all`: borrowed views,
so neither passing ``w`` to an inlined step nor handing ``w.lc`` to a kernel counts a
reference.  Shapes: C channels, S sensors; NX_MAX, NM_MAX from :mod:`.kf_state`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..field.fixed_heading import heading_work
from ..field.kernels import workspace
from .kf_state import NM_MAX, NX_MAX

__all__ = ["KfWork", "kf_work"]


class KfWork(NamedTuple):
    """Work arrays of the Kalman loop (float64 unless said; contents are scratch)."""

    x: np.ndarray  # (NX_MAX,) the state
    p: np.ndarray  # (NX_MAX, NX_MAX) its covariance
    x0: np.ndarray  # (NX_MAX,) the prediction, while hypotheses are tried
    p0: np.ndarray  # (NX_MAX, NX_MAX) its covariance
    xl: np.ndarray  # (NX_MAX,) the last linearization point (iterated EKF)
    pm: np.ndarray  # (NX_MAX, NX_MAX) the hypothesis' prior covariance
    dx: np.ndarray  # (NX_MAX,) the update's step
    inv_var: np.ndarray  # (C,) 1 / V^2 of each channel for this sample
    var: np.ndarray  # (C,) V^2: 1 / inv_var (inf where a channel weighs nothing)
    avail: np.ndarray  # (C,) bool: finite readings of channels that weigh
    use: np.ndarray  # (C,) bool: channels of the update or fix
    keep: np.ndarray  # (C,) bool: a fix's channels before it dropped outliers
    pose3: np.ndarray  # (3,) the pose the model is evaluated at
    h0: np.ndarray  # (C,) readings of the model (at the linearization point, the centre)
    hmat: np.ndarray  # (C, NM_MAX) their Jacobian in the state's pose and gains
    jac: np.ndarray  # (C, 3) the model's Jacobian in the pose (of the X part with gains)
    hx: np.ndarray  # (C,) the X part of the readings (gains)
    hy: np.ndarray  # (C,) the Y part
    jy: np.ndarray  # (C, 3) the Y part's Jacobian
    hs: np.ndarray  # (C,) readings of a posterior
    hms: np.ndarray  # (C, NM_MAX) their Jacobian
    outside: np.ndarray  # (S,) int64: sensors outside their residual map
    wsk: np.ndarray  # the field kernel's workspace
    yhat: np.ndarray  # (C,) predicted readings
    syy: np.ndarray  # (C, C) their covariance (without R)
    pxy: np.ndarray  # (NX_MAX, C) the state-readings cross-covariance
    lc: np.ndarray  # (NX_MAX, NX_MAX) the sigma points' square root
    pt: np.ndarray  # (NX_MAX, NX_MAX) a permuted covariance
    lt: np.ndarray  # (NX_MAX, NX_MAX) its factor
    sp: np.ndarray  # (2 NM_MAX, 3) the sigma points' poses
    ys: np.ndarray  # (2 NM_MAX, C) readings at the sigma points
    hxs: np.ndarray  # (2 NM_MAX, C) their X parts (gains)
    hys: np.ndarray  # (2 NM_MAX, C) their Y parts
    h_row: np.ndarray  # (C,) one point's readings
    hw: np.ndarray  # per-heading matrices (dof 2), else empty: the general kernel
    idx: np.ndarray  # (C,) int64: the update's channels
    su: np.ndarray  # (C, C) S = Syy + R over them
    lsu: np.ndarray  # (C, C) chol S
    dinv: np.ndarray  # (C,) 1 / diag(chol S)
    white: np.ndarray  # (C,) the whitened innovation chol(S)^-1 nu
    zbuf: np.ndarray  # (C,) scratch
    q3: np.ndarray  # (NX_MAX, 6) scratch of the nominal update
    kg: np.ndarray  # (NX_MAX, max(C, 3)) the gain
    amat: np.ndarray  # (NX_MAX, NX_MAX) I - K H
    tmat: np.ndarray  # (NX_MAX, NX_MAX) scratch products
    lp: np.ndarray  # (NX_MAX, NX_MAX) the factor of a repaired covariance
    brow: np.ndarray  # (max(C, 3),) a row of P
    pose: np.ndarray  # (3,) a global fix
    cov: np.ndarray  # (3, 3) its covariance
    coef_g: np.ndarray  # the model's coefficients at the estimated gains (a fix with gains)
    zs: np.ndarray  # (3, 3) innovation covariance of a fix as a pose measurement
    lz: np.ndarray  # (3, 3) its factor
    zb: np.ndarray  # (3,) its innovation
    pose_out: np.ndarray  # (3,) the pose that decides which sensors are outside their maps
    h_out: np.ndarray  # (C,) the model there
    j_out: np.ndarray  # (C, 3)
    o_out: np.ndarray  # (S,) int64
    ws_out: np.ndarray  # its field workspace


@njit(cache=True)
def kf_work(m, n_ch, dof):
    """The work set of :func:`magpipe.solvers.kf_track.kf_track` for the model ``m``
    (ModelArrays), ``n_ch`` channels and ``dof`` (the caller holds it for the call)."""
    n_s = m[0].shape[0]
    hmax = m[7]
    nk = max(n_ch, 3)
    # a 2-DOF run holds theta: the UKF's readings through the per-heading matrices
    hw = heading_work(n_ch, hmax) if dof == 2 else np.zeros(0)
    return KfWork(
        np.zeros(NX_MAX),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros(NX_MAX),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros(NX_MAX),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros(NX_MAX),
        np.zeros(n_ch),
        np.zeros(n_ch),
        np.zeros(n_ch, dtype=np.bool_),
        np.zeros(n_ch, dtype=np.bool_),
        np.zeros(n_ch, dtype=np.bool_),
        np.zeros(3),
        np.zeros(n_ch),
        np.zeros((n_ch, NM_MAX)),
        np.zeros((n_ch, 3)),
        np.zeros(n_ch),
        np.zeros(n_ch),
        np.zeros((n_ch, 3)),
        np.zeros(n_ch),
        np.zeros((n_ch, NM_MAX)),
        np.zeros(n_s, dtype=np.int64),
        workspace(n_s, hmax),
        np.zeros(n_ch),
        np.zeros((n_ch, n_ch)),
        np.zeros((NX_MAX, n_ch)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros((2 * NM_MAX, 3)),
        np.zeros((2 * NM_MAX, n_ch)),
        np.zeros((2 * NM_MAX, n_ch)),
        np.zeros((2 * NM_MAX, n_ch)),
        np.zeros(n_ch),
        hw,
        np.zeros(n_ch, dtype=np.int64),
        np.zeros((n_ch, n_ch)),
        np.zeros((n_ch, n_ch)),
        np.zeros(n_ch),
        np.zeros(n_ch),
        np.zeros(n_ch),
        np.zeros((NX_MAX, 6)),
        np.zeros((NX_MAX, nk)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros((NX_MAX, NX_MAX)),
        np.zeros(nk),
        np.zeros(3),
        np.zeros((3, 3)),
        m[2].copy(),
        np.zeros((3, 3)),
        np.zeros((3, 3)),
        np.zeros(3),
        np.zeros(3),
        np.zeros(n_ch),
        np.zeros((n_ch, 3)),
        np.zeros(n_s, dtype=np.int64),
        workspace(n_s, hmax),
    )
