"""The field maps' sparse least squares: design rows, curvature penalty, normal equations, solves.

Each channel's readings (minus the plain model) are linear in its sensor's map coefficients
(and a few head parameters): :func:`design_rows` (body-frame rotation of the world
components, optionally the x/y gain column) and :func:`design_rows_weighted` (components
scaled per sample, dense parameter columns) give the sparse rows; :class:`NormalEquations`
accumulates A'A, A'r, r'r per channel over batches, apart for the training rows and the
held-out ones (every :data:`HOLDOUT_EVERY`-th sample, or stretch of track:
:func:`pose_batches`); :func:`solve_maps` and
:func:`solve_maps_and_params` solve with the curvature penalty of :func:`curvature_penalty`
(the latter also with a penalty on the maps' curl, :func:`curl_rows`), :func:`choose_smooth`
picks its weight by the held-out residual, and :func:`solve_sensor_maps` solves one sensor's
maps with it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .field.basis import sensor_world_xy
from .field.bspline import bspline3_weights, grid_cells
from .fit_data import check_reference
from .io.log import log_batches

__all__ = [
    "SMOOTH_CANDIDATES",
    "SMOOTH_RANGE",
    "HOLDOUT_EVERY",
    "batches",
    "ref_poses",
    "pose_batches",
    "fold_sets",
    "curvature_penalty",
    "curl_rows",
    "spline_terms",
    "design_rows",
    "design_rows_weighted",
    "NormalEquations",
    "solve_maps",
    "solve_maps_and_params",
    "choose_smooth",
    "SensorSolution",
    "solve_sensor_maps",
]


SMOOTH_CANDIDATES = (1e-3, 1e-2, 1e-1, 1.0)
SMOOTH_RANGE = (1e-7, 1e3)  # auto goes past the candidates' ends up to these
HOLDOUT_EVERY = 5  # sample i is held out (for choosing the smoothing) when i % 5 == 2
_BATCH = 200_000


def batches(source, batch_rows=_BATCH):
    """Log batches of a log in memory or a log file, 200k rows each (io.log.log_batches)."""
    return log_batches(source, batch_rows)


def ref_poses(lg, path):
    """The log's reference poses (N, 3) and which are finite; refused without a reference."""
    check_reference(lg, path, "field calibration")
    poses = lg.ref_pose()
    return poses, np.all(np.isfinite(poses), axis=1)


def pose_batches(source, path, block_mm=None, sensors=None):
    """(poses (n, 3), readings (n, C), fold (n,) int) of each batch's rows with a finite
    reference pose; ``fold``: which rows are held out (see :func:`fold_sets`).

    Without ``block_mm``, fold 1 is every :data:`HOLDOUT_EVERY`-th row of the log, fold 0 the
    rest.  With it, bit 0 of the fold holds out whole stretches of track: the path is cut
    into blocks ``block_mm`` long (the farthest of the ``sensors``' world points' path, so a
    turn counts at the sensors' lever arm) and every :data:`HOLDOUT_EVERY`-th block is held
    out, so the held-out residual is the map's between passes and across the run's holes,
    not next to a training sample; bit 1 holds out every :data:`HOLDOUT_EVERY`-th row (the
    map's error next to its samples: the solvers' noise).
    """
    row0 = 0
    arc, last = 0.0, None
    for lg in batches(source):
        poses, ok = ref_poses(lg, path)
        idx = np.arange(row0, row0 + len(lg))
        row0 += len(lg)
        if not ok.any():
            continue
        p = poses[ok]
        row = (idx[ok] % HOLDOUT_EVERY == 2).astype(np.int64)
        if block_mm is None:
            fold = row
        else:
            pts = np.stack([sensor_world_xy(p, s.x_mm, s.y_mm) for s in sensors], axis=1)  # (n, S, 2)
            prev = pts[:1] if last is None else last[None]
            seg = np.linalg.norm(np.diff(np.concatenate([prev, pts]), axis=0), axis=2).max(axis=1)
            s_row = arc + np.cumsum(seg)
            arc, last = float(s_row[-1]), pts[-1].copy()
            fold = (np.floor(s_row / block_mm).astype(np.int64) % HOLDOUT_EVERY == 2) + 2 * row
        yield p, lg.readings_v[ok], fold


