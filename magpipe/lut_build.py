"""Building a 2D error table from a run with a reference (``calibrate --kind lut``).

A table (:mod:`magpipe.caltable`) holds the mean position error (reference - estimate) of a
run on a grid of the estimated position; :func:`build_lut` streams the trajectory and its
reference log, joined on time, into per-cell statistics (or a smoothing spline surface,
:mod:`magpipe.lut_surface`).  Fill rule for empty cells (``fill``):
    ``none`` (default): the cell stays NaN, so it lies outside the table;
    ``nearest``: the value of the nearest non-empty cell (grid distance; wrapping
    round the pitch when periodic), with ``filled = true`` in its row.
:func:`assemble_table` makes the table and its metadata from a grid of values, for every
builder (also :mod:`magpipe.caltable_maps`).
"""

from __future__ import annotations

import numpy as np

from .caltable import CAL_FORMAT, FILL_RULES, OUTSIDE_POLICIES, UNITS, CalTable, layout_key
from .errors import FormatError, InputError
from .io.log import LOG_FORMAT, Log
from .layout import Layout
from .lut_surface import SURFACES, SplineSurface

__all__ = ["DEFAULT_MIN_COUNT", "assemble_table", "build_lut", "fill_nearest"]

DEFAULT_MIN_COUNT = 5
MAX_CELLS = 16_000_000
BATCH_ROWS = 500_000


def _traj_source(trajectory):
    """(meta, batches factory, label) of a trajectory path or in-memory Trajectory."""
    from .io.trajectory import TRAJ_FORMAT, Trajectory

    if isinstance(trajectory, Trajectory):
        meta = trajectory.meta

        def batches(names):
            n = len(trajectory)
            for i in range(0, n, BATCH_ROWS):
                yield {k: np.asarray(trajectory.columns[k])[i : i + BATCH_ROWS] for k in names}

        return meta, batches, "<trajectory>", set(trajectory.columns)
    from .io.table import iter_batches, open_table

    pf, meta = open_table(trajectory, TRAJ_FORMAT)

    def batches(names):
        yield from iter_batches(pf, names, trajectory, BATCH_ROWS)

    return meta, batches, str(trajectory), set(pf.schema_arrow.names)


def _ref_source(reference):
    """(layout dict, batches factory, label, columns) of a reference log path or Log."""
    if isinstance(reference, Log):
        ref = {"t_s": reference.t_s, **reference.reference}

        def batches(names):
            for i in range(0, len(reference), BATCH_ROWS):
                yield {k: np.asarray(ref[k])[i : i + BATCH_ROWS] for k in names}

        return reference.layout.to_dict(), batches, "<log>", set(ref)
    from .io.table import iter_batches, open_table

    pf, meta = open_table(reference, LOG_FORMAT)
    if "layout" not in meta:
        raise FormatError("log metadata has no layout", path=reference)

    def batches(names):
        yield from iter_batches(pf, names, reference, BATCH_ROWS)

    return meta["layout"], batches, str(reference), set(pf.schema_arrow.names)


def _joined(traj_batches, ref_batches, traj_label, ref_label):
    """Yield (trajectory batch, reference rows at the same t_s) in step (both sorted by time)."""
    ref_iter = iter(ref_batches)
    buf = None
    exhausted = False
    row0 = 0
    last_t = -np.inf
    for tb in traj_batches:
        t = np.asarray(tb["t_s"], float)
        if not len(t):
            continue
        d = np.diff(np.concatenate([[last_t], t]))
        if np.any(~(d > 0)):
            i = int(np.flatnonzero(~(d > 0))[0])
            raise InputError(
                f"t_s must increase; got {float(t[i])!r} after {float(last_t if i == 0 else t[i - 1])!r}",
                path=traj_label,
                row=row0 + i + 1,
                column="t_s",
            )
        last_t = t[-1]
        tol = 1e-9 + 1e-12 * np.abs(t)
        while not exhausted and (buf is None or buf["t_s"][-1] < t[-1] - tol[-1]):
            nb = next(ref_iter, None)
            if nb is None:
                exhausted = True
                break
            buf = nb if buf is None else {k: np.concatenate([buf[k], nb[k]]) for k in buf}
        rt = buf["t_s"] if buf is not None else np.empty(0)
        if len(rt):
            j = np.clip(np.searchsorted(rt, t), 0, len(rt) - 1)
            jm = np.maximum(j - 1, 0)
            pick = np.where(np.abs(rt[jm] - t) < np.abs(rt[j] - t), jm, j)
            ok = np.abs(rt[pick] - t) <= tol
        else:
            pick, ok = np.zeros(len(t), np.int64), np.zeros(len(t), bool)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"no reference sample at t_s = {float(t[i])!r} in {ref_label}; "
                "calibrate needs the log the trajectory was estimated from",
                path=traj_label,
                row=row0 + i + 1,
                column="t_s",
            )
        yield tb, {k: v[pick] for k, v in buf.items()}
        buf = {k: v[pick[-1] :] for k, v in buf.items()}
        row0 += len(t)


