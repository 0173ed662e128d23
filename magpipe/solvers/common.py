"""Numba pieces every solver shares: weighted cost, Gauss-Newton refinement, global acquisition.

Settings reach the kernels as one float64 array indexed by the ``S_*`` constants;
per-sample outputs go into one (N, K) array indexed by the ``O_*`` constants.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..field.kernels import predict_m
from ..flags import (  # noqa: F401  (the flag bits live in their own module; used here as C.F_*)
    F_ACQUIRED,
    F_AMBIGUOUS,
    F_OUTSIDE_MAP,
    F_OUTSIDE_TABLE,
    F_PERIOD_UNCERTAIN,
    F_PREDICTED,
    F_REJECTED,
)

# settings indices
S_DOF = 0
S_THETA_FIXED = 1
S_MAX_ITER = 2
S_TOL_MM = 3
S_ALPHA = 4
S_RES_GATE = 5
S_MAX_STEP_MM = 6
S_START_X = 7
S_START_Y = 8
S_THETA_RANGE = 9
S_ACQ_GRID = 10
S_ACCEL_STD = 11
S_UKF_ALPHA = 12
S_UKF_BETA = 13
S_UKF_KAPPA = 14
S_OUTLIER_GATE = 15
S_HUBER = 16
S_MIN_CHANNELS = 17
S_EST_AMP = 18
S_PITCH = 19
S_TOL_J = 20
S_LOST_SAMPLES = 21
S_ANG_ACCEL_STD = 22
S_AMP_STD = 23
S_MAX_SPEED = 24
S_SHORTCUT = 25
S_LAT_AX = 26  # the readings' symmetry lattice (magpipe.field.symmetry): a reduced basis, mm
S_LAT_AY = 27
S_LAT_BX = 28
S_LAT_BY = 29
N_SETTINGS = 30

# output columns
O_X = 0
O_Y = 1
O_TH = 2
O_SX = 3
O_SY = 4
O_STH = 5
O_RES = 6
O_ITER = 7
O_VALID = 8
O_FLAGS = 9
O_NIS = 10
O_AMP_A = 11
O_AMP_B = 12
N_OUT = 13

# event counters (int64 array)
E_REACQUIRED = 0
E_AMBIGUOUS = 1
E_LOST = 2
E_PREDICTED = 3
E_OUTSIDE = 4
E_INVALID = 5
E_UNCERTAIN = 6  # a gap the motion could not bridge: the period count from then on may be off
N_EVENTS = 7

CHI2_TIE = 4.0  # candidates whose costs differ by less (2 sigma) fit the readings alike


@njit(cache=True)
def weighted_cost(v, h, inv_var, use):
    """Sum of w r^2 over used channels, and the count of channels used."""
    j = 0.0
    n = 0
    for c in range(v.shape[0]):
        if use[c]:
            r = v[c] - h[c]
            j += inv_var[c] * r * r
            n += 1
    return j, n


@njit(cache=True)
def normal_equations(v, h, jac, inv_var, use, n_dof, huber):
    """Weighted normal equations at the current pose: (cost, J^T W J (3, 3), J^T W r (3,)).

    With ``huber`` > 0, channels whose normalized residual exceeds it are down-weighted
    (iteratively reweighted least squares with Huber's weights); the cost stays unweighted.
    """
    a = np.zeros((3, 3))
    g = np.zeros(3)
    cost = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a, g)
    return cost, a, g


@njit(cache=True)
def normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a, g):
    """:func:`normal_equations` into given ``a`` (3, 3) and ``g`` (3,); returns the cost."""
    for i in range(3):
        g[i] = 0.0
        for k in range(3):
            a[i, k] = 0.0
    cost = 0.0
    for c in range(v.shape[0]):
        if not use[c]:
            continue
        r = v[c] - h[c]
        w = inv_var[c]
        cost += w * r * r
        if huber > 0.0:
            z = abs(r) * np.sqrt(w)
            if z > huber:
                w = w * huber / z
        for i in range(n_dof):
            wi = w * jac[c, i]
            g[i] += wi * r
            for k in range(i + 1):
                a[i, k] += wi * jac[c, k]
    for i in range(n_dof):
        for k in range(i):
            a[k, i] = a[i, k]
    return cost


@njit(cache=True)
def _pivot_ok(d, scale):
    return d > 1e-13 * scale and np.isfinite(d)


@njit(cache=True)
def solve_sym(a, b, n, out):
    """Solve the n x n (n <= 3) symmetric positive system a out = b by Cholesky.

    Returns False where a is not positive definite (to ~1e-13 relative).  No allocation.
    """
    d = a[0, 0]
    if not _pivot_ok(d, abs(a[0, 0])):
        return False
    l00 = np.sqrt(d)
    y0 = b[0] / l00
    if n == 1:
        out[0] = y0 / l00
        return True
    l10 = a[1, 0] / l00
    d = a[1, 1] - l10 * l10
    if not _pivot_ok(d, abs(a[1, 1])):
        return False
    l11 = np.sqrt(d)
    y1 = (b[1] - l10 * y0) / l11
    if n == 2:
        out[1] = y1 / l11
        out[0] = (y0 - l10 * out[1]) / l00
        return True
    l20 = a[2, 0] / l00
    l21 = (a[2, 1] - l20 * l10) / l11
    d = a[2, 2] - l20 * l20 - l21 * l21
    if not _pivot_ok(d, abs(a[2, 2])):
        return False
    l22 = np.sqrt(d)
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    out[2] = y2 / l22
    out[1] = (y1 - l21 * out[2]) / l11
    out[0] = (y0 - l10 * out[1] - l20 * out[2]) / l00
    return True


@njit(cache=True)
def inverse_diag(a, n, out):
    """Diagonal of the inverse of the symmetric n x n (n <= 3) matrix a (inf where singular)."""
    if n == 1:
        out[0] = 1.0 / a[0, 0] if a[0, 0] > 0 else np.inf
        return
    if n == 2:
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        if not _pivot_ok(det, abs(a[0, 0] * a[1, 1])):
            out[0] = np.inf
            out[1] = np.inf
            return
        out[0] = a[1, 1] / det
        out[1] = a[0, 0] / det
        return
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    c22 = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = (
        a[0, 0] * c00
        - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
        + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0])
    )
    if not _pivot_ok(det, abs(a[0, 0] * a[1, 1] * a[2, 2])):
        out[0] = np.inf
        out[1] = np.inf
        out[2] = np.inf
        return
    out[0] = c00 / det
    out[1] = c11 / det
    out[2] = c22 / det


@njit(cache=True)
def gauss_newton_ws(v, inv_var, use, pose, n_dof, max_iter, tol_mm, huber, m, h, jac, outside, ws):
    """Refine ``pose`` in place by Levenberg-Marquardt-damped Gauss-Newton.

    Returns (cost, iterations, converged); ``h`` and ``jac`` hold the model at the
    returned pose.  ``m`` is the model's tuple of arrays (ModelArrays).
    """
    sc = ws_scratch(ws)
    return gauss_newton_core(
        v, inv_var, use, pose, n_dof, max_iter, tol_mm, huber, m, h, jac, outside, ws, False, False, sc
    )


@njit(cache=True, inline="always")
def ws_scratch(ws):
    """The Gauss-Newton and GLSDC loops' work arrays step, trial, g, g1 (3,), a, a1 (3, 3), as
    views into planes 9-11 of a model work array (for cold paths; the per-sample loop takes
    borrowed arrays of its own, :func:`magpipe.solvers.lstrack.ls_work`)."""
    return ws[9, 0], ws[9, 1], ws[9, 2], ws[9, 3], ws[10], ws[11]


@njit(cache=True)
def step_norm(step, n_dof):
    """A step's size in mm (theta counted as 100 mm x rad: 1 mrad ~ 0.1 mm at 100 mm)."""
    smax = 0.0
    for i in range(n_dof):
        s = abs(step[i]) * (100.0 if i == 2 else 1.0)
        if s > smax:
            smax = s
    return smax


@njit(cache=True, inline="always")
def step_error_mm(smax, k):
    """Bound on the error a Gauss-Newton step of size ``smax`` (mm) leaves: 2 k smax^2, with k
    the fundamental's wavenumber (the model's curvature over the step).  The test of both
    convergence and the linear shortcut (nls and glsdc)."""
    return 2.0 * k * smax * smax


@njit(cache=True)
def linear_move(v, inv_var, use, pose, step, scale, n_dof, h, jac):
    """Move ``pose`` by ``scale * step`` on the model linearized at ``pose``: h += J dx.

    ``jac`` stays the Jacobian at the old pose.  Returns the weighted cost at the new pose.
    """
    for i in range(n_dof):
        pose[i] += scale * step[i]
    for c in range(h.shape[0]):
        d = 0.0
        for i in range(n_dof):
            d += jac[c, i] * step[i]
        h[c] += scale * d
    cost, _ = weighted_cost(v, h, inv_var, use)
    return cost


@njit(cache=True, inline="always")
def gauss_newton_core(
    v, inv_var, use, pose, n_dof, max_iter, tol_mm, huber, m, h, jac, outside, ws, have_h, shortcut, sc
):
    """:func:`gauss_newton_ws`; with ``have_h`` the caller has h, jac at ``pose`` already.

    Converged when a step is below ``tol_mm``, or when the error a Gauss-Newton step
    leaves (quadratic in the step: ~ k step^2 with k the fundamental's wavenumber)
    is below it.  With ``shortcut`` (plain least squares only), a first step that small
    is taken on the linearized model: the readings there are ``h + J step``, which differ
    from the model's by less than the step's own error, so no evaluation is spent on
    checking it (a warm-started tracker's usual sample: one model evaluation).  ``sc`` holds
    the work arrays step, trial, g, g1, a, a1 (:func:`ws_scratch`).
    """
    step, trial, g, g1, a, a1 = sc
    lam = 0.0
    if not have_h:
        predict_m(pose, m, h, jac, outside, ws)
    cost = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a, g)
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        if lam > 0.0:
            for i in range(n_dof):
                a[i, i] *= 1.0 + lam
        if not solve_sym(a, g, n_dof, step):
            break
        smax = step_norm(step, n_dof)
        if shortcut and it == 1 and huber == 0.0 and step_error_mm(smax, m[6]) < tol_mm:
            cost = linear_move(v, inv_var, use, pose, step, 1.0, n_dof, h, jac)
            converged = True
            break
        for i in range(3):
            trial[i] = pose[i]
        for i in range(n_dof):
            trial[i] += step[i]
        predict_m(trial, m, h, jac, outside, ws)
        c1 = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a1, g1)
        if c1 <= cost * (1.0 + 1e-12) or not np.isfinite(cost):
            for i in range(3):
                pose[i] = trial[i]
            cost = c1
            a, a1 = a1, a
            g, g1 = g1, g
            lam = 0.0 if lam < 1e-3 else lam * 0.1
            if smax < tol_mm or (lam == 0.0 and step_error_mm(smax, m[6]) < tol_mm):
                converged = True
                break
        else:
            lam = 1e-2 if lam == 0.0 else lam * 10.0
            predict_m(pose, m, h, jac, outside, ws)
            cost = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a, g)
            if lam > 1e8 or smax < tol_mm:
                converged = smax < tol_mm
                break
    return cost, it, converged