def fold_sets(block_mm):
    """(the number of folds, the choice's training folds, its held-out folds, the noise's
    training folds, its held-out folds) of :func:`pose_batches` with or without blocks."""
    if block_mm is None:
        return 2, (0,), (1,), (0,), (1,)
    return 4, (0, 2), (1, 3), (0, 1), (2, 3)


def curvature_penalty(gx, gy, n_comp):
    """Curvature penalty (sparse, interleaved components): D2x'D2x + D2y'D2y + 2 Dxy'Dxy."""
    import scipy.sparse as sp

    def d(n, order):
        return sp.diags(
            [[1.0, -1.0], [1.0, -2.0, 1.0]][order - 1], list(range(order + 1)), shape=(max(n - order, 0), n)
        )

    ix, iy = sp.identity(gx), sp.identity(gy)
    d2x, d2y = sp.kron(d(gx, 2), iy), sp.kron(ix, d(gy, 2))
    dxy = sp.kron(d(gx, 1), d(gy, 1))
    p = d2x.T @ d2x + d2y.T @ d2y + 2.0 * (dxy.T @ dxy)
    return sp.kron(p, sp.identity(n_comp)).tocsc()


def _bspline3_slopes(u):
    """d/du of :func:`~magpipe.field.bspline.bspline3_weights` (N, 4)."""
    u = np.asarray(u, float)
    return np.stack([-0.5 * (1 - u) ** 2, -2 * u + 1.5 * u * u, 0.5 + u - 1.5 * u * u, 0.5 * u * u], axis=-1)


CURL_POINTS = (0.25, 0.75)  # where in each cell (fractions of a step, both ways) the curl is taken


def curl_rows(origin, step, shape):
    """Sparse rows (P, Gx*Gy*2) giving the in-plane curl ``dMy/dx - dMx/dy`` (V/mm) of a map of
    x and y components (interleaved) at ``len(CURL_POINTS)**2`` points in every cell whose
    knots are all on the grid, and those points' world coordinates (P,), (P,)."""
    import scipy.sparse as sp

    nu, nv = shape[0] - 3, shape[1] - 3
    f = np.asarray(CURL_POINTS, float)
    iu, iv, fu, fv = (a.ravel() for a in np.meshgrid(np.arange(nu), np.arange(nv), f, f, indexing="ij"))
    wu, wv = bspline3_weights(fu), bspline3_weights(fv)
    du, dv = _bspline3_slopes(fu) / step, _bspline3_slopes(fv) / step
    a, b = np.repeat(np.arange(4), 4), np.tile(np.arange(4), 4)
    node = (iu[:, None] + a) * shape[1] + (iv[:, None] + b)  # (P, 16)
    d_my_dx = du[:, a] * wv[:, b]
    d_mx_dy = wu[:, a] * dv[:, b]
    data = np.concatenate([-d_mx_dy, d_my_dx], axis=1)
    cols = np.concatenate([node * 2, node * 2 + 1], axis=1)
    rows = np.repeat(np.arange(len(iu)), 32)
    c = sp.csr_matrix((data.ravel(), (rows, cols.ravel())), shape=(len(iu), shape[0] * shape[1] * 2))
    return c, origin[0] + (iu + fu) * step, origin[1] + (iv + fv) * step


def spline_terms(px, py, origin, step, shape):
    """The 16 B-spline weights (n, 16) of world points on a grid and their knots' flat
    indices (n, 16) (ix-major); the points must lie on the grid."""
    iu, iv, u, v, _ = grid_cells(px, py, origin, step, shape)
    wu, wv = bspline3_weights(u), bspline3_weights(v)
    w16 = (wu[:, :, None] * wv[:, None, :]).reshape(len(iu), 16)
    a, b = np.repeat(np.arange(4), 4), np.tile(np.arange(4), 4)
    return w16, (iu[:, None] + a) * shape[1] + (iv[:, None] + b)