class _CellStats:
    """Count, mean and sum of squared deviations per cell, merged batch by batch (Chan et al.)."""

    def __init__(self, n_cells, k):
        self.n = np.zeros(n_cells)
        self.mean = np.zeros((n_cells, k))
        self.m2 = np.zeros((n_cells, k))

    def add(self, cell, values):
        nc = len(self.n)
        nb = np.bincount(cell, minlength=nc).astype(float)
        hit = nb > 0
        mb = np.zeros_like(self.mean)
        m2b = np.zeros_like(self.m2)
        for q in range(values.shape[1]):
            mb[:, q] = np.bincount(cell, values[:, q], minlength=nc)
            mb[hit, q] /= nb[hit]
            m2b[:, q] = np.bincount(cell, (values[:, q] - mb[cell, q]) ** 2, minlength=nc)
        tot = self.n + nb
        delta = mb - self.mean
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(tot > 0, nb / np.where(tot > 0, tot, 1), 0.0)
        self.mean += delta * w[:, None]
        self.m2 += m2b + delta**2 * (self.n * w)[:, None]
        self.n = tot


def fill_nearest(values, empty, periodic):
    """Copy into empty cells the value of the nearest non-empty cell (grid distance)."""
    from scipy.spatial import cKDTree

    nx, ny = empty.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pts = np.stack([ix.ravel(), iy.ravel()], axis=1).astype(float)
    full = ~empty.ravel()
    tree = cKDTree(pts[full], boxsize=(nx, ny) if periodic else None)
    _, j = tree.query(pts[~full])
    src = np.flatnonzero(full)[j]
    out = {}
    for q, v in values.items():
        flat = v.ravel().copy()
        flat[~full] = flat[src]
        out[q] = flat.reshape(nx, ny)
    return out


def _sources(trajectory, reference):
    """The run's metadata and layout, and (batches, label, columns) of the trajectory and of
    its reference log, checked to belong together."""
    meta, traj_batches, traj_label, traj_cols = _traj_source(trajectory)
    if "layout" not in meta or "model" not in meta:
        raise FormatError(
            "trajectory metadata has no layout or model (not written by magpipe estimate?)", path=traj_label
        )
    lay = Layout.from_dict(meta["layout"], path=f"{traj_label} (layout in metadata)")
    ref_layout, ref_batches, ref_label, ref_cols = _ref_source(reference)
    for c in ("x_mm", "y_mm"):
        if c not in ref_cols:
            raise InputError(
                f"the reference log has no column {c}: calibration needs "
                "reference positions (interferometer, encoder or simulator truth)",
                path=ref_label,
                column=c,
            )
    if layout_key(ref_layout) != layout_key(meta["layout"]):
        raise InputError(
            f"the log's layout ({ref_layout.get('name')}) is not the one the "
            f"trajectory was estimated with ({meta['layout'].get('name')})",
            path=ref_label,
        )
    return meta, lay, (traj_batches, traj_label, traj_cols), (ref_batches, ref_label, ref_cols)


def _grid(traj_batches, lay, cell, periodic, traj_label):
    """The table's (origin, step, shape): one pitch when periodic, else the run's valid extent."""
    if periodic:
        n = max(1, int(round(lay.pitch_mm / cell)))
        return np.array([lay.zero_x_mm, lay.zero_y_mm]), np.array([lay.pitch_mm / n] * 2), (n, n)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for b in traj_batches(["x_mm", "y_mm", "valid"]):
        ok = np.asarray(b["valid"], bool) & np.isfinite(b["x_mm"]) & np.isfinite(b["y_mm"])
        if ok.any():
            xy = np.stack([b["x_mm"][ok], b["y_mm"][ok]], axis=1)
            lo, hi = np.minimum(lo, xy.min(0)), np.maximum(hi, xy.max(0))
    if not np.all(np.isfinite(lo)):
        raise InputError("the trajectory has no valid sample to calibrate on", path=traj_label)
    i0 = np.floor(lo / cell)
    shape = tuple(int(v) for v in (np.floor(hi / cell) - i0 + 1))
    if shape[0] * shape[1] > MAX_CELLS:
        raise InputError(
            f"a {cell:g} mm grid over the run makes {shape[0]} x {shape[1]} cells, "
            f"more than {MAX_CELLS:,}; choose a larger --cell-mm"
        )
    return i0 * cell, np.array([cell, cell]), shape