@njit(cache=True, inline="always")
def lattice_fold(dx, dy, st):
    """The vector of the readings' symmetry lattice nearest (dx, dy) mm: (sx, sy).

    Poses a lattice vector apart read alike (every pitch; every (p/2, p/2) on a crossed
    matrix), so an acquisition folds its fix onto the cell nearest its centre."""
    ax = st[S_LAT_AX]
    ay = st[S_LAT_AY]
    bx = st[S_LAT_BX]
    by = st[S_LAT_BY]
    det = ax * by - ay * bx
    i0 = np.floor((by * dx - bx * dy) / det)
    j0 = np.floor((-ay * dx + ax * dy) / det)
    best = np.inf
    sx = 0.0
    sy = 0.0
    for di in range(-1, 3):
        for dj in range(-1, 3):
            px = (i0 + di) * ax + (j0 + dj) * bx
            py = (i0 + di) * ay + (j0 + dj) * by
            d = (dx - px) * (dx - px) + (dy - py) * (dy - py)
            if d < best:
                best = d
                sx = px
                sy = py
    return sx, sy


@njit(cache=True, inline="always")
def lookalike_mm(st):
    """Distance to the nearest pose that reads alike: the lattice's shortest vector, mm."""
    return np.hypot(st[S_LAT_AX], st[S_LAT_AY])


