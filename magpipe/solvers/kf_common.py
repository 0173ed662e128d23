"""The Kalman solvers' shared kernel: process model, global fixes and the per-sample loop.

Both filters (:mod:`magpipe.solvers.ekf`, :mod:`magpipe.solvers.ukf`) track the state::

    [pose (dof), amplitude gains gA gB (na = 2 with estimate_amplitude, else 0), velocity (dof)]

with pose ``x, y`` (mm) or ``x, y, theta`` (mm, rad) and a constant-velocity process
model.  The pose is continuous: whole pitches crossed stay in the state (no folding),
and because the velocity predicts across a jump the count survives a phase step near
pi per sample.  Only the measurement moments differ between the filters
(:func:`ekf_moments` linearizes at the prediction, :func:`ukf_moments` propagates
sigma points through the model); everything around them is shared in
:func:`kf_track`.  Without amplitude gains the nominal update (all channels, one pass,
nearly every sample) runs in :mod:`magpipe.solvers.kf_nominal`'s specialized code first.

Process noise is white acceleration in continuous time (std ``q``) integrated over
the sample interval ``dt`` per axis: ``Q = q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]``;
the amplitude gains are random walks of std ``S_AMP_STD`` per sample.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..errors import InputError
from ..field.fixed_heading import heading_work, predict_points_heading
from ..field.kernels import predict_m, predict_points, predict_ws, workspace
from . import common as C
from .borrow import borrow, borrow_model
from .common import (
    acquire_ws,
    gauss_newton_ws,
    has_outside_noise,
    lattice_fold,
    lookalike_mm,
    normal_equations,
    outside_weights,
)
from .kf_nominal import ekf_nominal, forward_rows, sym_downdate, ukf_nominal, ukf_residual_ss

__all__ = [
    "CARRY_SIZE",
    "MODE_EKF",
    "MODE_UKF",
    "NX_MAX",
    "amplitude_arrays",
    "check_kalman",
    "kalman_batch",
    "kf_track",
    "kf_work",
]

MODE_EKF = 0
MODE_UKF = 1

NX_MAX = 8  # dof 3 with amplitudes: 3 pose + 2 gains + 3 velocity
NM_MAX = 5  # states the readings depend on: pose and gains

# carry layout
K_LOCK = 0  # 1 when the filter holds a state
K_T = 1  # time of the state, s
K_BAD = 2  # consecutive samples whose innovation failed the NIS gate (or since a failed fix)
K_LOST = 3  # 1 while the lock is lost (counted once in E_LOST)
K_X = 4  # state (NX_MAX)
K_P = K_X + NX_MAX  # covariance, NX_MAX x NX_MAX row-major
K_UNC = K_P + NX_MAX * NX_MAX  # 1 after a gap the motion could not bridge (sticky)
CARRY_SIZE = K_UNC + 1

V0_STD = 500.0  # prior std of the velocity at a fix, mm/s
W0_STD = 5.0  # prior std of the angular velocity at a fix, rad/s
AMP0_STD = 0.3  # prior std of the amplitude gains at the start (relative)
LOCAL_FRAC = 1.0 / 20.0  # predicted position std above pitch * this: fix globally, not locally
PERIOD_FRAC = 0.25  # predicted position std above the look-alike distance * this: the period
# count may be off (2 sigma past half the distance to the nearest pose that reads alike)
MAX_IEKF = 5  # linearizations of an iterated EKF update
THETA_ARM_MM = 100.0  # theta std is compared with positions at this arm (common's convention)


def amplitude_arrays(arrays):
    """Return the model split into its X and Y parts (two ModelArrays, offsets zero).

    The X part holds the terms with m > 0 (pure X terms and the products of X and Y),
    the Y part the terms with m == 0 (pure Y terms), so that the readings are
    ``offset + hX + hY``; the patent's amplitudes A, B scale ``hX``, ``hY``.
    """
    terms = arrays.terms
    if terms[0, 0] < 0:  # dense product form: coef[..., a * Lp + b], x function a
        nl = int(terms[0, 1])
        in_x = np.repeat((terms[1 : nl + 1, 0] > 0).astype(np.float64), int(terms[0, 2]))
    else:
        in_x = (terms[:, 0] > 0).astype(np.float64)
    zero = np.zeros_like(arrays.offset)
    mx = arrays._replace(coef=np.ascontiguousarray(arrays.coef * in_x), offset=zero)
    my = arrays._replace(coef=np.ascontiguousarray(arrays.coef * (1.0 - in_x)), offset=zero)
    return mx, my


def check_kalman(name, model, settings):
    """Raise InputError where a Kalman solver cannot serve this model and settings.

    ``estimate_amplitude`` scales the model's X and Y parts; a residual map belongs to
    neither, so it is refused with one.
    """
    if settings.estimate_amplitude and model.residual_map is not None:
        raise InputError(
            f"--estimate-amplitude scales the Fourier model's X and Y parts; "
            f"the model has a residual map, which the {name} solver cannot "
            f"scale (use a model without one)"
        )
    if not settings.ukf_alpha > 0:
        raise InputError(f"ukf_alpha must be positive; got {settings.ukf_alpha}")
    if settings.estimate_amplitude and not settings.amp_std >= 0:
        raise InputError(f"amp_std must be non-negative; got {settings.amp_std}")


def kalman_batch(mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
    """Run :func:`kf_track` on one batch; returns the carry (updated in place)."""
    if settings_arr[C.S_EST_AMP] > 0:
        mx, my = amplitude_arrays(arrays)
    else:
        mx = my = arrays
    work = kf_work(readings_v.shape[1], arrays.sensor_xy.shape[0], arrays.hmax)
    kf_track(mode, t_s, readings_v, inv_var, arrays, mx, my, settings_arr, carry, out, rejected, events, work)
    return carry


# -- small dense linear algebra on fixed work arrays ------------------------------------


@njit(cache=True)
def _chol_try(a, n, jitter, l):
    for i in range(n):
        for j in range(i + 1):
            s = 0.5 * (a[i, j] + a[j, i])
            if i == j:
                s += jitter
            for k in range(j):
                s -= l[i, k] * l[j, k]
            if i == j:
                if not (s > 0.0) or not np.isfinite(s):
                    return False
                l[i, i] = np.sqrt(s)
            else:
                l[i, j] = s / l[j, j]
        for j in range(i + 1, n):
            l[i, j] = 0.0
    return True


@njit(cache=True)
def chol_psd(a, n, l):
    """Lower Cholesky factor of the symmetrized top-left n x n of ``a`` into ``l``.

    Returns 0 when exact, 1 when a diagonal jitter (1e-12 .. 1e-4 of the mean diagonal)
    was needed, 2 when only the diagonal could be used.  Never fails.
    """
    if _chol_try(a, n, 0.0, l):
        return 0
    scale = 0.0
    for i in range(n):
        scale += abs(a[i, i])
    scale = scale / n if np.isfinite(scale) and scale > 0.0 else 1.0
    jitter = 1e-12 * scale
    for _ in range(5):
        if _chol_try(a, n, jitter, l):
            return 1
        jitter *= 100.0
    for i in range(n):
        for j in range(n):
            l[i, j] = 0.0
        d = a[i, i]
        l[i, i] = np.sqrt(d) if d > 1e-12 * scale and np.isfinite(d) else np.sqrt(1e-12 * scale)
    return 2


@njit(cache=True)
def chol_solve(l, n, b, out):
    """Solve (l l^T) out = b for the n x n lower factor l (b and out may not alias)."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= l[i, k] * out[k]
        out[i] = s / l[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= l[k, i] * out[k]
        out[i] = s / l[i, i]


@njit(cache=True)
def repair_cov(p, n, l):
    """Symmetrize ``p`` in place and, where it is not positive definite, replace it by l l^T."""
    for i in range(n):
        for j in range(i):
            s = 0.5 * (p[i, j] + p[j, i])
            p[i, j] = s
            p[j, i] = s
    status = chol_psd(p, n, l)
    if status != 0:
        for i in range(n):
            for j in range(i + 1):
                s = 0.0
                for k in range(j + 1):
                    s += l[i, k] * l[j, k]
                p[i, j] = s
                p[j, i] = s
    return status


# -- process model ------------------------------------------------------------------------


@njit(cache=True)
def cv_predict(x, p, dof, na, nx, dt, q_lin, q_ang, amp_var):
    """Propagate state and covariance by dt (s) exactly: x <- F x, P <- F P F^T + Q."""
    iv = dof + na
    for q in range(dof):
        x[q] += dt * x[iv + q]
    for q in range(dof):  # F P: row q += dt row (iv + q)
        for c in range(nx):
            p[q, c] += dt * p[iv + q, c]
    for q in range(dof):  # (F P) F^T: column q += dt column (iv + q)
        for r in range(nx):
            p[r, q] += dt * p[r, iv + q]
    dt2 = dt * dt
    for q in range(dof):
        s = q_ang if q == 2 else q_lin
        s2 = s * s
        p[q, q] += s2 * dt2 * dt / 3.0
        p[q, iv + q] += s2 * dt2 / 2.0
        p[iv + q, q] += s2 * dt2 / 2.0
        p[iv + q, iv + q] += s2 * dt
    for a in range(na):
        p[dof + a, dof + a] += amp_var


# -- measurement model --------------------------------------------------------------------


# measure and ekf_moments take the model as tuples and are inlined (numba IR): a tuple of
# arrays passed through a function boundary costs a reference count per array; the UKF's
# functions take arrays only, which cost nothing to pass
@njit(cache=True, inline="always")
def measure(x, dof, na, theta_fixed, m, mx, my, pose3, h, hmat, jac, hx, hy, jy, outside, ws):
    """Readings ``h`` (C,) in V at state ``x`` and their Jacobian ``hmat`` (C, dof + na).

    With gains (na == 2) the readings are offset + gA hX + gB hY (``hx``, ``hy`` keep the
    parts at this pose).
    """
    pose3[0] = x[0]
    pose3[1] = x[1]
    pose3[2] = x[2] if dof == 3 else theta_fixed
    n_ch = h.shape[0]
    if na == 0:
        predict_m(pose3, m, h, jac, outside, ws)
        for c in range(n_ch):
            for q in range(dof):
                hmat[c, q] = jac[c, q]
        return
    # the X and Y parts share the model's geometry, so they share its work array
    predict_m(pose3, mx, hx, jac, outside, ws)
    predict_m(pose3, my, hy, jy, outside, ws)
    ga = x[dof]
    gb = x[dof + 1]
    off = m[3]
    for c in range(n_ch):
        h[c] = off[c] + ga * hx[c] + gb * hy[c]
        for q in range(dof):
            hmat[c, q] = ga * jac[c, q] + gb * jy[c, q]
        hmat[c, dof] = hx[c]
        hmat[c, dof + 1] = hy[c]


@njit(cache=True, inline="always")
def ekf_moments(
    x, p, dof, na, nx, st, m, mx, my, xlin, pose3, h0, hmat, jac, hx, hy, jy, outside, yhat, syy, pxy, ws
):
    """EKF: predicted readings, their covariance H P H^T and the cross-covariance P H^T.

    The model is linearized at ``xlin`` (the prediction ``x``, or the last estimate of an
    iterated update): ``y_hat = h(xlin) + H (x - xlin)``.  Fills ``w.yhat`` (C,),
    ``w.syy`` (C, C, without R), ``w.pxy`` (nx, C), and the model at ``xlin``: ``w.h0``
    (readings) and ``w.hmat`` (Jacobian).
    """
    measure(xlin, dof, na, st[C.S_THETA_FIXED], m, mx, my, pose3, h0, hmat, jac, hx, hy, jy, outside, ws)
    nm = dof + na
    n_ch = h0.shape[0]
    for c in range(n_ch):
        s = h0[c]
        for q in range(nm):
            s += hmat[c, q] * (x[q] - xlin[q])
        yhat[c] = s
    for r in range(nx):
        for c in range(n_ch):
            s = 0.0
            for q in range(nm):
                s += p[r, q] * hmat[c, q]
            pxy[r, c] = s
    for a in range(n_ch):
        for b in range(a + 1):
            s = 0.0
            for q in range(nm):
                s += hmat[a, q] * pxy[q, b]
            syy[a, b] = s
            syy[b, a] = s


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
        if not _chol_try(p, nx, 0.0, lc):  # p is symmetric but for rounding: chol averages
            repair_cov(p, nx, lc)
    else:
        _sqrt_permuted(p, dof, nx, lc, pt, lt)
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
def _sqrt_permuted(p, dof, nx, lc, pt, lt):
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
    if not _chol_try(pt, nx, 0.0, lt) and repair_cov(pt, nx, lt) != 0:
        for i in range(nx):
            for j in range(nx):
                p[_perm(i, dof), _perm(j, dof)] = pt[i, j]
    for i in range(nx):
        for j in range(nx):
            lc[_perm(i, dof), j] = lt[i, j]


@njit(cache=True)
def ukf_moments(
    x, dof, na, nx, spread, wm0, wc0, wi, factored, lc, off, h0, hx, hy, ys, hxs, hys, yhat, syy, pxy
):
    """UKF: predicted readings and covariances from scaled sigma points (Van der Merwe).

    Fills the same outputs as :func:`ekf_moments` (the patent's step IV without R).  The
    sigma points are ``x`` and ``x +- sqrt(L + lambda) col_j(chol P)`` (step II).  With
    the state ordered [pose, gains, velocity] and the lower Cholesky factor, the points
    of the velocity columns hold the centre's pose and gains, so they read exactly as the
    centre; those of the gain columns hold the centre's pose, so they reuse its X and Y
    parts.  Only the 2 dof + 1 points that move the pose evaluate the model: the sums are
    the full sigma-point sums, computed without repeating equal terms.

    The model's readings at the points of :func:`ukf_sigma_poses` are in ``ys`` (na == 0)
    or its X and Y parts in ``hxs``, ``hys`` (na == 2), the centre in row 2 dof.
    """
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


# -- global fixes -------------------------------------------------------------------------


@njit(cache=True)
def global_fix(v, inv_var, use, n_use, dof, cx, cy, st, m, h, jac, outside, pose, cov, keep, ws, decide_mm):
    """Solve one sample globally around (cx, cy) mm: pose (3,) and its covariance (dof, dof).

    Global search over one pitch, folded by the readings' symmetry lattice onto the cell
    nearest (cx, cy) (of look-alikes, the nearest: :func:`acquire_ws`), then Gauss-Newton.
    The covariance is the inverse information scaled by the reduced chi-square where the
    fit is worse than the noise (model error).  A misfit explained by single channels
    drops them (worst first).  Returns (cost, ambiguous, iterations, channels used,
    channels dropped); ``use`` is updated.
    """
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


@njit(cache=True)
def _pose_var(p, dof):
    """The largest position variance, mm^2 (theta's at THETA_ARM_MM)."""
    s = max(p[0, 0], p[1, 1], 0.0)
    if dof == 3:
        s = max(s, THETA_ARM_MM * THETA_ARM_MM * p[2, 2])
    return s


@njit(cache=True)
def _write(o, x, p, dof, na, theta_fixed):
    o[C.O_X] = x[0]
    o[C.O_Y] = x[1]
    o[C.O_TH] = x[2] if dof == 3 else theta_fixed
    o[C.O_SX] = np.sqrt(max(p[0, 0], 0.0))
    o[C.O_SY] = np.sqrt(max(p[1, 1], 0.0))
    o[C.O_STH] = np.sqrt(max(p[2, 2], 0.0)) if dof == 3 else 0.0
    if na == 2:
        o[C.O_AMP_A] = x[dof]
        o[C.O_AMP_B] = x[dof + 1]


# -- the local update -----------------------------------------------------------------


@njit(cache=True)
def _maneuver(p, dof, iv, dt):
    """Add a velocity jump of the fix's prior std within the last interval (a maneuver)."""
    for q in range(dof):
        sv = (W0_STD if q == 2 else V0_STD) ** 2
        p[q, q] += sv * dt * dt
        p[q, iv + q] += sv * dt
        p[iv + q, q] += sv * dt
        p[iv + q, iv + q] += sv


@njit(cache=True)
def _worst(v, inv_var, use, yhat, syy):
    """The largest normalized innovation |nu_c| / sqrt(S_cc) over used channels, and its channel."""
    worst = -1
    zmax = 0.0
    for c in range(v.shape[0]):
        if use[c]:
            z = abs(v[c] - yhat[c]) / np.sqrt(syy[c, c] + 1.0 / inv_var[c])
            if z > zmax or worst < 0:
                zmax = z
                worst = c
    return zmax, worst


@njit(cache=True)
def _innovation(v, inv_var, use, n_use, n_min, gate, ogate, yhat, syy, idx, su, lsu, dinv, white):
    """Factor S and whiten the innovation; drop channels (worst first) while it fails the gates.

    The gates: NIS over ``gate`` times the channels, or a normalized innovation over
    ``ogate``; channels are dropped down to ``n_min`` at most.  Returns (channels used,
    NIS, largest normalized innovation left); ``idx[:nu]`` lists the channels, ``lsu``
    holds L = chol S and ``dinv`` its reciprocal diagonal, ``white`` L^-1 nu.
    """
    while True:
        zmax, worst = _worst(v, inv_var, use, yhat, syy)
        nu = 0
        for c in range(v.shape[0]):
            if use[c]:
                idx[nu] = c
                nu += 1
        for a in range(nu):
            ca = idx[a]
            for b in range(nu):
                su[a, b] = syy[ca, idx[b]]
            su[a, a] += 1.0 / inv_var[ca]
        chol_psd(su, nu, lsu)
        for a in range(nu):
            dinv[a] = 1.0 / lsu[a, a]
        nis = 0.0
        for a in range(nu):  # forward substitution: white = L^-1 nu
            q = v[idx[a]] - yhat[idx[a]]
            for k in range(a):
                q -= lsu[a, k] * white[k]
            q *= dinv[a]
            white[a] = q
            nis += q * q
        if (nis <= gate * nu and zmax <= ogate) or n_use <= n_min:
            return nu, nis, zmax
        use[worst] = False
        n_use -= 1


@njit(cache=True)
def _posterior(x, dof, na, st, m, mx, my, v, inv_var, use, pose3, jac, hx, hy, jy, outside, hs, hms, ws):
    """The model at state x against the used readings: (chi-square, max |r|/sigma, sum r^2)."""
    measure(x, dof, na, st[C.S_THETA_FIXED], m, mx, my, pose3, hs, hms, jac, hx, hy, jy, outside, ws)
    chi2 = 0.0
    zmax = 0.0
    ss = 0.0
    for c in range(v.shape[0]):
        if use[c]:
            r = v[c] - hs[c]
            ss += r * r
            chi2 += r * r * inv_var[c]
            zmax = max(zmax, abs(r) * np.sqrt(inv_var[c]))
    return chi2, zmax, ss


@njit(cache=True)
def _linear_posterior_ss(mode, v, h0, hmat, dx, nm, nu, idx, var, lsu, dinv, white, z):
    """Sum of squared posterior residuals of a local update, linearized about the prediction.

    EKF: r = v - h(x-) - H dx with its Jacobian.  UKF (no Jacobian at the centre): the linear
    Gaussian identity r = R S^-1 nu (:func:`kf_nominal.ukf_residual_ss`).  ``z`` (C,) is
    overwritten.
    """
    if mode == MODE_UKF:
        return ukf_residual_ss(white, nu, idx, lsu, dinv, var, z)
    ss = 0.0
    for a in range(nu):
        ca = idx[a]
        r_ = v[ca] - h0[ca]
        for q in range(nm):
            r_ -= hmat[ca, q] * dx[q]
        ss += r_ * r_
    return ss


@njit(cache=True)
def _apply_gain(mode, x, p, nx, nm, nu, idx, pxy, hmat, inv_var, lsu, dinv, white, kg, amat, tmat, dx, lp):
    """x += K nu and the covariance update, K = Pxy S^-1 (Joseph form for the EKF).

    With L = chol S and W = L^-1 Pxy^T (rows of ``kg`` hold W^T): K nu = W^T L^-1 nu and
    K S K^T = W^T W, so the UKF needs forward substitutions only.
    """
    forward_rows(pxy, nx, nu, idx, lsu, dinv, white, kg, dx)
    if mode == MODE_UKF:
        sym_downdate(p, nx, kg, 0, kg, 0, nu)  # P - W^T W
    else:  # (I - K H) P (I - K H)^T + K R K^T, K^T = L^-T W
        for r in range(nx):
            for a in range(nu - 1, -1, -1):
                q = kg[r, a]
                for k in range(a + 1, nu):
                    q -= lsu[k, a] * kg[r, k]
                kg[r, a] = q * dinv[a]
        for r in range(nx):
            for c in range(nx):
                s = 1.0 if r == c else 0.0
                if c < nm:
                    for a in range(nu):
                        s -= kg[r, a] * hmat[idx[a], c]
                amat[r, c] = s
        for r in range(nx):
            for c in range(nx):
                s = 0.0
                for q in range(nx):
                    s += amat[r, q] * p[q, c]
                tmat[r, c] = s
        for r in range(nx):
            for c in range(r + 1):
                s = 0.0
                for q in range(nx):
                    s += tmat[r, q] * amat[c, q]
                for a in range(nu):
                    s += kg[r, a] * kg[c, a] / inv_var[idx[a]]
                p[r, c] = s
                p[c, r] = s
        repair_cov(p, nx, lp)
    for r in range(nx):
        x[r] += dx[r]


@njit(cache=True)
def _pose_measurement(x, p, nx, dof, pose, cov, zs, lz, zb, brow, kg, tmat):
    """Linear update with a global fix as a measurement of the pose (H = [I 0])."""
    for a in range(dof):
        zb[a] = pose[a] - x[a]
        for b in range(dof):
            zs[a, b] = p[a, b] + cov[a, b]
    chol_psd(zs, dof, lz)
    for r in range(nx):
        for a in range(dof):
            brow[a] = p[r, a]
        chol_solve(lz, dof, brow, kg[r])
    for r in range(nx):
        for c in range(nx):
            s = 0.0
            for a in range(dof):
                s += kg[r, a] * p[a, c]
            tmat[r, c] = s
    for r in range(nx):
        s = 0.0
        for a in range(dof):
            s += kg[r, a] * zb[a]
        x[r] += s
        for c in range(nx):
            p[r, c] -= tmat[r, c]


@njit(cache=True)
def _start_state(x, p, dof, na, pose, cov):
    """The state at the first fix: its pose and covariance, velocity 0, gains 1."""
    iv = dof + na
    for a in range(NX_MAX):
        x[a] = 0.0
        for b in range(NX_MAX):
            p[a, b] = 0.0
    for q in range(dof):
        x[q] = pose[q]
        for r in range(dof):
            p[q, r] = cov[q, r]
        p[iv + q, iv + q] = (W0_STD if q == 2 else V0_STD) ** 2
    for a in range(na):
        x[dof + a] = 1.0
        p[dof + a, dof + a] = AMP0_STD**2


@njit(cache=True)
def _reset_pose(x, p, nx, dof, na, pose, cov):
    """Lost lock: the fix replaces the pose; the velocity becomes as uncertain as at a fix."""
    iv = dof + na
    for q in range(dof):
        x[q] = pose[q]
        for r in range(nx):
            p[q, r] = 0.0
            p[r, q] = 0.0
    for q in range(dof):
        for r in range(dof):
            p[q, r] = cov[q, r]
        p[iv + q, iv + q] += (W0_STD if q == 2 else V0_STD) ** 2


# -- the per-sample loop ------------------------------------------------------------------


@njit(cache=True)
def kf_work(n_ch, n_s, hmax):
    """The work arrays :func:`kf_track` uses per sample, allocated by its caller.

    kf_track takes borrowed views of them (:mod:`magpipe.solvers.borrow`): no reference
    counting per call, which is safe because the caller holds the tuple for the call.
    """
    return (
        np.zeros(3),  # pose3
        np.zeros(n_ch),  # h0
        np.zeros((n_ch, 3)),  # jac
        np.zeros(n_ch),  # hx
        np.zeros(n_ch),  # hy
        np.zeros(n_s, dtype=np.int64),  # outside
        np.zeros(n_ch),  # yhat
        np.zeros((n_ch, n_ch)),  # syy
        np.zeros((NX_MAX, n_ch)),  # pxy
        np.zeros((NX_MAX, NX_MAX)),  # lc
        np.zeros((2 * NM_MAX, n_ch)),  # ys
        workspace(n_s, hmax),  # wsk
        np.zeros((NX_MAX, NX_MAX)),  # pt
        np.zeros((NX_MAX, NX_MAX)),  # lt
        np.zeros((2 * NM_MAX, 3)),  # sp
        np.zeros((2 * NM_MAX, n_ch)),  # hxs
        np.zeros((2 * NM_MAX, n_ch)),  # hys
        np.zeros(n_ch),  # h_row
        np.zeros(n_ch, dtype=np.bool_),  # avail
        np.zeros(n_ch, dtype=np.int64),  # idx
        np.zeros((n_ch, n_ch)),  # lsu
        np.zeros(n_ch),  # dinv
        np.zeros(n_ch),  # white
        np.zeros(n_ch),  # zbuf
        np.zeros((NX_MAX, 6)),  # q3
        np.zeros(n_ch),  # var
        np.zeros((NX_MAX, max(n_ch, 3))),  # kg
        np.zeros(NX_MAX),  # x
        np.zeros((NX_MAX, NX_MAX)),  # p
        heading_work(n_ch, hmax),  # hw
        np.zeros(0),  # no hw: the general kernel
    )


@njit(cache=True)
def kf_track(mode, t, readings, inv_var_in, m, mx, my, st, carry, out, rejected, events, work):
    """Filter a batch of samples (EKF or UKF by ``mode``); fills ``out``, updates ``carry``.

    ``mx``, ``my`` are the model's X and Y parts (:func:`amplitude_arrays`) when
    ``st[S_EST_AMP] > 0``, else anything of the model's type (unused).

    Per sample: predict; with too few readings stop there (``F_PREDICTED``, not valid).
    Where the prediction is too uncertain for a local update (position std over
    pitch/20, after a gap), fix the sample globally around the prediction and use the
    fix as a measurement of the pose.  Otherwise update locally, trying in turn:

    1. all channels, accepted when the NIS is within ``S_RES_GATE`` per channel (a
       chi-square bound) and every normalized innovation within ``S_OUTLIER_GATE``
       (:mod:`magpipe.solvers.kf_nominal` without gains);
    2. outliers: channels dropped worst first (a few at most, ``F_REJECTED``);
    3. a maneuver: all channels, the velocity as uncertain as at a fix (a reversal in
       one sample, say); the EKF iterates this update (an iterated EKF).

    2 and 3 are accepted only where the posterior explains the readings as the noise
    does.  Where none is, the prediction stands (not valid, ``F_PREDICTED``); after
    ``S_LOST_SAMPLES`` such samples in a row the lock is lost (``E_LOST``) and the
    sample fixed globally around the prediction, which keeps the period count
    (``F_PERIOD_UNCERTAIN`` where the position std then exceeds pitch/4).  A fix that
    explains nothing either is retried every ``S_LOST_SAMPLES`` samples.

    ``O_ITER`` counts the measurement passes (sigma-point passes or linearizations) of
    a local update, the Gauss-Newton iterations of a fix; ``O_NIS`` is the NIS of the
    accepted update (of the nominal one where none was), a fix's chi-square; ``O_RES``
    the rms residual of the posterior (linearized about the prediction for update 1).
    """
    n, n_ch = readings.shape
    n_s = m[0].shape[0]
    # channels of sensors outside a residual map weigh with the plain model's residual
    # (st carries those inverse variances after its N_SETTINGS entries)
    has_out_noise = has_outside_noise(st, m)
    inv_var = inv_var_in.copy()
    ws_out = workspace(n_s, m[7])
    h_out = np.zeros(n_ch)
    j_out = np.zeros((n_ch, 3))
    o_out = np.zeros(n_s, dtype=np.int64)
    pose_out = np.zeros(3)
    dof = int(st[C.S_DOF])
    na = 2 if st[C.S_EST_AMP] > 0 else 0
    nx = 2 * dof + na
    nm = dof + na
    iv = dof + na
    pitch = st[C.S_PITCH]
    period_var = (PERIOD_FRAC * lookalike_mm(st)) ** 2
    gate = st[C.S_RES_GATE]
    ogate = st[C.S_OUTLIER_GATE]
    min_ch = int(st[C.S_MIN_CHANNELS])
    lost_n = max(int(st[C.S_LOST_SAMPLES]), 1)
    q_lin = st[C.S_ACCEL_STD]
    q_ang = st[C.S_ANG_ACCEL_STD]
    amp_var = st[C.S_AMP_STD] ** 2
    th_fix = st[C.S_THETA_FIXED]
    tol = st[C.S_TOL_MM]
    spread, wm0, wc0, wi = ukf_weights(st, nx)
    # sigma points that share y and heading pay off with the full basis (and for the heading)
    permute = dof == 3 or m[1][0, 0] < 0
    # work arrays, once per batch (separate arrays, not a tuple: taking an array out of a
    # tuple costs a reference count at each use)
    pose3 = borrow(work[0])
    h0 = borrow(work[1])
    hmat = np.zeros((n_ch, NM_MAX))
    jac = borrow(work[2])
    hx = borrow(work[3])
    hy = borrow(work[4])
    jy = np.zeros((n_ch, 3))
    outside = borrow(work[5])
    yhat = borrow(work[6])
    syy = borrow(work[7])
    pxy = borrow(work[8])
    lc = borrow(work[9])
    ys = borrow(work[10])
    hs = np.zeros(n_ch)
    hms = np.zeros((n_ch, NM_MAX))
    wsk = borrow(work[11])
    pt = borrow(work[12])
    lt = borrow(work[13])
    sp = borrow(work[14])
    hxs = borrow(work[15])
    hys = borrow(work[16])
    h_row = borrow(work[17])
    # a 2-DOF run holds theta: the UKF's readings through the per-heading matrices
    hw = borrow(work[29]) if dof == 2 else borrow(work[30])
    if hw.shape[0] > 0:
        hw[0] = 0.0  # built for this call's model
        hw[2] = 0.0
    # the model's arrays, out of their tuples once (passing a tuple to a call, or taking an
    # array out of one, costs a reference count per array: per sample, half the UKF's time)
    # borrowed (see borrow.py): the caller holds m, mx, my, readings, out and work
    m = borrow_model(m)
    mx = borrow_model(mx)
    my = borrow_model(my)
    m_sxy, m_terms, m_coef, m_off, m_chs, m_cha, m_k, m_hmax, m_mc, m_mo, m_mstep, m_mshape, m_gain = m
    mx_coef = mx[2]
    mx_off = mx[3]
    my_coef = my[2]
    my_off = my[3]
    readings_b = borrow(readings)
    out_b = borrow(out)
    use = np.zeros(n_ch, dtype=np.bool_)
    avail = borrow(work[18])
    keep = np.zeros(n_ch, dtype=np.bool_)
    idx = borrow(work[19])
    su = np.zeros((n_ch, n_ch))
    lsu = borrow(work[20])
    dinv = borrow(work[21])
    white = borrow(work[22])
    zbuf = borrow(work[23])
    q3 = borrow(work[24])
    var = borrow(work[25])  # 1 / inv_var
    for c in range(n_ch):
        var[c] = 1.0 / inv_var[c] if inv_var[c] > 0.0 else np.inf
    brow = np.zeros(max(n_ch, 3))
    kg = borrow(work[26])
    amat = np.zeros((NX_MAX, NX_MAX))
    tmat = np.zeros((NX_MAX, NX_MAX))
    lp = np.zeros((NX_MAX, NX_MAX))
    dx = np.zeros(NX_MAX)
    x0 = np.zeros(NX_MAX)
    xl = np.zeros(NX_MAX)
    p0 = np.zeros((NX_MAX, NX_MAX))
    pm = np.zeros((NX_MAX, NX_MAX))
    pose = np.zeros(3)
    cov = np.zeros((3, 3))
    coef_g = m[2].copy()
    zs = np.zeros((3, 3))
    lz = np.zeros((3, 3))
    zb = np.zeros(3)
    # the carried state
    lock = carry[K_LOCK] > 0
    lost = carry[K_LOST] > 0
    unc = carry[K_UNC] > 0
    t_state = carry[K_T]
    bad = int(carry[K_BAD])
    x = borrow(work[27])
    p = borrow(work[28])
    for a in range(NX_MAX):
        x[a] = carry[K_X + a]
        for b in range(NX_MAX):
            p[a, b] = carry[K_P + a * NX_MAX + b]
    for i in range(n):
        v = readings_b[i]
        o = out_b[i]
        for q in range(C.N_OUT):
            o[q] = np.nan
        flags = 0
        n_avail = 0
        for c in range(n_ch):
            avail[c] = np.isfinite(v[c]) and inv_var[c] > 0.0
            use[c] = avail[c]
            if avail[c]:
                n_avail += 1
        n_use = n_avail
        var_pos = np.inf  # the largest position variance, mm^2
        dt = 0.0
        if lock:
            dt = max(t[i] - t_state, 0.0)
            cv_predict(x, p, dof, na, nx, dt, q_lin, q_ang, amp_var)
            t_state = t[i]
            var_pos = _pose_var(p, dof)
        if has_out_noise:
            pose_out[0] = x[0]
            pose_out[1] = x[1]
            pose_out[2] = x[2] if dof == 3 else th_fix
            outside_weights(pose_out, lock, st, m, inv_var_in, inv_var, h_out, j_out, o_out, ws_out)
            for c in range(n_ch):
                var[c] = 1.0 / inv_var[c] if inv_var[c] > 0.0 else np.inf
        if n_use < min_ch:  # too few readings: propagate only
            flags |= C.F_PREDICTED
            if lock:
                _write(o, x, p, dof, na, th_fix)
                if var_pos > period_var:
                    flags |= C.F_PERIOD_UNCERTAIN
            o[C.O_ITER] = 0
            o[C.O_VALID] = 0.0
            o[C.O_FLAGS] = flags
            events[C.E_PREDICTED] += 1
            events[C.E_INVALID] += 1
            continue
        n_keep = max(min_ch, n_avail - max_drop(n_avail, dof))
        # 0 local update, 1 start, 2 prediction too uncertain for a local update, 3 lost lock
        fix = 0 if lock and var_pos <= (LOCAL_FRAC * pitch) ** 2 else (2 if lock else 1)
        valid = False
        iters = 1
        fast = False
        nis_fast = np.inf
        if fix == 0 and na == 0:
            # the nominal update (all channels, one pass) in its own code: nearly every sample
            if mode == MODE_UKF:
                ukf_sigma_poses(x, p, dof, nx, spread, th_fix, permute, lc, pt, lt, sp)
                predict_points_heading(
                    sp,
                    2 * dof + 1,
                    m_sxy,
                    m_terms,
                    m_coef,
                    m_off,
                    m_chs,
                    m_cha,
                    m_k,
                    m_hmax,
                    m_mc,
                    m_mo,
                    m_mstep,
                    m_mshape,
                    m_gain,
                    ys,
                    h_row,
                    outside,
                    wsk,
                    hw,
                )
                ukf_moments(
                    x,
                    dof,
                    0,
                    nx,
                    spread,
                    wm0,
                    wc0,
                    wi,
                    True,
                    lc,
                    m_off,
                    h0,
                    hx,
                    hy,
                    ys,
                    hxs,
                    hys,
                    yhat,
                    syy,
                    pxy,
                )
                fast, nis_fast, res_ss, nu, repair = ukf_nominal(
                    x,
                    p,
                    nx,
                    dof,
                    lc,
                    v,
                    var,
                    avail,
                    gate,
                    ogate,
                    yhat,
                    syy,
                    pxy,
                    idx,
                    lsu,
                    dinv,
                    white,
                    kg,
                    zbuf,
                    q3,
                )
            else:
                pose3[0] = x[0]
                pose3[1] = x[1]
                pose3[2] = x[2] if dof == 3 else th_fix
                predict_ws(
                    pose3,
                    m_sxy,
                    m_terms,
                    m_coef,
                    m_off,
                    m_chs,
                    m_cha,
                    m_k,
                    m_hmax,
                    m_mc,
                    m_mo,
                    m_mstep,
                    m_mshape,
                    m_gain,
                    h0,
                    jac,
                    outside,
                    wsk,
                )
                fast, nis_fast, res_ss, nu, repair = ekf_nominal(
                    x, p, dof, nx, v, inv_var, var, avail, gate, ogate, h0, jac, q3
                )
            if fast:
                if repair:
                    repair_cov(p, nx, lp)
                o[C.O_NIS] = nis_fast
                o[C.O_RES] = np.sqrt(res_ss / nu)
                n_use = nu
                valid = True
                bad = 0
        if fix == 0 and not fast:
            # hypotheses in turn: nominal; outlier channels (dropped, worst first); a maneuver
            # (all channels, velocity prior added).  The EKF iterates the latter two (Gauss-
            # Newton on the posterior, an iterated EKF): a maneuver moves the pose by more
            # than one linearization holds.  Without gains the nominal one was tried above.
            for r in range(nx):
                x0[r] = x[r]
                for c in range(nx):
                    p0[r, c] = p[r, c]
            res_ss = -1.0
            accepted = False
            nu = 0
            nis = np.inf
            nis0 = nis_fast
            iters = 1 if na == 0 else 0
            for hyp in range(1 if na == 0 else 0, 3):
                for c in range(n_ch):
                    use[c] = avail[c]
                n_use = n_avail
                for r in range(nx):
                    x[r] = x0[r]
                    xl[r] = x0[r]
                    for c in range(nx):
                        p[r, c] = p0[r, c]
                if hyp == 2:
                    _maneuver(p, dof, iv, dt)
                for r in range(nx):
                    for c in range(nx):
                        pm[r, c] = p[r, c]
                n_lin = MAX_IEKF if hyp > 0 and mode == MODE_EKF else 1
                zmax = np.inf
                for it in range(n_lin):
                    if it > 0:
                        for r in range(nx):
                            x[r] = x0[r]
                            for c in range(nx):
                                p[r, c] = pm[r, c]
                    if mode == MODE_UKF:
                        ukf_sigma_poses(x, p, dof, nx, spread, th_fix, permute, lc, pt, lt, sp)
                        n_pts = 2 * dof + 1
                        if na == 0:
                            predict_points_heading(
                                sp,
                                n_pts,
                                m_sxy,
                                m_terms,
                                m_coef,
                                m_off,
                                m_chs,
                                m_cha,
                                m_k,
                                m_hmax,
                                m_mc,
                                m_mo,
                                m_mstep,
                                m_mshape,
                                m_gain,
                                ys,
                                h_row,
                                outside,
                                wsk,
                                hw,
                            )
                        else:
                            predict_points(
                                sp,
                                n_pts,
                                m_sxy,
                                m_terms,
                                mx_coef,
                                mx_off,
                                m_chs,
                                m_cha,
                                m_k,
                                m_hmax,
                                m_mc,
                                m_mo,
                                m_mstep,
                                m_mshape,
                                m_gain,
                                hxs,
                                h_row,
                                outside,
                                wsk,
                            )
                            predict_points(
                                sp,
                                n_pts,
                                m_sxy,
                                m_terms,
                                my_coef,
                                my_off,
                                m_chs,
                                m_cha,
                                m_k,
                                m_hmax,
                                m_mc,
                                m_mo,
                                m_mstep,
                                m_mshape,
                                m_gain,
                                hys,
                                h_row,
                                outside,
                                wsk,
                            )
                        ukf_moments(
                            x,
                            dof,
                            na,
                            nx,
                            spread,
                            wm0,
                            wc0,
                            wi,
                            False,
                            lc,
                            m_off,
                            h0,
                            hx,
                            hy,
                            ys,
                            hxs,
                            hys,
                            yhat,
                            syy,
                            pxy,
                        )
                    else:
                        ekf_moments(
                            x,
                            p,
                            dof,
                            na,
                            nx,
                            st,
                            m,
                            mx,
                            my,
                            xl,
                            pose3,
                            h0,
                            hmat,
                            jac,
                            hx,
                            hy,
                            jy,
                            outside,
                            yhat,
                            syy,
                            pxy,
                            wsk,
                        )
                    nu, nis, zmax = _innovation(
                        v,
                        inv_var,
                        use,
                        n_use,
                        n_keep if hyp == 1 and it == 0 else n_ch,
                        gate,
                        ogate,
                        yhat,
                        syy,
                        idx,
                        su,
                        lsu,
                        dinv,
                        white,
                    )
                    iters += 1
                    if hyp == 0:
                        nis0 = nis
                    n_use = nu
                    _apply_gain(
                        mode,
                        x,
                        p,
                        nx,
                        nm,
                        nu,
                        idx,
                        pxy,
                        hmat,
                        inv_var,
                        lsu,
                        dinv,
                        white,
                        kg,
                        amat,
                        tmat,
                        dx,
                        lp,
                    )
                    step = 0.0
                    for q in range(nm):
                        step = max(step, abs(x[q] - xl[q]))
                        xl[q] = x[q]
                    if step < tol:
                        break
                if not (nis <= gate * nu and zmax <= ogate):
                    continue
                if hyp == 0:
                    accepted = True
                    break
                # the posterior must explain the readings as the noise does
                chi2, zpost, res_ss = _posterior(
                    x, dof, na, st, m, mx, my, v, inv_var, use, pose3, jac, hx, hy, jy, outside, hs, hms, wsk
                )
                if chi2 <= gate * max(nu - dof, 1) and zpost <= ogate:
                    accepted = True
                    break
                res_ss = -1.0
            if not accepted:
                for r in range(nx):
                    x[r] = x0[r]
                    for c in range(nx):
                        p[r, c] = p0[r, c]
            o[C.O_NIS] = nis if accepted else nis0
            n_use = nu
            if accepted:
                valid = True
                bad = 0
                for c in range(n_ch):
                    if avail[c] and not use[c]:
                        rejected[c] += 1
                        flags |= C.F_REJECTED
                if res_ss < 0.0:
                    res_ss = _linear_posterior_ss(
                        mode, v, h0, hmat, dx, nm, nu, idx, var, lsu, dinv, white, zbuf
                    )
                o[C.O_RES] = np.sqrt(res_ss / nu)
            else:
                # the prediction stands; lost lock after lost_n such samples in a row
                bad += 1
                flags |= C.F_PREDICTED
                if bad >= lost_n:
                    fix = 3
                    if not lost:
                        lost = True
                        events[C.E_LOST] += 1
                        # the motion is unknown from here: hold the last pose rather than
                        # coast on the velocity (a platen that leaves and comes back would
                        # otherwise be looked for metres away)
                        for k in range(dof):
                            x[dof + na + k] = 0.0
        elif fix > 0 and 0 < bad < lost_n:
            fix = 0  # a global fix failed a moment ago: retry every lost_n samples
            bad += 1
            flags |= C.F_PREDICTED
        fix_pose = False
        if fix > 0:
            # global fix: at the start, or around the prediction (keeping its period count)
            for c in range(n_ch):
                use[c] = avail[c]
            cx = st[C.S_START_X] if fix == 1 else x[0]
            cy = st[C.S_START_Y] if fix == 1 else x[1]
            if na == 2:  # the model at the gains estimated so far (1 at the start)
                ga = x[dof] if lock else 1.0
                gb = x[dof + 1] if lock else 1.0
                for q in range(coef_g.size):
                    coef_g.flat[q] = ga * mx[2].flat[q] + gb * my[2].flat[q]
            mg = (m[0], m[1], coef_g, m[3], m[4], m[5], m[6], m[7], m[8], m[9], m[10], m[11], m[12])
            cost, amb, iters, n_use, n_drop = global_fix(
                v,
                inv_var,
                use,
                n_avail,
                dof,
                cx,
                cy,
                st,
                mg,
                h0,
                jac,
                outside,
                pose,
                cov,
                keep,
                wsk,
                max(0.05 * pitch, 2.0 * np.sqrt(var_pos)) if fix > 1 else 0.05 * pitch,
            )
            if fix > 1:
                events[C.E_REACQUIRED] += 1
            flags |= C.F_ACQUIRED
            if amb:
                flags |= C.F_AMBIGUOUS
                events[C.E_AMBIGUOUS] += 1
            jres = 0.0
            for c in range(n_ch):
                if use[c]:
                    jres += (v[c] - h0[c]) ** 2
            o[C.O_RES] = np.sqrt(jres / max(n_use, 1))
            o[C.O_NIS] = cost
            valid = np.isfinite(cost) and cost / max(n_use - dof, 1) <= gate
            # the first fix starts the filter even where it misfits (the covariance says so;
            # with gains the misfit may be the field's amplitude, which the filter learns)
            if valid or (fix == 1 and np.isfinite(cost)):
                if n_drop > 0:
                    flags |= C.F_REJECTED
                    for c in range(n_ch):
                        if avail[c] and not use[c]:
                            rejected[c] += 1
                if fix == 1:
                    _start_state(x, p, dof, na, pose, cov)
                    t_state = t[i]
                elif fix == 2:  # the fix as a measurement of the pose: velocity follows
                    _pose_measurement(x, p, nx, dof, pose, cov, zs, lz, zb, brow, kg, tmat)
                else:
                    _reset_pose(x, p, nx, dof, na, pose, cov)
                repair_cov(p, nx, lp)
                if fix > 1 and var_pos > period_var and not unc:
                    unc = True  # from here on: the motion could not bridge the gap
                    events[C.E_UNCERTAIN] += 1
                lock = True
                lost = False
                bad = 0
            else:
                # readings no pose explains: keep the prediction, retry in lost_n samples
                bad = 1
                fix_pose = not lock
        for s_ in range(n_s):
            if outside[s_]:
                flags |= C.F_OUTSIDE_MAP
        if flags & C.F_OUTSIDE_MAP:
            events[C.E_OUTSIDE] += 1
        # a state that is not finite cannot be carried: start again
        if lock:
            for r in range(nx):
                if not (np.isfinite(x[r]) and np.isfinite(p[r, r])):
                    lock = False
            if not lock:
                valid = False
                bad = 0
                events[C.E_LOST] += 1
        if lock:
            _write(o, x, p, dof, na, th_fix)
            if var_pos > period_var and not valid:
                flags |= C.F_PERIOD_UNCERTAIN
        elif fix_pose:  # no lock yet: show the failed fix, not valid
            o[C.O_X] = pose[0]
            o[C.O_Y] = pose[1]
            o[C.O_TH] = pose[2]
        if unc:
            flags |= C.F_PERIOD_UNCERTAIN
        o[C.O_ITER] = iters
        o[C.O_VALID] = 1.0 if valid else 0.0
        o[C.O_FLAGS] = flags
        if not valid:
            events[C.E_INVALID] += 1
    carry[K_LOCK] = 1.0 if lock else 0.0
    carry[K_T] = t_state
    carry[K_BAD] = bad
    carry[K_LOST] = 1.0 if lost else 0.0
    carry[K_UNC] = 1.0 if unc else 0.0
    for a in range(NX_MAX):
        carry[K_X + a] = x[a]
        for b in range(NX_MAX):
            carry[K_P + a * NX_MAX + b] = p[a, b]
