"""Field-map calibration: per-sensor residual maps of the field on top of the Fourier model.

On a real magnet matrix the model error comes from the magnets themselves, so it
belongs to the field, not to the pose.  For each sensor, the readings of a
calibration run (with a reference) minus the model's prediction at the reference
pose are fitted by a smooth map of the sensor's *world* field components over the
world positions it swept: a uniform cubic B-spline grid (step ``step_mm``) per
component, with the body-frame rotation of two-axis readings handled as in
:mod:`magpipe.fit` (an x channel reads ``cos(th) Mx + sin(th) My``, a y channel
``-sin(th) Mx + cos(th) My``, a z channel ``Mz``).

The fit is a sparse linear least-squares problem, regularized by a curvature
penalty (second differences along X and Y plus the mixed difference) of weight
``smooth`` times the mean data weight per coefficient; ``smooth="auto"`` picks it
per sensor by the residual of every 5th sample held out.  Solved on the normal
equations (``scipy.sparse``; preconditioned conjugate gradients, ``spsolve`` as the
fallback); the data go through in batches (three passes: extent, coverage, normal
equations), so memory stays bounded.  The log's ``z_mm``, if any, is not used: the
map holds at the model's gap.

Never extrapolated: each sensor's grid covers only a rectangle of cells
(``step_mm`` square) that each hold at least ``min_count`` of its samples.  The
model format stores one grid shape for all sensors, so the rectangle is the
largest size that fits inside every sensor's covered cells, placed per sensor.  A
sensor outside its rectangle gets no correction and the solvers flag the sample
(``F_OUTSIDE_MAP``).  Evaluation follows :mod:`magpipe.field.kernels`:
``gu = (px - origin) / step``, ``iu = floor(gu)``, coefficients ``iu .. iu+3`` with
the uniform cubic B-spline weights of ``gu - iu``; inside iff ``0 <= iu`` and
``iu + 3 < G``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import InputError, ModelError
from .field.basis import sensor_world_xy
from .field.model import FieldModel, ResidualMap, load_model
from .field.model import world_components as _world_components
from .io.log import Log, iter_log

__all__ = [
    "FieldCalResult",
    "fit_field_map",
    "calibrate_field",
    "residual_field_v",
    "bspline3_weights",
    "DEFAULT_STEP_MM",
    "STEP_LADDER",
    "step_candidates",
    "taper_knots",
    "SMOOTH_CANDIDATES",
]

DEFAULT_STEP_MM = "auto"
STEP_LADDER = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8.0)  # mm, about sqrt(2) apart
STEP_GAIN = 0.97  # a finer step must cut the held-out residual by 3 % to be tried further
MAX_KNOTS = 30_000  # knots per sensor map that auto may choose (the solve's memory and time)
GAP_TOL_MM = 1e-3
SMOOTH_CANDIDATES = (1e-3, 1e-2, 1e-1, 1.0)
SMOOTH_RANGE = (1e-7, 1e3)  # auto goes past the candidates' ends up to these
DEFAULT_MIN_COUNT = 2
GAIN_MIN_THETA_RAD = np.deg2rad(1.0)  # fit a sensor's x/y gain ratio only above this spread
_CLOSE = 1  # cells of the closing that bridges gaps between raster lines
_HOLDOUT = 5  # sample i is held out (for choosing the smoothing) when i % 5 == 2
_BATCH = 200_000
_TRACK_MM = 0.2
_TRACK_MAX = 400_000


@dataclass
class FieldCalResult:
    """What :func:`fit_field_map` gives back: the calibrated model and the map's statistics.

    Attributes
    ----------
    model : FieldModel, the input model with ``residual_map`` and ``noise_v`` replaced
    info : dict, the map's statistics (also in ``model.residual_map.info``)
    output : str or None, where the model was written
    """

    model: FieldModel
    info: dict
    output: str | None = None

    def summary(self):
        inf = self.info
        lines = [
            f"field map: cubic B-spline, step {inf['step_mm']:g} mm, grid "
            f"{inf['grid_shape'][0]} x {inf['grid_shape'][1]} per sensor, "
            f"{inf['n_samples']} samples" + (f" -> {self.output}" if self.output else "")
        ]
        for sid, m in inf["mapped_mm"].items():
            lines.append(
                f"  sensor {sid}: mapped x {m['x'][0]:.1f}..{m['x'][1]:.1f} mm, "
                f"y {m['y'][0]:.1f}..{m['y'][1]:.1f} mm, smooth "
                f"{inf['smooth'][sid]:g}, {inf['outside_samples'][sid]} samples "
                "outside the map"
            )
        lines.append(
            "residual rms per channel (before -> after, held out): "
            + ", ".join(
                f"{ch} {1e3 * b:.3f} -> {1e3 * inf['residual_rms_after_v'][ch]:.3f}, "
                f"{1e3 * inf['holdout_rms_v'][ch]:.3f} mV"
                for ch, b in inf["residual_rms_before_v"].items()
            )
        )
        sc = inf.get("step_choice")
        if sc:
            tried = ", ".join(f"{t['step_mm']:g} mm {1e3 * t['holdout_rms_v']:.2f} mV" for t in sc["tried"])
            ls = [v for v in sc["line_spacing_mm"].values() if v is not None]
            lines.append(
                f"knot spacing auto: gap {sc['gap_mm']:g} mm, line spacing "
                + (f"{max(ls):.2f} mm" if ls else "unknown")
                + f"; held out {tried} -> {sc['chosen_mm']:g} mm"
            )
        for sid, cov in inf.get("coverage", {}).items():
            if cov["hole_cells"] or cov["map_cells_short"]:
                lines.append(
                    f"  sensor {sid}: {cov['hole_fraction']:.0%} of its swept area are holes "
                    f"({cov['hole_cells']} cells of {cov['cell_mm']:g} mm); {cov['map_fraction_short']:.0%} "
                    "of its map's cells hold too few samples (filled by the smoothing)"
                )
        for sid, p in inf.get("sensor_model", {}).items():
            lines.append(
                f"  sensor {sid}: y/x gain ratio {np.exp(-p['gain_ratio']):.5f}, axes at "
                f"{90 - np.rad2deg(p['axis_angle']):.3f} deg, tilts {np.rad2deg(p['tilt_x']):.3f} / "
                f"{np.rad2deg(p['tilt_y']):.3f} deg, offsets {1e3 * p['offset_x']:.2f} / "
                f"{1e3 * p['offset_y']:.2f} mV"
                + (
                    f", position error {1e3 * p['position_x']:.1f} / {1e3 * p['position_y']:.1f} um"
                    if "position_x" in p
                    else ""
                )
            )
        for sid, e in inf.get("identifiability", {}).items():
            if "advice" in e:
                lines.append(
                    f"  sensor {sid}: not determined: {', '.join(e['not_determined'])}; {e['advice']}"
                )
        return "\n".join(lines)


def bspline3_weights(u):
    """Uniform cubic B-spline weights (N, 4) at fractional offsets u (N,) in [0, 1)."""
    u = np.asarray(u, float)
    u2, u3 = u * u, u * u * u
    return np.stack(
        [(1 - 3 * u + 3 * u2 - u3) / 6, (4 - 6 * u2 + 3 * u3) / 6, (1 + 3 * u + 3 * u2 - 3 * u3) / 6, u3 / 6],
        axis=-1,
    )


def _cells(px_mm, py_mm, origin_mm, step_mm, shape):
    """Spline cell (iu, iv), offsets (u, v) and the inside mask of world points in one grid."""
    gu = (np.asarray(px_mm, float) - origin_mm[0]) / step_mm
    gv = (np.asarray(py_mm, float) - origin_mm[1]) / step_mm
    with np.errstate(invalid="ignore"):
        iu, iv = np.floor(gu), np.floor(gv)
        inside = (iu >= 0) & (iv >= 0) & (iu + 3 < shape[0]) & (iv + 3 < shape[1])
    iu = np.where(inside, iu, 0).astype(np.int64)
    iv = np.where(inside, iv, 0).astype(np.int64)
    return iu, iv, gu - iu, gv - iv, inside


def residual_field_v(rmap, sensor_index, px_mm, py_mm):
    """World field (N, 3) in V of one sensor's residual map at world points, and inside (N,).

    Zero where a point lies beyond the map's grid (as the kernels do: no correction there);
    ``inside`` is False there and in the map's taper band (where the kernels flag it).
    The numpy twin of the map part of :func:`magpipe.field.kernels.predict`.
    """
    coef = np.asarray(rmap.coef[sensor_index], float)  # (3, Gx, Gy)
    origin, step = np.asarray(rmap.origin_mm)[sensor_index], float(rmap.step_mm)
    iu, iv, u, v, on_grid = _cells(px_mm, py_mm, origin, step, coef.shape[1:])
    wu, wv = bspline3_weights(u), bspline3_weights(v)
    out = np.zeros((len(iu), 3))
    for a in range(4):
        for b in range(4):
            w = wu[:, a] * wv[:, b]
            out += coef[:, iu + a, iv + b].T * w[:, None]
    out[~on_grid] = 0.0
    pad = int(rmap.info.get("margin_knots", 0))
    inner = np.array(coef.shape[1:]) - 2 * pad
    *_, inside = _cells(px_mm, py_mm, origin + pad * step, step, inner)
    return out, inside


def taper_knots(step_mm):
    """Knots a map is padded with on each side: a ramp of about 2 mm down to zero, then 3
    zero knots (so the spline reaches zero with its first and second derivatives)."""
    return 3 + max(2, int(round(2.0 / float(step_mm))))


def _taper_pad(coef, pad):
    """Coefficients (S, 3, Gx, Gy) padded by ``pad`` knots a side: the edge knots' values
    times a smooth ramp from 1 to 0 over ``pad - 3`` knots, then zeros."""
    n_ramp = pad - 3
    k = np.arange(1, n_ramp + 1) / (n_ramp + 1)
    ramp = 1.0 - k * k * (3.0 - 2.0 * k)  # smoothstep down: knot 1 .. n_ramp out from the edge
    out = coef
    for ax in (2, 3):
        n = out.shape[ax]
        edge_lo = np.take(out, [0], axis=ax)
        edge_hi = np.take(out, [n - 1], axis=ax)
        shape = [1, 1, 1, 1]
        shape[ax] = n_ramp
        r = ramp.reshape(shape)
        zeros = np.zeros(out.shape[:ax] + (3,) + out.shape[ax + 1 :])
        lo_band = np.flip(edge_lo * r, axis=ax)  # outermost ramp knot first
        hi_band = edge_hi * r
        out = np.concatenate([zeros, lo_band, out, hi_band, zeros], axis=ax)
    return out


def step_candidates(line_spacing_mm, gap_mm, extent_mm):
    """Knot spacings (mm, coarse to fine) that ``step_mm="auto"`` tries.

    From the gap (a field's detail at height z is about z wide: coarser knots miss it)
    down to half the run's line spacing (finer knots between the lines would be fixed by
    the smoothing alone), never finer than :data:`MAX_KNOTS` allows over the swept extent.
    """
    ls = np.asarray(line_spacing_mm, float)
    ls = float(np.nanmax(ls)) if np.isfinite(ls).any() else 0.0
    ext = np.asarray(extent_mm, float).reshape(-1, 2)
    fine = max(0.5 * ls, 0.25 * float(gap_mm), float(np.sqrt(np.max(np.prod(ext + 1.0, axis=1)) / MAX_KNOTS)))
    coarse = max(float(gap_mm), fine)
    out = [s for s in STEP_LADDER if fine * 0.999 <= s <= coarse * 1.2]
    if not out:
        out = [min(STEP_LADDER, key=lambda s: abs(np.log(s / coarse)))]
    return sorted(out, reverse=True)


class _Track:
    """A sensor's world track kept at about :data:`_TRACK_MM` of path between points, for
    the run's line spacing (bounded: at most :data:`_TRACK_MAX` points)."""

    def __init__(self):
        self.pts, self.arc = [], []
        self.s = 0.0
        self.last = None
        self.n = 0

    def add(self, pw):
        prev = pw[:1] if self.last is None else self.last[None]
        seg = np.hypot(*np.diff(np.vstack([prev, pw]), axis=0).T)
        arc = self.s + np.cumsum(seg)
        keep = np.flatnonzero(np.diff(np.floor(np.concatenate([[self.s], arc]) / _TRACK_MM)) > 0)
        if self.last is None:
            keep = np.union1d([0], keep)
        keep = keep[: max(_TRACK_MAX - self.n, 0)]
        self.pts.append(pw[keep])
        self.arc.append(arc[keep])
        self.n += len(keep)
        self.s = float(arc[-1])
        self.last = pw[-1].copy()

    def line_spacing(self):
        """The 90th percentile of the distance (mm) from a point of the track to the nearest
        point of another pass (one not reached along the track within three times that
        distance): the spacing of a raster's lines, the widest gap of a zigzag's; NaN for a
        single pass."""
        from scipy.spatial import cKDTree

        if not self.pts:
            return float("nan")
        pts, arc = np.concatenate(self.pts), np.concatenate(self.arc)
        if len(pts) < 8:
            return float("nan")
        tree = cKDTree(pts)
        q = np.arange(0, len(pts), max(1, len(pts) // 3000))
        k = min(64, len(pts))
        dist, idx = tree.query(pts[q], k=k)
        other = np.abs(arc[idx] - arc[q][:, None]) > 3.0 * dist + 4 * _TRACK_MM
        d = np.where(other, dist, np.inf).min(axis=1)
        d = d[np.isfinite(d)]
        return float(np.quantile(d, 0.9)) if len(d) > 0.2 * len(q) else float("nan")


def _batches(source, batch_rows=_BATCH):
    if isinstance(source, Log):
        for i in range(0, len(source), batch_rows):
            yield source.slice(slice(i, i + batch_rows))
    else:
        yield from iter_log(source, batch_rows)


def _poses(lg, path):
    if not lg.has_reference:
        raise InputError(
            "field calibration needs reference columns x_mm and y_mm (from an "
            "interferometer, an encoder or the simulator's truth)",
            path=path,
        )
    poses = lg.ref_pose()
    return poses, np.all(np.isfinite(poses), axis=1)


def _pose_batches(source, path):
    """(poses (n, 3), readings (n, C), held (n,) bool) of each batch's rows with a finite
    reference pose; ``held``: the rows held out (every :data:`_HOLDOUT`-th of the log)."""
    row0 = 0
    for lg in _batches(source):
        poses, ok = _poses(lg, path)
        idx = np.arange(row0, row0 + len(lg))
        row0 += len(lg)
        if ok.any():
            yield poses[ok], lg.readings_v[ok], idx[ok] % _HOLDOUT == 2


def _penalty(gx, gy, n_comp):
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


def _design(px, py, th, origin, step, shape, comps, axis, gain_col=None):
    """Sparse rows (n, Gx*Gy*n_comp [+ 1]) of one channel: the map's coefficients -> the reading.

    ``gain_col`` (n,), for a two-axis sensor: the last column, the reading's share of the
    sensor's x/y gain difference (see :func:`fit_field_map`).
    """
    import scipy.sparse as sp

    iu, iv, u, v, _ = _cells(px, py, origin, step, shape)
    wu, wv = bspline3_weights(u), bspline3_weights(v)
    n, n_comp = len(px), len(comps)
    w16 = (wu[:, :, None] * wv[:, None, :]).reshape(n, 16)
    a = np.repeat(np.arange(4), 4)
    b = np.tile(np.arange(4), 4)
    node = (iu[:, None] + a) * shape[1] + (iv[:, None] + b)  # (n, 16)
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


def _covered(counts, min_count):
    """Cells (nx, ny) counted as swept: at least min_count samples, gaps of up to two cells
    between swept cells bridged (a morphological closing), never grown outwards."""
    from scipy.ndimage import binary_closing

    m = np.pad(counts >= min_count, _CLOSE + 1)
    m = binary_closing(m, structure=np.ones((3, 3), bool), iterations=_CLOSE)
    return m[_CLOSE + 1 : -_CLOSE - 1, _CLOSE + 1 : -_CLOSE - 1]


def _largest_common_rectangle(masks):
    """Largest (W, H) (by area) such that every mask (nx, ny) holds an all-True W x H block."""
    sats = [np.pad(np.cumsum(np.cumsum(m.astype(np.int64), 0), 1), ((1, 0), (1, 0))) for m in masks]

    def fits(w, h):
        for sat, m in zip(sats, masks, strict=True):
            if w > m.shape[0] or h > m.shape[1]:
                return False
            tot = sat[w:, h:] - sat[:-w, h:] - sat[w:, :-h] + sat[:-w, :-h]
            if not np.any(tot == w * h):
                return False
        return True

    # the largest fitting h falls as w grows: walk w up and h down, O(nx + ny) checks
    best = (0, 0)
    h = min(m.shape[1] for m in masks)
    for w in range(1, min(m.shape[0] for m in masks) + 1):
        while h > 0 and not fits(w, h):
            h -= 1
        if h == 0:
            break
        if w * h > best[0] * best[1]:
            best = (w, h)
    return best


def _place(mask, counts, w, h):
    """Start cell (i, j) of the all-True w x h block of mask holding the most samples."""
    sat = np.pad(np.cumsum(np.cumsum(mask.astype(np.int64), 0), 1), ((1, 0), (1, 0)))
    cs = np.pad(np.cumsum(np.cumsum(counts, 0), 1), ((1, 0), (1, 0)))
    full = (sat[w:, h:] - sat[:-w, h:] - sat[w:, :-h] + sat[:-w, :-h]) == w * h
    tot = cs[w:, h:] - cs[:-w, h:] - cs[w:, :-h] + cs[:-w, :-h]
    i, j = np.unravel_index(np.argmax(np.where(full, tot, -1)), full.shape)
    return int(i), int(j)


class _Normal:
    """Accumulated normal equations of one channel, for the training and held-out rows."""

    def __init__(self):
        self.n = [None, None]  # A'A
        self.b = [None, None]  # A'r
        self.rr = [0.0, 0.0]  # r'r
        self.count = [0, 0]

    def add(self, a, r, fold):
        ata, atr = (a.T @ a).tocsc(), a.T @ r
        self.n[fold] = ata if self.n[fold] is None else self.n[fold] + ata
        self.b[fold] = atr if self.b[fold] is None else self.b[fold] + atr
        self.rr[fold] += float(r @ r)
        self.count[fold] += len(r)

    def ss(self, c, folds=(0, 1)):
        """Residual sum of squares of coefficients c over the given folds."""
        out = 0.0
        for f in folds:
            if self.n[f] is not None:
                out += self.rr[f] - 2.0 * float(c @ self.b[f]) + float(c @ (self.n[f] @ c))
        return max(out, 0.0)

    def total(self, folds, w):
        """(w A'A, w A'r) summed over folds (None when no rows)."""
        mats = [(self.n[f], self.b[f]) for f in folds if self.n[f] is not None]
        if not mats:
            return None, None
        m_sum, b_sum = mats[0]
        for m, b in mats[1:]:
            m_sum, b_sum = m_sum + m, b_sum + b
        return w * m_sum, w * b_sum


def _solve(sensor_nes, weights, penalty, smooth, folds, n_coef, x0=None):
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


def _coverage(sensors, counts, masks, origin, c0, step, w, h, min_count):
    """Per sensor: the holes of its swept area and of its map (cells short of samples)."""
    out = {}
    for si, s in enumerate(sensors):
        i, j = (np.round(origin[si] / step).astype(np.int64) - c0[si]).tolist()
        inside = counts[si][i : i + w, j : j + h]
        swept = counts[si] > 0
        # the swept area's holes: cells without samples inside the rows and columns it reaches
        rows = np.maximum.accumulate(swept, 1) & np.maximum.accumulate(swept[:, ::-1], 1)[:, ::-1]
        cols = np.maximum.accumulate(swept, 0) & np.maximum.accumulate(swept[::-1], 0)[::-1]
        within = rows & cols
        holes = within & ~masks[si]
        out[s.id] = {
            "swept_cells": int(within.sum()),
            "hole_cells": int(holes.sum()),
            "hole_fraction": float(holes.sum() / max(int(within.sum()), 1)),
            "map_cells_short": int((inside < min_count).sum()),
            "map_fraction_short": float((inside < min_count).mean()),
            "cell_mm": float(step),
        }
    return out


def _identifiability(sensors, th_within, fitted, fit_position):
    """Per sensor: what the run determines beside the maps, what it cannot, and why."""
    out = {}
    for si, s in enumerate(sensors):
        two = "x" in s.axes and "y" in s.axes
        never = ["common gain and in-plane rotation of its axes (the maps take them)"]
        if not fit_position:
            never.append("position error (not fitted: with rotation the tilts take part of it)")
        entry = {"theta_within_cell_deg": float(np.rad2deg(th_within[si])), "not_determined": never}
        if two and fitted[si]:
            entry["fitted"] = ["offsets", "x/y gain ratio", "angle between the axes", "tilts out of plane"]
            entry["fitted"] += ["position error"] if fit_position else []
        elif two:
            entry["fitted"] = []
            entry["not_determined"] = [
                "offsets apart from the maps",
                "x/y gain ratio",
                "angle between the axes",
                "tilts out of plane",
            ] + never
            entry["advice"] = (
                f"the run turns by {np.rad2deg(th_within[si]):.2g} deg rms within a map cell (fewer than "
                f"{np.rad2deg(GAIN_MIN_THETA_RAD):g}): its maps hold at this heading only; calibrate on a "
                "run that turns by +-5 deg while it sweeps (every point seen at several headings) to "
                "determine them"
            )
        out[s.id] = entry
    return out


def _choose_smooth(nes_s, wts, pen, n_coef, smooth, x0=None):
    """(smoothing, coefficients on the training rows, the candidates' held-out residuals or
    None): ``smooth`` as given, or for ``auto`` the candidate with the least held-out residual."""
    if smooth != "auto":
        return smooth, _solve(nes_s, wts, pen, smooth, (0,), n_coef, x0=x0), None
    n_ho = sum(ne.count[1] for ne in nes_s)

    def held_out(cand, x0):
        c = _solve(nes_s, wts, pen, cand, (0,), n_coef, x0=x0)
        ss = sum(wt * ne.ss(c, (1,)) for ne, wt in zip(nes_s, wts, strict=True))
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


def fit_field_map(
    source,
    model,
    *,
    step_mm=DEFAULT_STEP_MM,
    smooth="auto",
    min_count=DEFAULT_MIN_COUNT,
    path=None,
    model_path=None,
    fit_gain=True,
    fit_position=True,
):
    """Fit per-sensor residual maps of a calibration run; return a :class:`FieldCalResult`.

    Parameters
    ----------
    source : Log or path of a log with reference columns x_mm, y_mm (theta_rad, z_mm)
    model : FieldModel or path; an existing residual map is replaced, not refined.  A log
        whose ``z_mm`` is another gap than the model's moves the model there first
        (:meth:`FieldModel.with_gap`): the maps hold at the log's gap
    step_mm : float or ``"auto"``: the spline's knot spacing, mm.  ``auto`` tries the steps of
        :data:`STEP_LADDER` from half the run's line spacing (see :func:`step_candidates`)
        up to the gap (the field's finest detail is about the gap wide), coarse to fine
        while the held-out residual falls, and keeps the one with the smallest
    smooth : float or ``"auto"``: curvature weight relative to the mean data weight per
        coefficient; ``auto`` tries :data:`SMOOTH_CANDIDATES` per sensor (and further decades
        up to :data:`SMOOTH_RANGE` while the best is at an end) and keeps the one with the
        smallest held-out residual (every 5th sample held out)
    min_count : int, fewest samples of a sensor in a ``step_mm`` cell for it to be mapped
    fit_gain : bool, fit the ratio of each two-axis sensor's x and y gains with the maps.  A
        gain difference d makes the readings depend on theta by ~ d * theta * |B| (2 mV per
        1 % at 5 deg on the sample data), which no world-frame map can hold: each channel
        reads ``off + g (R(theta) (F + M))``; with ``a = reading - off`` the residual is
        ``M + eps a`` (x channel) and ``M - eps a`` (y), linear in (M, eps), so eps is one
        more unknown per sensor, unpenalized; ``g_x = 1 / (1 - eps)``, ``g_y = 1 / (1 + eps)``
    fit_position : bool, fit each two-axis sensor's position error on the platen with its
        other parameters (where the run turns): a position error moves the sensor's world point
        by ``theta x error``, which the tilts would otherwise take in part (both read as theta
        times the vertical field on the fundamental; the harmonics tell them apart)

    The maps end in a band of :func:`taper_knots` knots where they fall smoothly to zero
    (the plain model beyond): a pose leaving the maps moves its estimate smoothly, never
    by a jump; the solvers flag it (``F_OUTSIDE_MAP``) from the band's inner edge on.
    """
    from .field.model import check_model_fits_log

    path = path if path is not None else ("<log>" if isinstance(source, Log) else str(source))
    model_path = model_path if model_path is not None else "<model>"
    base = replace(load_model(model), residual_map=None, gain=None)
    auto_step = isinstance(step_mm, str) and step_mm == "auto"
    if not auto_step:
        try:
            step = float(step_mm)
        except (TypeError, ValueError):
            step = float("nan")
        if not np.isfinite(step) or step <= 0:
            raise InputError(f"map step must be a positive number of mm or auto; got {step_mm}")
    if smooth != "auto":
        smooth = float(smooth)
        if not np.isfinite(smooth) or smooth <= 0:  # unregularized fine maps go unstable
            raise InputError(f"smooth must be a positive number or auto; got {smooth}")
    if int(min_count) < 1:
        raise InputError(f"min count must be at least 1; got {min_count}")
    sensors = base.layout.sensors
    n_s = len(sensors)

    # pass 1: the world extent each sensor swept, the log's gap, the tracks' line spacing
    lo = np.full((n_s, 2), np.inf)
    hi = np.full((n_s, 2), -np.inf)
    tracks = [_Track() for _ in sensors]
    z_lo, z_hi = np.inf, -np.inf
    n_rows = 0
    for lg in _batches(source):
        if n_rows == 0:
            check_model_fits_log(base, lg.layout, path, model_path)
        poses, ok = _poses(lg, path)
        n_rows += len(lg)
        z = lg.reference.get("z_mm")
        if z is not None and np.isfinite(z[ok]).any():
            z_lo, z_hi = min(z_lo, float(np.nanmin(z[ok]))), max(z_hi, float(np.nanmax(z[ok])))
        for si, s in enumerate(sensors):
            pw = sensor_world_xy(poses[ok], s.x_mm, s.y_mm)
            if len(pw):
                lo[si] = np.minimum(lo[si], pw.min(0))
                hi[si] = np.maximum(hi[si], pw.max(0))
                tracks[si].add(pw)
    if n_rows == 0:
        raise InputError("the log has no samples", path=path)
    if not np.all(np.isfinite(lo)):
        raise InputError("the log has no sample with a finite reference pose", path=path)
    gap_note = None
    if np.isfinite(z_lo):
        if z_hi - z_lo > GAP_TOL_MM:
            raise InputError(
                f"the log's gap z_mm varies from {z_lo:g} to {z_hi:g} mm; a field map holds at "
                "one gap: calibrate on a run at a constant gap",
                path=path,
                column="z_mm",
            )
        z_run = 0.5 * (z_lo + z_hi)
        if abs(z_run - base.gap_mm) > GAP_TOL_MM:
            gap_note = {"model_gap_mm": float(base.gap_mm), "log_gap_mm": z_run}
            base = base.with_gap(z_run)
    spacing = [t.line_spacing() for t in tracks]
    common = dict(
        smooth=smooth,
        min_count=int(min_count),
        path=path,
        model_path=model_path,
        fit_gain=fit_gain,
        fit_position=fit_position,
        lo=lo,
        hi=hi,
        n_rows=n_rows,
    )
    if not auto_step:
        res = _fit_at(source, base, step, **common)
    else:
        cands = step_candidates(spacing, base.gap_mm, hi - lo)
        tried, res = [], None
        for st in cands:  # coarse to fine: stop once a finer step no longer helps
            try:  # the step on the maps alone; the sensor model once, at the chosen step
                r = _fit_at(source, base, st, **{**common, "physical": False})
            except ModelError:  # too fine for the run's coverage
                break
            tried.append({"step_mm": st, "holdout_rms_v": r.info["holdout_score_v"]})
            if res is None or r.info["holdout_score_v"] < res.info["holdout_score_v"]:
                better = res is None or r.info["holdout_score_v"] < STEP_GAIN * res.info["holdout_score_v"]
                res = r
                if not better:
                    break
            else:
                break
        if res is None:
            raise ModelError(
                f"no knot spacing from {cands[0]:g} to {cands[-1]:g} mm fits the run: it is too "
                "sparse for a field map; pass --map-step-mm",
                path=path,
            )
        if res.info.get("physical_possible"):
            res = _fit_at(source, base, res.info["step_mm"], **common)
        res.info["step_choice"] = {
            "mode": "auto",
            "line_spacing_mm": {
                s.id: (None if not np.isfinite(v) else float(v))
                for s, v in zip(sensors, spacing, strict=True)
            },
            "gap_mm": float(base.gap_mm),
            "candidates_mm": [float(c) for c in cands],
            "tried": tried,
            "chosen_mm": float(res.info["step_mm"]),
        }
    res.info.pop("physical_possible", None)
    if gap_note is not None:
        res.info["gap_moved"] = gap_note
    return res


def _fit_at(
    source,
    base,
    step,
    *,
    smooth,
    min_count,
    path,
    model_path,
    fit_gain,
    lo,
    hi,
    n_rows,
    fit_position=False,
    physical=True,
):
    """The maps at one knot spacing (passes 2 and 3 and the solve): a FieldCalResult."""
    from .field.model import model_fingerprint

    lay = base.layout
    sensors = lay.sensors
    n_s = len(sensors)

    # pass 2: samples per cell (cells aligned to multiples of the step in world X, Y)
    c0 = np.floor(lo / step).astype(np.int64)
    ncell = np.floor(hi / step).astype(np.int64) - c0 + 1
    counts = [np.zeros(tuple(ncell[si]), dtype=np.int64) for si in range(n_s)]
    th_sum = [np.zeros(tuple(ncell[si])) for si in range(n_s)]
    th_sq = [np.zeros(tuple(ncell[si])) for si in range(n_s)]
    for lg in _batches(source):
        poses, ok = _poses(lg, path)
        for si, s in enumerate(sensors):
            pw = sensor_world_xy(poses[ok], s.x_mm, s.y_mm)
            ij = np.floor(pw / step).astype(np.int64) - c0[si]
            np.add.at(counts[si], (ij[:, 0], ij[:, 1]), 1)
            np.add.at(th_sum[si], (ij[:, 0], ij[:, 1]), poses[ok, 2])
            np.add.at(th_sq[si], (ij[:, 0], ij[:, 1]), poses[ok, 2] ** 2)
    # the heading's spread within a cell, pooled: a gain ratio needs each point seen at
    # several headings (else the map absorbs its effect and the ratio is not determined)
    th_within = np.zeros(n_s)
    for si in range(n_s):
        n = counts[si]
        ss = th_sq[si] - np.where(n > 0, th_sum[si] ** 2 / np.maximum(n, 1), 0.0)
        th_within[si] = np.sqrt(max(ss[n > 1].sum(), 0.0) / max(int((n[n > 1] - 1).sum()), 1))
    masks = [_covered(c, int(min_count)) for c in counts]
    w, h = _largest_common_rectangle(masks)
    if w < 1 or h < 1:
        raise ModelError(
            f"no {step:g} mm cell holds {min_count} samples of every sensor: the "
            "run is too sparse for a field map at this step",
            path=path,
        )
    shape = (w + 3, h + 3)
    origin = np.zeros((n_s, 2))
    for si in range(n_s):
        i, j = _place(masks[si], counts[si], w, h)
        origin[si] = (c0[si] + np.array([i, j])) * step

    # pass 3: normal equations per channel, training and held-out rows
    comps = [_world_components(s.axes) for s in sensors]
    two_axis = [
        fit_gain and "x" in s.axes and "y" in s.axes and th_within[si] >= GAIN_MIN_THETA_RAD
        for si, s in enumerate(sensors)
    ]
    nes = [[_Normal() for _ in s.axes] for s in sensors]
    before_ss = np.zeros(len(lay.channels))
    before_n = np.zeros(len(lay.channels), dtype=np.int64)
    outside = np.zeros(n_s, dtype=np.int64)
    used = np.zeros(n_s, dtype=np.int64)
    for poses, readings, held in _pose_batches(source, path):
        pred, _ = base.predict(poses[:, 0], poses[:, 1], poses[:, 2])
        resid = readings - pred
        signal = readings - base.offset_v  # the gain column's regressor: what the gain scales
        col = 0
        for si, s in enumerate(sensors):
            pw = sensor_world_xy(poses, s.x_mm, s.y_mm)
            *_, inside = _cells(pw[:, 0], pw[:, 1], origin[si], step, shape)
            outside[si] += int((~inside).sum())
            used[si] += int(inside.sum())
            for ai, axis in enumerate(s.axes):
                r = resid[:, col + ai]
                for fold in (0, 1):
                    sel = inside & np.isfinite(r) & (held == bool(fold))
                    if not sel.any():
                        continue
                    gcol = None
                    if two_axis[si]:
                        gcol = (1.0 if axis == "x" else -1.0) * signal[sel, col + ai]
                    a = _design(
                        pw[sel, 0], pw[sel, 1], poses[sel, 2], origin[si], step, shape, comps[si], axis, gcol
                    )
                    nes[si][ai].add(a, r[sel], fold)
                    before_ss[col + ai] += float(r[sel] @ r[sel])
                    before_n[col + ai] += int(sel.sum())
            col += len(s.axes)

    # solve per sensor, the smoothing chosen by held-out residual
    weights = 1.0 / np.asarray(base.noise_v, float) ** 2
    coef = np.zeros((n_s, 3, shape[0], shape[1]))
    gain = np.ones(len(lay.channels))
    after_ss = np.zeros(len(lay.channels))
    holdout_rms = {}
    chosen, tried = {}, {}
    col = 0
    for si, s in enumerate(sensors):
        n_ax, n_comp = len(s.axes), len(comps[si])
        n_map = shape[0] * shape[1] * n_comp
        n_coef = n_map + int(two_axis[si])
        if any(ne.count[0] + ne.count[1] == 0 for ne in nes[si]):
            raise ModelError(f"sensor {s.id} has no readings inside its mapped area", path=path)
        pen = _penalty(shape[0], shape[1], n_comp)
        if two_axis[si]:  # the gain difference is not smoothed
            import scipy.sparse as sp

            pen = sp.block_diag([pen, sp.csc_matrix((1, 1))]).tocsc()
        wts = weights[col : col + n_ax]
        chosen[s.id], c_tr, trial = _choose_smooth(nes[si], wts, pen, n_coef, smooth)
        if trial is not None:
            tried[s.id] = trial
        c = _solve(nes[si], wts, pen, chosen[s.id], (0, 1), n_coef, x0=c_tr)
        for ai in range(n_ax):
            ne = nes[si][ai]
            after_ss[col + ai] = ne.ss(c)
            holdout_rms[lay.channels[col + ai]] = float(np.sqrt(ne.ss(c_tr, (1,)) / max(ne.count[1], 1)))
        if two_axis[si]:
            eps = float(c[n_map])
            for ai, axis in enumerate(s.axes):
                gain[col + ai] = (
                    1.0 / (1.0 - eps) if axis == "x" else 1.0 / (1.0 + eps) if axis == "y" else 1.0
                )
        grid = c[:n_map].reshape(shape[0], shape[1], n_comp)
        for ci, j in enumerate(comps[si]):
            coef[si, j] = grid[:, :, ci]
        col += n_ax

    # the physical sensor model where the run turns enough to determine it
    phys = [si for si, s in enumerate(sensors) if two_axis[si] and tuple(s.axes) == ("x", "y")]
    offset = np.array(base.offset_v, float)
    axis_rad = np.zeros((len(lay.channels), 2))
    sensor_off = np.zeros((n_s, 2))
    sensor_params = {}
    if phys and physical:
        coef, models, nes_p, sols, history = _physical(
            source,
            base,
            step,
            origin,
            shape,
            coef,
            chosen,
            weights,
            phys,
            path,
            smooth == "auto",
            fit_position,
        )
        for si in phys:
            cx0 = lay.channels.index(f"{sensors[si].id}_x")
            c_tr, sol = sols[si]
            sm = models[si]
            for ai in range(2):
                o, g, delta, tau, _ = sm.channel(ai)
                offset[cx0 + ai], gain[cx0 + ai] = o, g
                axis_rad[cx0 + ai] = delta, tau
                ne = nes_p[si][ai]
                after_ss[cx0 + ai] = ne.ss(sol)
                holdout_rms[lay.channels[cx0 + ai]] = float(np.sqrt(ne.ss(c_tr, (1,)) / max(ne.count[1], 1)))
            sensor_off[si] = sm.p[6:8]
            names = _PARAMS if fit_position else _PARAMS[:6]
            sensor_params[sensors[si].id] = dict(zip(names, map(float, sm.p), strict=False))
    rms_before = np.sqrt(before_ss / np.maximum(before_n, 1))
    rms_after = np.sqrt(after_ss / np.maximum(before_n, 1))
    ch = lay.channels
    info = {
        "kind": "uniform cubic B-spline per sensor and world field component",
        "step_mm": step,
        "grid_shape": [int(shape[0]), int(shape[1])],
        "penalty": "curvature: second differences along X and Y plus twice the mixed difference",
        "smooth": chosen,
        "smooth_candidates": tried,
        "min_count": int(min_count),
        "source": str(path),
        "base_model": {"path": str(model_path), "fingerprint": model_fingerprint(base)},
        "n_samples": int(n_rows),
        "residual_rms_before_v": dict(zip(ch, map(float, rms_before), strict=True)),
        "residual_rms_after_v": dict(zip(ch, map(float, rms_after), strict=True)),
        "holdout_rms_v": holdout_rms,
        "swept_mm": {
            s.id: {"x": [float(lo[si, 0]), float(hi[si, 0])], "y": [float(lo[si, 1]), float(hi[si, 1])]}
            for si, s in enumerate(sensors)
        },
        "mapped_mm": {
            s.id: {
                "x": [float(origin[si, 0]), float(origin[si, 0] + w * step)],
                "y": [float(origin[si, 1]), float(origin[si, 1] + h * step)],
            }
            for si, s in enumerate(sensors)
        },
        "gain": dict(zip(ch, map(float, gain), strict=True)),
        "theta_within_cell_rad": {s.id: float(th_within[si]) for si, s in enumerate(sensors)},
        "gain_fitted": {s.id: bool(two_axis[si]) for si, s in enumerate(sensors)},
        "samples_in_map": {s.id: int(used[si]) for si, s in enumerate(sensors)},
        "outside_samples": {s.id: int(outside[si]) for si, s in enumerate(sensors)},
        "coverage": _coverage(sensors, counts, masks, origin, c0, step, w, h, int(min_count)),
        "identifiability": _identifiability(sensors, th_within, two_axis, fit_position),
    }
    info["physical_possible"] = bool(phys) and not physical
    info["holdout_score_v"] = float(np.sqrt(np.mean([v**2 for v in holdout_rms.values()])))
    pad = taper_knots(step)
    info["margin_knots"] = pad
    info["taper"] = (
        f"each map falls smoothly to zero over {pad - 3} knots beyond its fitted grid and is zero "
        "over the last 3 (the plain model beyond); flagged outside from the fitted grid's edge"
    )
    rmap = ResidualMap(step_mm=step, origin_mm=origin - pad * step, coef=_taper_pad(coef, pad), info=info)
    # the solvers' noise: the held-out residual (what the map does between the raster's
    # lines), never less than the residual on the data it was fitted to
    held = np.array([holdout_rms.get(c, np.nan) for c in ch])
    noise = np.where(before_n > 0, np.fmax(np.maximum(rms_after, 1e-9), held), base.noise_v)
    fit_info = {**base.fit_info, "field_map": {"source": str(path), "step_mm": step}}
    extra = {}
    if sensor_params:
        info["sensor_model"] = sensor_params
        extra = {"axis_rad": axis_rad, "offset_v": offset}
        if fit_position:
            extra["sensor_offset_mm"] = sensor_off
    new = replace(
        base,
        residual_map=rmap,
        noise_v=noise,
        fit_info=fit_info,
        gain=gain if any(two_axis) else None,
        **extra,
    )
    return FieldCalResult(new, info)


PHYS_ITER = 8  # Gauss-Newton passes of the sensor model with the maps, at most
PHYS_GAIN = 0.999  # a pass must cut the held-out residual by 0.1 % for another to follow
_PARAMS = ("offset_x", "offset_y", "gain_ratio", "axis_angle", "tilt_x", "tilt_y", "position_x", "position_y")


def _design_w(px, py, origin, step, shape, factors, extra):
    """Sparse rows (n, Gx*Gy*len(factors) + P): the map's coefficients (component ci scaled
    by ``factors[ci]`` (n,)) and ``extra`` (n, P) dense columns, to the reading."""
    import scipy.sparse as sp

    iu, iv, u, v, _ = _cells(px, py, origin, step, shape)
    wu, wv = bspline3_weights(u), bspline3_weights(v)
    n, n_comp = len(px), len(factors)
    w16 = (wu[:, :, None] * wv[:, None, :]).reshape(n, 16)
    a = np.repeat(np.arange(4), 4)
    b = np.tile(np.arange(4), 4)
    node = (iu[:, None] + a) * shape[1] + (iv[:, None] + b)
    n_map = shape[0] * shape[1] * n_comp
    data = [w16 * f[:, None] for f in factors] + [extra]
    cols = [node * n_comp + ci for ci in range(n_comp)] + [
        np.broadcast_to(n_map + np.arange(extra.shape[1]), extra.shape)
    ]
    data = np.concatenate(data, axis=1)
    cols = np.concatenate(cols, axis=1)
    rows = np.repeat(np.arange(n), data.shape[1])
    return sp.csr_matrix((data.ravel(), (rows, cols.ravel())), shape=(n, n_map + extra.shape[1]))


def _axis_derivs(axis, delta, tau):
    """u, du/d(delta), du/d(tau) (3,) of an in-plane axis (see magpipe.field.sensor_axes)."""
    phi = (0.0 if axis == "x" else np.pi / 2) + delta
    ct, st, cp, sp_ = np.cos(tau), np.sin(tau), np.cos(phi), np.sin(phi)
    return (
        np.array([ct * cp, ct * sp_, st]),
        np.array([-ct * sp_, ct * cp, 0.0]),
        np.array([-st * cp, -st * sp_, ct]),
    )


def _body(v, c, s):
    """World vectors (n, 3) in the platen frame at headings with cos c, sin s (n,)."""
    return np.column_stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]])


