"""ukf: the unscented Kalman filter's own maths, scaled sigma points (Van der Merwe), the patent's steps.

State ``[pose, (gains A B,) velocity]`` with the patent's identity dynamics for the
pose phases and gains extended by a constant-velocity model (the patent's state
``[A B X Y]`` is ``dof 2`` with ``estimate_amplitude``).  Steps I-V:

I.   the initial state and covariance come from a global fix of the first sample;
II.  sigma points ``x``, ``x +- sqrt(L + lambda) col_j(chol P)`` with
     ``lambda = alpha^2 (L + kappa) - L`` (alpha, beta, kappa from the settings);
III. the prediction of mean and covariance.  The process model is linear, so the
     sigma-point transform of step III equals ``F x`` and ``F P F^T + Q`` exactly;
     it is computed that way (same result, no model evaluations), and sigma points
     are drawn once per sample, for the update;
IV.  the update: the sigma points through the field model, ``y_hat``, ``P_yy + R``,
     ``P_xy``, ``K = P_xy P_yy^-1``, ``x += K (y - y_hat)``, ``P -= K P_yy K^T``;
V.   all channels of a sample in one pass (R is diagonal; the patent's loop over the
     sensors would redraw sigma points per channel for the same information).

Where the prediction is far wider than the update leaves it (its position variance over
twice the posterior's: a low sample rate, ~0.3 mm at 300 Hz with the default process noise),
the sigma points spread over the prediction see the field's curvature and take it for
noise; there the update is done again from the prediction, linearized at the UKF's
posterior (:func:`magpipe.solvers.kf_track._relinearize`).

Only the 2 dof + 1 sigma points that move the pose evaluate the field model: those of
the velocity columns read exactly as the centre, those of the gain columns reuse the
centre's X and Y parts (the sums are the full sigma-point sums).  With dof 3 the
square root is the Cholesky factor in the order (theta, x, y), a valid square root
that keeps the heading of the x and y columns' points at the centre's.

Covariances are symmetrized and factorized with a jittered Cholesky that falls
back to the diagonal, so a run never stops at a matrix that is not positive
definite.  The loop around (acquisition, outliers, gaps, lost lock) is shared with
the EKF in :mod:`magpipe.solvers.kf_track`; the solver itself is
:class:`magpipe.solvers.kalman.UKF`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..field.fixed_heading import predict_points_heading
from ..field.kernels import predict_points
from . import common as C
from .linalg import chol_try, repair_cov

__all__ = ["sigma_readings", "ukf_moments", "ukf_sigma_poses", "ukf_weights"]


@njit(cache=True)
def _perm(i, dof):
    """State index of row i of the sigma points' order: (theta, y, x, rest) or (y, x, rest)."""
    if i >= dof:
        return i
    return dof - 1 - i


@njit(cache=True)
def ukf_weights(st, nx):
    """The scaled sigma points' spread sqrt(L + lambda) and Van der Merwe weights (wm0, wc0, wi)."""
    alpha = st[C.S_UKF_ALPHA]
    lam = alpha * alpha * (nx + st[C.S_UKF_KAPPA]) - nx
    if nx + lam < 1e-6:  # a kappa below -L leaves no spread
        lam = 1e-6 - nx
    wm0 = lam / (nx + lam)
    return np.sqrt(nx + lam), wm0, wm0 + 1.0 - alpha * alpha + st[C.S_UKF_BETA], 0.5 / (nx + lam)


@njit(cache=True)
def ukf_sigma_poses(x, p, dof, nx, spread, theta_fixed, permute, lc, pt, lt, sp):
    """UKF step II: the scaled sigma points' square root ``lc`` and the poses to evaluate.

    ``sp[:2 dof]`` gets the points of the pose columns, ``sp[2 dof]`` the centre
    (``spread`` from :func:`ukf_weights`).  With ``permute`` the square root is taken in
    the order (theta, y, x): the lower factor's last pose column moves x alone, so its
    points share the centre's y and heading, which the model reuses (the full basis's
    row products, the rotation); else in the state's order.
    """
    if not permute:
        if not chol_try(p, nx, 0.0, lc):  # p is symmetric but for rounding: chol averages
            repair_cov(p, nx, lc)
    else:
        sqrt_permuted(p, dof, nx, lc, pt, lt)
    n_sp = 2 * dof
    for j in range(dof):
        for k in range(2):
            d = (1.0 if k == 0 else -1.0) * spread
            r = 2 * j + k
            sp[r, 0] = x[0] + d * lc[0, j]
            sp[r, 1] = x[1] + d * lc[1, j]
            sp[r, 2] = x[2] + d * lc[2, j] if dof == 3 else theta_fixed
    sp[n_sp, 0] = x[0]
    sp[n_sp, 1] = x[1]
    sp[n_sp, 2] = x[2] if dof == 3 else theta_fixed


@njit(cache=True)
def sqrt_permuted(p, dof, nx, lc, pt, lt):
    """Lower Cholesky factor of p in the order of :func:`_perm`, rows in the state's order.

    Factored in place of the permutation (``lc[perm(i), j]`` is row i of the factor); where
    p is not positive definite, through :func:`repair_cov` on a permuted copy.
    """
    ok = True
    for i in range(nx):
        pi = _perm(i, dof)
        for j in range(i + 1):
            pj = _perm(j, dof)
            s = 0.5 * (p[pi, pj] + p[pj, pi])
            for k in range(j):
                s -= lc[pi, k] * lc[pj, k]
            if i == j:
                if not (s > 0.0) or not np.isfinite(s):
                    ok = False
                    break
                lc[pi, i] = np.sqrt(s)
            else:
                lc[pi, j] = s / lc[pj, j]
        if not ok:
            break
        for j in range(i + 1, nx):
            lc[pi, j] = 0.0
    if ok:
        return
    for i in range(nx):
        for j in range(nx):
            pt[i, j] = p[_perm(i, dof), _perm(j, dof)]
    if not chol_try(pt, nx, 0.0, lt) and repair_cov(pt, nx, lt) != 0:
        for i in range(nx):
            for j in range(nx):
                p[_perm(i, dof), _perm(j, dof)] = pt[i, j]
    for i in range(nx):
        for j in range(nx):
            lc[_perm(i, dof), j] = lt[i, j]