def build_lut(
    trajectory,
    reference,
    *,
    cell_mm=1.0,
    periodic=False,
    min_count=DEFAULT_MIN_COUNT,
    fill="none",
    outside="invalid",
    surface="cells",
):
    """Build a calibration table from a trajectory and its reference; return a :class:`CalTable`.

    Parameters
    ----------
    trajectory : path of a ``magpipe.trajectory/1`` file, or an in-memory Trajectory
    reference : path of the log the trajectory was estimated from, or a Log
    cell_mm : float, cell size, mm (periodic: adjusted so whole cells fill one pitch)
    periodic : bool, fold positions into one pitch from the layout's zero
    min_count : int, fewest valid samples for a cell not to be empty
    fill : ``none`` or ``nearest``, the rule for empty cells (see the module docstring)
    outside : ``invalid`` or ``clamp``, the policy stored in the table for applying it
    surface : ``cells``: each cell holds the mean error of its samples; ``spline``: a
        smoothing cubic B-spline over every sample, knots one cell apart, at the cell centres
        (:mod:`magpipe.lut_surface`); a cell is then empty only outside the run's swept area
        (cells with a sample, gaps of up to two cells between them bridged)
    """
    cell = float(cell_mm)
    if not np.isfinite(cell) or cell <= 0:
        raise InputError(f"cell size must be a positive number of mm; got {cell_mm}")
    if int(min_count) < 1:
        raise InputError(f"min count must be at least 1; got {min_count}")
    if fill not in FILL_RULES:
        raise InputError(f"fill must be one of {', '.join(FILL_RULES)}; got {fill!r}")
    if outside not in OUTSIDE_POLICIES:
        raise InputError(f"outside policy must be one of {', '.join(OUTSIDE_POLICIES)}; got {outside!r}")
    if surface not in SURFACES:
        raise InputError(f"surface must be one of {', '.join(SURFACES)}; got {surface!r}")
    meta, lay, (traj_batches, traj_label, traj_cols), (ref_batches, ref_label, ref_cols) = _sources(
        trajectory, reference
    )
    dof = int(meta.get("settings", {}).get("dof", 2))
    qs = ["x", "y"] + (["theta"] if dof == 3 and "theta_rad" in ref_cols and "theta_rad" in traj_cols else [])
    est_names = ["t_s", "x_mm", "y_mm", "valid"] + (["theta_rad"] if "theta" in qs else [])
    ref_names = ["t_s", "x_mm", "y_mm"] + (["theta_rad"] if "theta" in qs else [])

    origin, step, shape = _grid(traj_batches, lay, cell, periodic, traj_label)

    # the errors, cell by cell
    stats = _CellStats(shape[0] * shape[1], len(qs))
    spline = SplineSurface((0.0, 0.0), step[0], shape, len(qs)) if surface == "spline" else None
    n_used = 0
    ss = np.zeros(len(qs))
    for tb, rb in _joined(traj_batches(est_names), ref_batches(ref_names), traj_label, ref_label):
        e = np.stack(
            [rb["x_mm"] - tb["x_mm"], rb["y_mm"] - tb["y_mm"]]
            + ([np.angle(np.exp(1j * (rb["theta_rad"] - tb["theta_rad"])))] if "theta" in qs else []),
            axis=1,
        )
        ok = np.asarray(tb["valid"], bool) & np.all(np.isfinite(e), axis=1)
        u = np.asarray(tb["x_mm"], float)[ok] - origin[0]
        v = np.asarray(tb["y_mm"], float)[ok] - origin[1]
        if periodic:
            u, v = np.mod(u, lay.pitch_mm), np.mod(v, lay.pitch_mm)
        iu = np.clip(np.floor(u / step[0]).astype(np.int64), 0, shape[0] - 1)
        iv = np.clip(np.floor(v / step[1]).astype(np.int64), 0, shape[1] - 1)
        stats.add(iu * shape[1] + iv, e[ok])
        if spline is not None:
            spline.add(u, v, e[ok])
        n_used += int(ok.sum())
        ss += (e[ok] ** 2).sum(0)
    if n_used == 0:
        raise InputError("no valid sample of the trajectory has a finite reference", path=traj_label)
    count = stats.n.reshape(shape).astype(np.int64)
    empty = count < int(min_count)
    surface_info = None
    if spline is not None:
        from .fieldmap_coverage import covered_cells

        values, chosen = spline.values()
        empty = ~covered_cells(count, 1)
        surface_info = {
            "kind": "smoothing cubic B-spline over the samples, knots one cell apart, at the cell centres",
            "smooth": {q: chosen[k] for k, q in enumerate(qs)},
        }
    if empty.all():
        raise InputError(
            f"no cell holds {min_count} valid samples ({n_used} samples over "
            f"{shape[0]} x {shape[1]} cells): lower --min-count or enlarge "
            "--cell-mm",
            path=traj_label,
        )
    err, std = {}, {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for k, q in enumerate(qs):
            mean = stats.mean[:, k].reshape(shape) if spline is None else values[:, :, k]
            err[q] = np.where(empty, np.nan, mean)
            var = stats.m2[:, k].reshape(shape) / (count - 1)
            std[q] = np.where(empty | (count < 2), np.nan, np.sqrt(var))
    filled = np.zeros(shape, bool)
    if fill == "nearest" and empty.any():
        err = fill_nearest(err, empty, periodic)
        filled = empty.copy()
    rms = np.sqrt(ss / n_used)
    full = ~empty
    scale = {q: UNITS[q][2] for q in qs}
    return assemble_table(
        origin,
        step,
        shape,
        periodic,
        lay.pitch_mm,
        err,
        std,
        count,
        filled,
        fill=fill,
        outside=outside,
        min_count=min_count,
        surface=surface_info or "cells: each cell's mean error",
        built_from={
            "trajectory": traj_label,
            "reference": ref_label,
            "model_fingerprint": meta.get("model", {}).get("fingerprint"),
            "model_path": meta.get("model_path"),
            "solver": meta.get("solver"),
            "dof": dof,
            "layout": meta["layout"],
        },
        stats={
            "samples": int(n_used),
            "cells": int(shape[0] * shape[1]),
            "cells_empty": int(empty.sum()),
            "cells_filled": int(filled.sum()),
            "error_rms": {q: float(rms[k] * scale[q]) for k, q in enumerate(qs)},
            "table_rms": {
                q: float(
                    np.sqrt(np.average(stats.mean[:, k].reshape(shape)[full] ** 2, weights=count[full]))
                    * scale[q]
                )
                for k, q in enumerate(qs)
            },
            "spread_rms": {
                q: float(np.sqrt(stats.m2[:, k].reshape(shape)[full].sum() / count[full].sum()) * scale[q])
                for k, q in enumerate(qs)
            },
            "units": "um for x and y, urad for theta",
        },
    )


def assemble_table(
    origin,
    step,
    shape,
    periodic,
    pitch_mm,
    err,
    std,
    count,
    filled,
    *,
    fill,
    outside,
    min_count,
    surface,
    built_from,
    stats,
):
    """A :class:`CalTable` and its ``magpipe.caltable/1`` metadata from its grid and values."""
    table_meta = {
        "format": CAL_FORMAT,
        "kind": "lut",
        "grid": {
            "origin_mm": [float(v) for v in origin],
            "step_mm": [float(v) for v in step],
            "shape": [int(shape[0]), int(shape[1])],
            "periodic": bool(periodic),
            "pitch_mm": float(pitch_mm),
            "cell_centre": "origin + (i + 0.5) * step",
            "index": "row ix * shape[1] + iy: ix along x, iy along y",
        },
        "quantities": list(err),
        "error": "reference - estimate; apply as estimate + error",
        "min_count": int(min_count),
        "fill": fill,
        "outside": outside,
        "surface": surface,
        "interpolation": "bilinear between cell centres (scipy RegularGridInterpolator), "
        "constant over the outer half of border cells; none where it touches "
        "an empty cell",
        "built_from": built_from,
        "stats": stats,
    }
    return CalTable(
        origin_mm=np.asarray(origin, float),
        step_mm=np.asarray(step, float),
        periodic=bool(periodic),
        pitch_mm=float(pitch_mm),
        err=err,
        std=std,
        count=count,
        filled=filled,
        meta=table_meta,
        outside=outside,
    )