def design_rows(px, py, th, origin, step, shape, comps, axis, gain_col=None):
    """Sparse rows (n, Gx*Gy*n_comp [+ 1]) of one channel: the map's coefficients -> the reading.

    ``gain_col`` (n,), for a two-axis sensor: the last column, the reading's share of the
    sensor's x/y gain difference (see :func:`fit_field_map`).
    """
    import scipy.sparse as sp

    w16, node = spline_terms(px, py, origin, step, shape)
    n, n_comp = len(px), len(comps)
    c, s = np.cos(th), np.sin(th)
    data, cols = [], []
    for ci, j in enumerate(comps):
        if axis == "x":
            f = c if j == 0 else (s if j == 1 else None)
        elif axis == "y":
            f = -s if j == 0 else (c if j == 1 else None)
        else:
            f = 1.0 if j == 2 else None
        if f is None:
            continue
        data.append(w16 * np.reshape(f, (-1, 1)) if np.ndim(f) else w16)
        cols.append(node * n_comp + ci)
    n_map = shape[0] * shape[1] * n_comp
    if gain_col is not None:
        data.append(np.reshape(gain_col, (-1, 1)))
        cols.append(np.full((n, 1), n_map))
    data = np.concatenate(data, axis=1)
    cols = np.concatenate(cols, axis=1)
    rows = np.repeat(np.arange(n), data.shape[1])
    n_col = n_map + (gain_col is not None)
    return sp.csr_matrix((data.ravel(), (rows, cols.ravel())), shape=(n, n_col))


def design_rows_weighted(px, py, origin, step, shape, factors, extra):
    """Sparse rows (n, Gx*Gy*len(factors) + P): the map's coefficients (component ci scaled
    by ``factors[ci]`` (n,)) and ``extra`` (n, P) dense columns, to the reading."""
    import scipy.sparse as sp

    w16, node = spline_terms(px, py, origin, step, shape)
    n, n_comp = len(px), len(factors)
    n_map = shape[0] * shape[1] * n_comp
    data = [w16 * f[:, None] for f in factors] + [extra]
    cols = [node * n_comp + ci for ci in range(n_comp)] + [
        np.broadcast_to(n_map + np.arange(extra.shape[1]), extra.shape)
    ]
    data = np.concatenate(data, axis=1)
    cols = np.concatenate(cols, axis=1)
    rows = np.repeat(np.arange(n), data.shape[1])
    return sp.csr_matrix((data.ravel(), (rows, cols.ravel())), shape=(n, n_map + extra.shape[1]))


class NormalEquations:
    """Accumulated normal equations of one channel, for the training and held-out rows."""

    def __init__(self, n_folds=2):
        self.n = [None] * n_folds  # A'A
        self.b = [None] * n_folds  # A'r
        self.rr = [0.0] * n_folds  # r'r
        self.count = [0] * n_folds

    def add(self, a, r, fold):
        ata, atr = (a.T @ a).tocsc(), a.T @ r
        self.n[fold] = ata if self.n[fold] is None else self.n[fold] + ata
        self.b[fold] = atr if self.b[fold] is None else self.b[fold] + atr
        self.rr[fold] += float(r @ r)
        self.count[fold] += len(r)

    def ss(self, c, folds=None):
        """Residual sum of squares of coefficients c over the given folds (None: all)."""
        out = 0.0
        for f in range(len(self.n)) if folds is None else folds:
            if self.n[f] is not None:
                out += self.rr[f] - 2.0 * float(c @ self.b[f]) + float(c @ (self.n[f] @ c))
        return max(out, 0.0)

    def n_rows(self, folds=None):
        """Rows in the given folds (None: all)."""
        return sum(self.count[f] for f in (range(len(self.count)) if folds is None else folds))

    def total(self, folds, w):
        """(w A'A, w A'r) summed over folds (None when no rows)."""
        mats = [(self.n[f], self.b[f]) for f in folds if self.n[f] is not None]
        if not mats:
            return None, None
        m_sum, b_sum = mats[0]
        for m, b in mats[1:]:
            m_sum, b_sum = m_sum + m, b_sum + b
        return w * m_sum, w * b_sum