class _SensorModel:
    """The physical parameters of one two-axis sensor (channels x then y): offsets, the
    gain ratio rho (ln g_x = rho / 2, ln g_y = -rho / 2), the axes' angle nu (delta_x = nu / 2,
    delta_y = -nu / 2), tilts and the position error (body frame, mm)."""

    def __init__(self, offsets):
        self.p = np.zeros(len(_PARAMS))
        self.p[0:2] = offsets

    def channel(self, ai):
        sgn = 1.0 if ai == 0 else -1.0
        g = np.exp(sgn * self.p[2] / 2)
        return self.p[ai], g, sgn * self.p[3] / 2, self.p[4 + ai], sgn


def _world(base, si, cz, qx, qy, rm):
    """World field (n, 3) of the base model (z by Laplace) plus the current map at world points."""
    from .field.basis import basis_matrix

    phi = basis_matrix(base.terms, 2 * np.pi / base.pitch_mm, qx, qy)
    f = np.column_stack([phi @ base.coef[si, 0], phi @ base.coef[si, 1], phi @ cz])
    if rm is not None:
        f[:, :2] += residual_field_v(rm, si, qx, qy)[0][:, :2]
    return f


def _solve_blocks(nes_s, wts, pen, smooth, folds, n_map, free):
    """:func:`_solve` for maps and a few unpenalized parameters (``free`` (P,) those fitted,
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


def _accumulate(source, base, step, origin, shape, coef, models, cz, which, path, fit_position):
    """Normal equations (two per sensor in ``which``) of the readings, linearized at the
    sensors' current parameters ``models`` and maps ``coef``: the maps' coefficients (whole)
    and the parameters' steps."""
    sensors = base.layout.sensors
    ch0 = np.cumsum([0] + [len(s.axes) for s in sensors])
    rm = ResidualMap(step, origin, coef, {})
    hstep = 1e-3
    nes = {si: [_Normal(), _Normal()] for si in which}
    for poses, readings, held in _pose_batches(source, path):
        c, s_ = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        for si in which:
            sm, sen = models[si], sensors[si]
            q = sensor_world_xy(poses, sen.x_mm + sm.p[6], sen.y_mm + sm.p[7])
            *_, inside = _cells(q[:, 0], q[:, 1], origin[si], step, shape)
            w = _world(base, si, cz[si], q[:, 0], q[:, 1], rm)
            wf = _world(base, si, cz[si], q[:, 0], q[:, 1], None)
            # the position's column from the plain field's gradient: a map fitted at a low
            # smoothing is rough between the passes, and its gradient would feed that
            # roughness back into the position and the maps (A_x held out 19 mV on the
            # crossed +-5 deg zigzag); the maps are ~1 % of the field, and a last pass
            # refits them at the final position
            dwx = (
                _world(base, si, cz[si], q[:, 0] + hstep, q[:, 1], None)
                - _world(base, si, cz[si], q[:, 0] - hstep, q[:, 1], None)
            ) / (2 * hstep)
            dwy = (
                _world(base, si, cz[si], q[:, 0], q[:, 1] + hstep, None)
                - _world(base, si, cz[si], q[:, 0], q[:, 1] - hstep, None)
            ) / (2 * hstep)
            b, bf, bdx, bdy = (_body(v, c, s_) for v in (w, wf, dwx, dwy))
            for ai, axis in enumerate(sen.axes[:2]):
                o, g, delta, tau, sgn = sm.channel(ai)
                u, ud, ut = _axis_derivs(axis, delta, tau)
                gu = g * u
                hb = b @ gu
                y = readings[:, ch0[si] + ai] - o - bf @ gu
                extra = np.zeros((len(y), len(_PARAMS)))
                extra[:, ai] = 1.0
                extra[:, 2] = sgn * 0.5 * hb
                extra[:, 3] = sgn * 0.5 * g * (b @ ud)
                extra[:, 4 + ai] = g * (b @ ut)
                if fit_position:
                    dhx, dhy = bdx @ gu, bdy @ gu
                    extra[:, 6] = dhx * c + dhy * s_
                    extra[:, 7] = -dhx * s_ + dhy * c
                fx = gu[0] * c - gu[1] * s_
                fy = gu[0] * s_ + gu[1] * c
                for fold in (0, 1):
                    sel = inside & np.isfinite(y) & (held == bool(fold))
                    if sel.any():
                        a = _design_w(
                            q[sel, 0], q[sel, 1], origin[si], step, shape, [fx[sel], fy[sel]], extra[sel]
                        )
                        nes[si][ai].add(a, y[sel], fold)
    return nes