@njit(cache=True, inline="always")
def motion_reach_mm(dt, st, have_velocity):
    """How far (mm, ~2 sigma) the platen may be from a constant-velocity prediction ``dt``
    seconds on: 2 x (1/2 accel_std dt^2), and any speed up to the limit where no velocity
    is known.  Past half the look-alike distance the motion cannot tell twins apart."""
    r = st[S_ACCEL_STD] * dt * dt
    if not have_velocity:
        r += st[S_MAX_SPEED] * dt
    return r


@njit(cache=True)
def acquire_ws(
    v,
    inv_var,
    use,
    n_dof,
    theta_fixed,
    center_x,
    center_y,
    theta_range,
    grid_n,
    st,
    huber,
    m,
    h,
    jac,
    outside,
    best_pose,
    ws,
    decide_mm,
):
    """Global search over one pitch (and theta): coarse grid, then Gauss-Newton from the best.

    Every candidate is folded by the readings' symmetry lattice onto the cell nearest
    (center_x, center_y) (the start hint or the motion's prediction), where look-alike
    twins coincide.  Among the candidates that fit within ``CHI2_TIE`` of the best, the one
    nearest the centre wins, never one with a marginally lower cost.  Returns (cost,
    ambiguous): ambiguous when another distinct pose (farther than pitch/20) fits as well
    and lies within ``decide_mm`` as near the centre, so the centre cannot decide.
    """
    pitch = st[S_PITCH]
    n_th = 1 if n_dof == 2 else max(3, int(2.0 * theta_range / np.deg2rad(4.0)) + 1)
    n_keep = 6
    keep_cost = np.full(n_keep, np.inf)
    keep_pose = np.zeros((n_keep, 3))
    pose = np.zeros(3)
    for it in range(n_th):
        th = theta_fixed if n_th == 1 else -theta_range + 2.0 * theta_range * it / (n_th - 1)
        for ix in range(grid_n):
            for iy in range(grid_n):
                pose[0] = center_x + pitch * (ix / grid_n - 0.5)
                pose[1] = center_y + pitch * (iy / grid_n - 0.5)
                pose[2] = th
                predict_m(pose, m, h, jac, outside, ws)
                c, _ = weighted_cost(v, h, inv_var, use)
                worst = 0
                for q in range(1, n_keep):
                    if keep_cost[q] > keep_cost[worst]:
                        worst = q
                if c < keep_cost[worst]:
                    keep_cost[worst] = c
                    keep_pose[worst, 0] = pose[0]
                    keep_pose[worst, 1] = pose[1]
                    keep_pose[worst, 2] = pose[2]
    ref_cost = np.full(n_keep, np.inf)
    ref_pose = np.zeros((n_keep, 3))
    ref_d = np.full(n_keep, np.inf)
    for q in range(n_keep):
        if not np.isfinite(keep_cost[q]):
            continue
        for i in range(3):
            pose[i] = keep_pose[q, i]
        c, _, _ = gauss_newton_ws(v, inv_var, use, pose, n_dof, 30, 1e-7, huber, m, h, jac, outside, ws)
        # fold onto the lattice cell nearest the centre; a model with residual maps is
        # not periodic, so refine again where the fold moved the pose
        sx, sy = lattice_fold(pose[0] - center_x, pose[1] - center_y, st)
        if sx != 0.0 or sy != 0.0:
            pose[0] -= sx
            pose[1] -= sy
            if m[8].shape[2] > 0:
                c, _, _ = gauss_newton_ws(
                    v, inv_var, use, pose, n_dof, 30, 1e-7, huber, m, h, jac, outside, ws
                )
        ref_cost[q] = c
        for i in range(3):
            ref_pose[q, i] = pose[i]
        ref_d[q] = np.hypot(pose[0] - center_x, pose[1] - center_y) + 100.0 * abs(pose[2] - theta_fixed)
    # the best fit; of fits alike, the one nearest the centre where it is a look-alike (a pose
    # a quarter of the look-alike distance or more away: another period cell, not a nearby
    # local minimum, where the lower cost decides), the best of the candidates that found it
    b = 0
    for q in range(1, n_keep):
        if ref_cost[q] < ref_cost[b]:
            b = q
    c_min = ref_cost[b]
    near = b
    for q in range(n_keep):
        if ref_cost[q] <= c_min + CHI2_TIE and ref_d[q] < ref_d[near]:
            near = q
    far = 0.25 * lookalike_mm(st)
    if _separation(ref_pose, near, b, st) > far:
        b = near
        for q in range(n_keep):
            if ref_cost[q] < ref_cost[b] and _separation(ref_pose, q, near, st) <= far:
                b = q
    for i in range(3):
        best_pose[i] = ref_pose[b, i]
    ambiguous = False
    for q in range(n_keep):
        if q == b or not ref_cost[q] <= c_min + CHI2_TIE:
            continue
        if _distinct(ref_pose, q, b, st, pitch) and ref_d[q] < ref_d[b] + decide_mm:
            ambiguous = True
    return ref_cost[b], ambiguous


