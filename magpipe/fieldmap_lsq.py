"""The field maps' sparse least squares: design rows, curvature penalty, normal equations, solves.

Each channel's readings (minus the plain model) are linear in its sensor's map coefficients
(and a few head parameters): :func:`design_rows` (body-frame rotation of the world
components, optionally the x/y gain column) and :func:`design_rows_weighted` (components
scaled per sample, dense parameter columns) give the sparse rows; :class:`NormalEquations`
accumulates A'A, A'r, r'r per channel over batches, apart for the training rows and the
held-out ones (every :data:`HOLDOUT_EVERY`-th sample, or stretch of track:
:func:`pose_batches`); :func:`solve_maps` and
:func:`solve_maps_and_params` solve with the curvature penalty of :func:`curvature_penalty`,
and :func:`choose_smooth` picks its weight by the held-out residual.
"""

from __future__ import annotations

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
    "spline_terms",
    "design_rows",
    "design_rows_weighted",
    "NormalEquations",
    "solve_maps",
    "solve_maps_and_params",
    "choose_smooth",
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


def solve_maps_and_params(nes_s, wts, pen, smooth, folds, n_map, free):
    """:func:`solve_maps` for maps and a few unpenalized parameters (``free`` (P,) those fitted,
    the rest held at zero): the parameters by their Schur complement, the maps by one
    sparse factorization (the parameters' dense columns would slow conjugate gradients)."""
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
    amm = (a[:n_map, :n_map] + lam * pen).tocsc()
    amp = a[:n_map][:, idx].toarray()
    lu = splu(amm, permc_spec="COLAMD")
    x = lu.solve(np.column_stack([b[:n_map], amp]))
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