def _physical(
    source,
    base,
    step,
    origin,
    shape,
    coef0,
    smooth,
    weights,
    phys,
    path,
    auto_smooth=True,
    fit_position=False,
):
    """Gauss-Newton of each two-axis sensor's physical model (``phys``: sensor indices)
    together with its maps, from the plain maps ``coef0``; returns (coef, models, normals of
    the last pass, the last pass's solutions (training rows, all rows), the passes' parameters).

    A sensor stops at the pass after which its held-out residual no longer falls (by
    :data:`PHYS_GAIN`) and keeps the parameters before it; a last pass refits the maps alone
    at the final parameters."""
    from .field.sensor_axes import laplace_z

    lay = base.layout
    sensors = lay.sensors
    k = 2 * np.pi / base.pitch_mm
    ch0 = np.cumsum([0] + [len(s.axes) for s in sensors])
    cz = {si: laplace_z(base.terms, base.coef[si, 0], base.coef[si, 1], k) for si in phys}
    models = {si: _SensorModel(base.offset_v[ch0[si] : ch0[si] + 2]) for si in phys}
    coef = coef0.copy()
    n_map = shape[0] * shape[1] * 2
    pen = _penalty(shape[0], shape[1], 2)
    fitted = np.arange(len(_PARAMS)) < (8 if fit_position else 6)
    history = []
    best, done = {}, set()  # best: sensor -> the held-out score its last step predicted

    def solve(nes_s, si, folds, free):
        wts = weights[ch0[si] : ch0[si] + 2]
        return _solve_blocks(nes_s, wts, pen, smooth[sensors[si].id], folds, n_map, free)

    for _ in range(PHYS_ITER):
        todo = [si for si in phys if si not in done]
        if not todo:
            break
        nes = _accumulate(source, base, step, origin, shape, coef, models, cz, todo, path, fit_position)
        for si in todo:
            # the held-out residual of this pass's step (a solve on the training rows)
            c_tr = solve(nes[si], si, (0,), fitted)
            wts = weights[ch0[si] : ch0[si] + 2]
            score = sum(ne.ss(c_tr, (1,)) * w for ne, w in zip(nes[si], wts, strict=True))
            if si in best and score >= PHYS_GAIN * best[si]:
                done.add(si)  # this step would not help: stay where the last one led
                continue
            best[si] = score
            sol = solve(nes[si], si, (0, 1), fitted)
            grid = sol[:n_map].reshape(shape[0], shape[1], 2)
            coef[si, 0], coef[si, 1] = grid[:, :, 0], grid[:, :, 1]
            models[si].p = models[si].p + sol[n_map:]
        history.append({sensors[si].id: models[si].p.tolist() for si in phys})
    # the maps alone at the final parameters (a step's maps were fitted before its move)
    nes = _accumulate(source, base, step, origin, shape, coef, models, cz, phys, path, fit_position)
    sols = {}
    none = np.zeros(len(_PARAMS), bool)
    for si in phys:
        c_tr, sol = solve(nes[si], si, (0,), none), solve(nes[si], si, (0, 1), none)
        sols[si] = (c_tr, sol)
        grid = sol[:n_map].reshape(shape[0], shape[1], 2)
        coef[si, 0], coef[si, 1] = grid[:, :, 0], grid[:, :, 1]
    return coef, models, nes, sols, history


def calibrate_field(
    log_path, model_path, output=None, *, step_mm=DEFAULT_STEP_MM, smooth="auto", min_count=DEFAULT_MIN_COUNT
):
    """Fit residual maps on a calibration log and (optionally) write the new model JSON."""
    from .atomic import check_not_input

    check_not_input(output, [log_path, model_path])
    res = fit_field_map(
        log_path,
        load_model(model_path),
        step_mm=step_mm,
        smooth=smooth,
        min_count=min_count,
        path=str(log_path),
        model_path=str(model_path),
    )
    if output is not None:
        res.model.save(output)
        res.output = str(output)
    return res