@njit(cache=True, inline="always")
def _separation(poses, q, b, st):
    """Distance (mm) of candidate poses q and b modulo the readings' symmetry lattice, theta
    counted as 100 mm x rad (the larger of the two)."""
    dx = poses[q, 0] - poses[b, 0]
    dy = poses[q, 1] - poses[b, 1]
    sx, sy = lattice_fold(dx, dy, st)
    return max(np.hypot(dx - sx, dy - sy), abs(poses[q, 2] - poses[b, 2]) * 100.0)


@njit(cache=True, inline="always")
def _distinct(poses, q, b, st, pitch):
    """True where candidate poses q and b are different poses: farther apart than pitch/20."""
    return _separation(poses, q, b, st) > pitch / 20.0


@njit(cache=True)
def select_channels(v, use):
    """Mark finite readings as usable; return their count."""
    n = 0
    for c in range(v.shape[0]):
        use[c] = np.isfinite(v[c])
        if use[c]:
            n += 1
    return n


@njit(cache=True, inline="always")
def has_outside_noise(st, m):
    """True where the settings carry the noise to use outside the model's residual maps."""
    return st.shape[0] > N_SETTINGS and m[8].shape[2] > 0


@njit(cache=True, inline="always")
def outside_weights(pose, known, st, m, inv_var_in, inv_var, h, jac, outside, ws):
    """Set ``inv_var`` (C,): channels of sensors outside a residual map at ``pose`` (all of them
    where the pose is not ``known``) weigh with the plain model's residual (``st``'s first
    tail).  Where ``st`` has a second tail (each channel's map error slope squared, V^2/mm^2,
    then the hole distance, mm) and the maps their distances to the samples, a channel on its
    sensor's fitted grid weighs with its noise plus the map error at its distance d
    (:mod:`magpipe.fieldmap_trust`): ``1 / (1 / inv_var_in + slope^2 g^2)``, ``g = d`` up to the
    hole distance and growing as d^2 beyond it; in a hole never less than the plain model's."""
    if known:
        predict_m(pose, m, h, jac, outside, ws)
    n_c = inv_var.shape[0]
    graded = known and st.shape[0] > N_SETTINGS + 2 * n_c and m[8].shape[1] > 4
    far = st[N_SETTINGS + 2 * n_c] if graded else 1.0
    for c in range(n_c):
        si = m[4][c]
        inv_plain = st[N_SETTINGS + c]
        d = sample_distance(pose, si, m, ws) if graded and inv_var_in[c] > 0.0 else -1.0
        if not known or (outside[si] != 0 and d < 0.0):
            inv_var[c] = inv_plain
        elif d >= 0.0:
            g = d * max(1.0, d / far)
            iv = 1.0 / (1.0 / inv_var_in[c] + st[N_SETTINGS + n_c + c] * g * g)
            inv_var[c] = iv if outside[si] == 0 else max(iv, inv_plain)
        else:
            inv_var[c] = inv_var_in[c]


@njit(cache=True, inline="always")
def sample_distance(pose, si, m, ws):
    """Distance (mm) from sensor ``si``'s point at ``pose`` to the calibration's samples: the
    residual map's planes 4-7 at the quarter of its cell the point lies in; -1 off the fitted
    grid (the taper band and beyond).  ``ws`` must hold the pose's heading's sensor offsets
    (plane 6, set by a model call at the pose)."""
    mc = m[8]
    step = m[10]
    gu = (pose[0] + ws[6, si, 4] - m[9][si, 0]) / step
    gv = (pose[1] + ws[6, si, 5] - m[9][si, 1]) / step
    iu = int(np.floor(gu))
    iv = int(np.floor(gv))
    bx = (mc.shape[2] - m[11][si, 0]) // 2
    by = (mc.shape[3] - m[11][si, 1]) // 2
    if iu < bx or iv < by or iu + 3 >= bx + m[11][si, 0] or iv + 3 >= by + m[11][si, 1]:
        return -1.0
    a = 1 if gu - iu >= 0.5 else 0
    b = 1 if gv - iv >= 0.5 else 0
    return mc[si, 4 + 2 * a + b, iu, iv]
