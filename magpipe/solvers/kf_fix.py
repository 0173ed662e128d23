"""The Kalman filters' global fix: one sample solved on its own, at the start, after a gap
the prediction cannot bridge, on lost lock (acquisition, Gauss-Newton, outlier channels
dropped, the covariance from the information)."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..field.kernels import predict_m
from . import common as C
from .common import acquire_ws, gauss_newton_ws, lattice_fold, normal_equations
from .linalg import chol_psd, chol_solve

__all__ = ["global_fix", "max_drop"]


@njit(cache=True)
def global_fix(v, n_use, cx, cy, st, m, w, decide_mm):
    """Solve one sample globally around (cx, cy) mm: ``w.pose`` (3,) and its covariance
    ``w.cov`` (dof, dof), at the model's readings ``w.h0`` and Jacobian ``w.jac`` there.

    Global search over one pitch, folded by the readings' symmetry lattice onto the cell
    nearest (cx, cy) (of look-alikes, the nearest: :func:`acquire_ws`), then Gauss-Newton.
    The covariance is the inverse information scaled by the reduced chi-square where the
    fit is worse than the noise (model error).  A misfit explained by single channels
    drops them (worst first).  Returns (cost, ambiguous, iterations, channels used,
    channels dropped); ``w.use`` is updated.
    """
    inv_var = w.inv_var
    use = w.use
    h = w.h0
    jac = w.jac
    outside = w.outside
    pose = w.pose
    cov = w.cov
    keep = w.keep
    ws = w.wsk
    dof = int(st[C.S_DOF])
    pitch = st[C.S_PITCH]
    gate = st[C.S_RES_GATE]
    ogate = st[C.S_OUTLIER_GATE]
    min_ch = int(st[C.S_MIN_CHANNELS])
    max_iter = int(st[C.S_MAX_ITER])
    huber = st[C.S_HUBER]
    cost, amb = acquire_ws(
        v,
        inv_var,
        use,
        dof,
        st[C.S_THETA_FIXED],
        cx,
        cy,
        st[C.S_THETA_RANGE],
        int(st[C.S_ACQ_GRID]),
        st,
        huber,
        m,
        h,
        jac,
        outside,
        pose,
        ws,
        decide_mm,
    )
    cost, iters, _ = gauss_newton_ws(
        v, inv_var, use, pose, dof, max_iter, st[C.S_TOL_MM], huber, m, h, jac, outside, ws
    )
    n_ch = v.shape[0]
    for c in range(n_ch):
        keep[c] = use[c]
    n0 = n_use
    c0 = cost
    p0x = pose[0]
    p0y = pose[1]
    p0t = pose[2]
    n_min = max(min_ch, n_use - max_drop(n_use, dof))
    while n_use > n_min and cost / max(n_use - dof, 1) > gate:
        worst = -1
        zmax = ogate
        for c in range(n_ch):
            if use[c]:
                z = abs(v[c] - h[c]) * np.sqrt(inv_var[c])
                if z > zmax:
                    zmax = z
                    worst = c
        if worst < 0:
            break
        use[worst] = False
        n_use -= 1
        cost, it2, _ = gauss_newton_ws(
            v, inv_var, use, pose, dof, max_iter, st[C.S_TOL_MM], huber, m, h, jac, outside, ws
        )
        iters += it2
    if n_use < n0 and cost / max(n_use - dof, 1) > gate:  # dropping did not explain it
        for c in range(n_ch):
            use[c] = keep[c]
        n_use = n0
        cost = c0
        pose[0] = p0x
        pose[1] = p0y
        pose[2] = p0t
    sx, sy = lattice_fold(pose[0] - cx, pose[1] - cy, st)
    pose[0] -= sx
    pose[1] -= sy
    predict_m(pose, m, h, jac, outside, ws)
    _, a, _ = normal_equations(v, h, jac, inv_var, use, dof, 0.0)
    scale = max(1.0, cost / max(n_use - dof, 1))
    info = np.zeros((3, 3))
    lf = np.zeros((3, 3))
    for i in range(dof):
        for j in range(dof):
            info[i, j] = a[i, j]
    e = np.zeros(3)
    col = np.zeros(3)
    if chol_psd(info, dof, lf) == 2:
        for i in range(dof):
            for j in range(dof):
                cov[i, j] = 0.0
            cov[i, i] = pitch * pitch if i < 2 else 1.0
    else:
        for j in range(dof):
            e[:] = 0.0
            e[j] = 1.0
            chol_solve(lf, dof, e, col)
            for i in range(dof):
                cov[i, j] = col[i] * scale
    return cost, amb, iters, n_use, n0 - n_use


@njit(cache=True)
def max_drop(n_use, dof):
    """Most outlier channels one sample may drop: more over the gate is a bad sample.

    Dropping down to dof + 1 channels would let a fit explain any readings.
    """
    return max(1, (n_use - dof - 1) // 2)