@njit(cache=True, inline="always")
def ukf_moments(x, dof, na, nx, wts, factored, off, w):
    """UKF: predicted readings and covariances from scaled sigma points (Van der Merwe).

    Fills the same outputs as :func:`ekf_moments` (the patent's step IV without R).  The
    sigma points are ``x`` and ``x +- sqrt(L + lambda) col_j(chol P)`` (step II).  With
    the state ordered [pose, gains, velocity] and the lower Cholesky factor, the points
    of the velocity columns hold the centre's pose and gains, so they read exactly as the
    centre; those of the gain columns hold the centre's pose, so they reuse its X and Y
    parts.  Only the 2 dof + 1 points that move the pose evaluate the model: the sums are
    the full sigma-point sums, computed without repeating equal terms.

    The model's readings at the points of :func:`ukf_sigma_poses` are in ``ys`` (na == 0)
    or its X and Y parts in ``hxs``, ``hys`` (na == 2), the centre in row 2 dof (all in
    ``w``, the loop's :class:`~magpipe.solvers.kf_work.KfWork`); ``wts`` are
    :func:`ukf_weights`, ``off`` (C,) the model's offsets.
    """
    spread, wm0, wc0, wi = wts
    lc = w.lc
    h0 = w.h0
    hx = w.hx
    hy = w.hy
    ys = w.ys
    hxs = w.hxs
    hys = w.hys
    yhat = w.yhat
    syy = w.syy
    pxy = w.pxy
    n_ch = h0.shape[0]
    nm = dof + na
    n_sp = 2 * dof
    if na == 0:
        for c in range(n_ch):
            h0[c] = ys[n_sp, c]
    else:
        for c in range(n_ch):
            hx[c] = hxs[n_sp, c]
            hy[c] = hys[n_sp, c]
            h0[c] = off[c] + x[dof] * hx[c] + x[dof + 1] * hy[c]
        for j in range(dof):
            for k in range(2):
                d = (1.0 if k == 0 else -1.0) * spread
                r = 2 * j + k
                ga = x[dof] + d * lc[dof, j]
                gb = x[dof + 1] + d * lc[dof + 1, j]
                for c in range(n_ch):
                    ys[r, c] = off[c] + ga * hxs[r, c] + gb * hys[r, c]
    for j in range(dof, nm):  # gain columns: the centre's X and Y parts, other gains
        for k in range(2):
            sgn = 1.0 if k == 0 else -1.0
            ga = x[dof] + sgn * spread * lc[dof, j]
            gb = x[dof + 1] + sgn * spread * lc[dof + 1, j]
            for c in range(n_ch):
                ys[2 * j + k, c] = off[c] + ga * hx[c] + gb * hy[c]
    n_same = nx - nm  # velocity columns: 2 points each that read as the centre
    w0m = wm0 + 2.0 * wi * n_same
    w0c = wc0 + 2.0 * wi * n_same
    n_pts = 2 * nm
    for c in range(n_ch):
        s = w0m * h0[c]
        for k in range(n_pts):
            s += wi * ys[k, c]
        yhat[c] = s
    for k in range(n_pts):  # deviations from the mean, in place
        for c in range(n_ch):
            ys[k, c] -= yhat[c]
    for a in range(n_ch):
        da = h0[a] - yhat[a]
        for b in range(a + 1):
            s = w0c * da * (h0[b] - yhat[b])
            for k in range(n_pts):
                s += wi * ys[k, a] * ys[k, b]
            syy[a, b] = s
            syy[b, a] = s
    # cross-covariance: the centre and the velocity columns' points add nothing.  Factored:
    # Pxy = lc[:, :nm] pxy[:nm] (pxy's first nm rows; :func:`kf_nominal.ukf_nominal`)
    if factored:
        for j in range(nm):
            for c in range(n_ch):
                pxy[j, c] = wi * spread * (ys[2 * j, c] - ys[2 * j + 1, c])
        return
    for r in range(nx):
        for c in range(n_ch):
            s = 0.0
            for j in range(nm):
                s += lc[r, j] * (ys[2 * j, c] - ys[2 * j + 1, c])
            pxy[r, c] = wi * spread * s


@njit(cache=True, inline="always")
def sigma_readings(sp, n_pts, na, m, mx, my, w):
    """The model's readings at the sigma points ``sp[:n_pts]`` (:func:`ukf_sigma_poses`):
    into ``w.ys`` (na == 0, through the per-heading matrices ``w.hw`` where they serve), or
    the X and Y parts into ``w.hxs``, ``w.hys`` (na == 2).  Inlined: the model's arrays
    come out of their (borrowed) tuples here, not at a call."""
    if na == 0:
        # (spelled out: numba inlines no call with *args)
        predict_points_heading(
            sp, n_pts, m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8], m[9], m[10], m[11], m[12],
            w.ys, w.h_row, w.outside, w.wsk, w.hw,
        )  # fmt: skip
    else:
        for part, hs in ((mx, w.hxs), (my, w.hys)):
            predict_points(
                sp, n_pts, part[0], part[1], part[2], part[3], part[4], part[5], part[6], part[7],
                part[8], part[9], part[10], part[11], part[12], hs, w.h_row, w.outside, w.wsk,
            )  # fmt: skip