def solve_maps(sensor_nes, weights, penalty, smooth, folds, n_coef, x0=None):
    """Coefficients minimizing the weighted residual plus the curvature penalty.

    Conjugate gradients on the normal equations (Jacobi preconditioner): memory stays at
    the matrix's nonzeros for grids of a few hundred knots a side, where a sparse LU
    fills in badly; a direct solve is the fallback should CG not converge.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import cg, spsolve

    a = sp.csr_matrix((n_coef, n_coef))
    b = np.zeros(n_coef)
    for ne, w in zip(sensor_nes, weights, strict=True):
        m, v = ne.total(folds, w)
        if m is not None:
            a = a + m
            b = b + v
    diag = a.diagonal()
    lam = smooth * max(float(diag.mean()), 1e-300)
    mat = (a + lam * penalty).tocsr()
    d = mat.diagonal()
    pre = sp.diags(np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 1.0))
    x, info = cg(mat, b, x0=x0, rtol=1e-10, atol=0.0, M=pre, maxiter=max(1000, 10 * n_coef))
    if info != 0:
        x = spsolve(mat.tocsc(), b, permc_spec="MMD_AT_PLUS_A")
    return x


def solve_maps_and_params(nes_s, wts, pen, smooth, folds, n_map, free, curl=None):
    """:func:`solve_maps` for maps and a few unpenalized parameters (``free`` (P,) those fitted,
    the rest held at zero): the parameters by their Schur complement, the maps by one
    sparse factorization (the parameters' dense columns would slow conjugate gradients).

    ``curl``: (C'C, C'f, weight) of a penalty ``weight |C m + f|^2`` on the maps ``m`` (the
    in-plane curl of the maps plus the plain model's, :func:`curl_rows`), weight relative to
    the mean data weight per coefficient, as ``smooth``."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    a, b = None, None
    for ne, w in zip(nes_s, wts, strict=True):
        m, v = ne.total(folds, w)
        if m is not None:
            a, b = (m, v) if a is None else (a + m, b + v)
    a = sp.csr_matrix(a)
    lam = smooth * max(float(a.diagonal()[:n_map].mean()), 1e-300)
    idx = np.flatnonzero(free) + n_map
    amm = a[:n_map, :n_map] + lam * pen
    bm = b[:n_map]
    if curl is not None:
        ctc, ctf, kappa = curl
        lam_c = kappa * lam / smooth
        amm, bm = amm + lam_c * ctc, bm - lam_c * ctf
    amp = a[:n_map][:, idx].toarray()
    # symmetric positive definite: SuperLU's symmetric mode (an A + A' ordering, no pivoting)
    # fills in a quarter less than COLAMD and factorizes 3x faster (2340 unknowns: 0.03 s
    # against 0.09-0.10 s, the same residual)
    lu = splu(amm.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    x = lu.solve(np.column_stack([bm, amp]))
    p = np.zeros(0)
    if len(idx):
        schur = a[idx][:, idx].toarray() - amp.T @ x[:, 1:]
        p = np.linalg.lstsq(schur, b[idx] - amp.T @ x[:, 0], rcond=1e-12)[0]
    out = np.zeros(n_map + len(free))
    out[:n_map] = x[:, 0] - x[:, 1:] @ p
    out[idx] = p
    return out


def choose_smooth(nes_s, wts, pen, n_coef, smooth, x0=None, train=(0,), held=(1,)):
    """(smoothing, coefficients on the training rows, the candidates' held-out residuals or
    None): ``smooth`` as given, or for ``auto`` the candidate with the least held-out residual
    (fitted on the folds ``train``, scored on the folds ``held``)."""
    if smooth != "auto":
        return smooth, solve_maps(nes_s, wts, pen, smooth, train, n_coef, x0=x0), None
    n_ho = sum(ne.n_rows(held) for ne in nes_s)

    def held_out(cand, x0):
        c = solve_maps(nes_s, wts, pen, cand, train, n_coef, x0=x0)
        ss = sum(wt * ne.ss(c, held) for ne, wt in zip(nes_s, wts, strict=True))
        return float(np.sqrt(ss / max(n_ho, 1) / np.mean(wts))), c

    trial = {}
    c = x0
    for cand in sorted(SMOOTH_CANDIDATES, reverse=True):  # smooth to rough: warm starts
        trial[cand] = held_out(cand, c)
        c = trial[cand][1]
    # the best at an end of the range: carry on past it, a decade at a time
    while True:
        best = min(trial, key=lambda k: trial[k][0])
        s_lo, s_hi = min(trial), max(trial)
        if best == s_lo and s_lo / 10 >= SMOOTH_RANGE[0]:
            trial[s_lo / 10] = held_out(s_lo / 10, trial[s_lo][1])
        elif best == s_hi and s_hi * 10 <= SMOOTH_RANGE[1]:
            trial[s_hi * 10] = held_out(s_hi * 10, trial[s_hi][1])
        else:
            break
    return best, trial[best][1], [{"smooth": k, "holdout_rms_v": trial[k][0]} for k in sorted(trial)]


class SensorSolution(NamedTuple):
    """One sensor's maps solved (:func:`solve_sensor_maps`)."""

    smooth: float  # the maps' smoothing
    head_smooth: float  # the smoothing the head's parameters are fitted with
    trial: object  # the candidates tried with stretches of track held out (None: not chosen)
    trial_rows: object  # and with every 5th sample held out (None: not tried)
    c_tr: np.ndarray  # on the training rows: the held-out score
    c_n: np.ndarray  # on the training rows of the every-5th split: the solvers' noise
    c_all: np.ndarray  # on every row at ``smooth``: the residual after, the gain ratio
    c: np.ndarray  # the maps kept (at ``head_smooth`` where the head is fitted)


def solve_sensor_maps(nes_s, wts, grid, smooth, folds, head):
    """Solve one sensor's maps from its normal equations ``nes_s`` (one per axis) on the
    ``grid`` (shape, components, whether a gain ratio is fitted): the smoothing chosen with
    stretches of track held out and, where that split is not the every-5th-sample one, the
    heavier of both choices; ``head``: the head's parameters will be fitted with these maps.
    Returns a :class:`SensorSolution`."""
    train, test, train_n, test_n, every = folds
    shape, n_comp, with_gain = grid
    n_coef = shape[0] * shape[1] * n_comp + int(with_gain)
    pen = curvature_penalty(shape[0], shape[1], n_comp)
    if with_gain:  # the gain difference is not smoothed
        import scipy.sparse as sp

        pen = sp.block_diag([pen, sp.csc_matrix((1, 1))]).tocsc()
    chosen, c_tr, trial = choose_smooth(nes_s, wts, pen, n_coef, smooth, train=train, held=test)
    smooth_n, c_h, trial_n = chosen, None, None
    if smooth == "auto" and train_n != train:
        # every 5th sample held out chooses too: the maps take the heavier of the two
        # choices (the stretches alone can choose a lighter smoothing that leaves the
        # maps' noise where they are well sampled)
        smooth_n, c_h, trial_n = choose_smooth(nes_s, wts, pen, n_coef, smooth, train=train_n, held=test_n)
        if smooth_n > chosen:
            chosen = smooth_n
            c_tr = solve_maps(nes_s, wts, pen, smooth_n, train, n_coef, x0=c_tr)
    c = solve_maps(nes_s, wts, pen, chosen, every, n_coef, x0=c_tr)
    c_n = c_tr if train_n == train else solve_maps(nes_s, wts, pen, chosen, train_n, n_coef, x0=c)
    c_all, head_smooth = c, chosen
    if head and train_n != train:
        # the head's parameters are fitted with maps smoothed as every 5th sample held out
        # says: the stretches' heavier smoothing biases the maps where they are well
        # sampled, and the axes and tilts would take the bias
        if smooth != "auto":
            smooth_n, c_h, _ = choose_smooth(nes_s, wts, pen, n_coef, smooth, train=train_n, held=test_n)
        head_smooth = smooth_n
        c = solve_maps(nes_s, wts, pen, head_smooth, every, n_coef, x0=c_h)
    return SensorSolution(chosen, head_smooth, trial, trial_n, c_tr, c_n, c_all, c)
