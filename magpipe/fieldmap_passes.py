"""The passes of a field-map calibration over its log, each a streaming read in batches.

1. :func:`sweep_extent`: the world extent each sensor swept, the log's gap and each sensor's
   track (for the line spacing and the holes);
2. :func:`cell_grid`: samples per cell at one knot spacing, the heading's spread within the
   cells, and the largest rectangle of covered cells that every sensor's map can take;
3. :func:`normal_equations`: per channel, the normal equations of the maps (and the gain
   ratio's column) over the samples inside them, one set per hold-out fold.

:mod:`magpipe.fieldmap` runs them and solves.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import InputError, ModelError
from .field.basis import sensor_world_xy
from .field.bspline import grid_cells
from .field.model import check_model_fits_log
from .fieldmap_coverage import MAP_CLOSE, Track, covered_cells, largest_common_rectangle, place_rectangle
from .fieldmap_lsq import NormalEquations, batches, design_rows, pose_batches, ref_poses

__all__ = ["Extent", "Cells", "Sums", "sweep_extent", "cell_grid", "normal_equations"]


class Extent(NamedTuple):
    """Pass 1: each sensor's swept world box ``lo``, ``hi`` (S, 2) mm, its :class:`Track`, the
    rows read and the reference gap's range (inf, -inf without ``z_mm``)."""

    lo: np.ndarray
    hi: np.ndarray
    tracks: list
    n_rows: int
    z_lo: float
    z_hi: float


class Cells(NamedTuple):
    """Pass 2 at one step: the cells' first index ``c0`` (S, 2), samples per cell, covered
    cells, the heading's pooled spread within cells (S,), the common rectangle ``w`` x ``h``,
    the maps' grid ``shape`` and each sensor's map ``origin`` (S, 2) mm."""

    c0: np.ndarray
    counts: list
    masks: list
    th_within: np.ndarray
    w: int
    h: int
    shape: tuple
    origin: np.ndarray


class Sums(NamedTuple):
    """Pass 3: normal equations per sensor and axis, the plain model's residual sums and
    rows per channel, and samples outside and inside each sensor's map."""

    nes: list
    before_ss: np.ndarray
    before_n: np.ndarray
    outside: np.ndarray
    used: np.ndarray


def sweep_extent(source, base, path, model_path):
    """Pass 1 over ``source`` for the model ``base``: an :class:`Extent`."""
    sensors = base.layout.sensors
    n_s = len(sensors)
    lo = np.full((n_s, 2), np.inf)
    hi = np.full((n_s, 2), -np.inf)
    tracks = [Track() for _ in sensors]
    z_lo, z_hi = np.inf, -np.inf
    n_rows = 0
    for lg in batches(source):
        if n_rows == 0:
            check_model_fits_log(base, lg.layout, path, model_path)
        poses, ok = ref_poses(lg, path)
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
    return Extent(lo, hi, tracks, n_rows, z_lo, z_hi)


def cell_grid(source, sensors, lo, hi, step, min_count, path):
    """Pass 2 at knot spacing ``step`` (cells aligned to multiples of it in world X, Y): :class:`Cells`."""
    n_s = len(sensors)
    c0 = np.floor(lo / step).astype(np.int64)
    ncell = np.floor(hi / step).astype(np.int64) - c0 + 1
    counts = [np.zeros(tuple(ncell[si]), dtype=np.int64) for si in range(n_s)]
    th_sum = [np.zeros(tuple(ncell[si])) for si in range(n_s)]
    th_sq = [np.zeros(tuple(ncell[si])) for si in range(n_s)]
    for lg in batches(source):
        poses, ok = ref_poses(lg, path)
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
    masks = [covered_cells(c, int(min_count), MAP_CLOSE) for c in counts]
    w, h = largest_common_rectangle(masks)
    if w < 1 or h < 1:
        raise ModelError(
            f"no {step:g} mm cell holds {min_count} samples of every sensor: the "
            "run is too sparse for a field map at this step",
            path=path,
        )
    shape = (w + 3, h + 3)
    origin = np.zeros((n_s, 2))
    for si in range(n_s):
        i, j = place_rectangle(masks[si], counts[si], w, h)
        origin[si] = (c0[si] + np.array([i, j])) * step
    return Cells(c0, counts, masks, th_within, w, h, shape, origin)


def normal_equations(source, base, cells, step, comps, two_axis, n_folds, block_mm, path):
    """Pass 3: the maps' normal equations over ``cells``' grid, the world components
    ``comps`` per sensor, a gain column where ``two_axis``, rows in ``n_folds`` hold-out
    folds (blocks of ``block_mm`` of track, or every 5th sample): :class:`Sums`."""
    sensors = base.layout.sensors
    n_s = len(sensors)
    n_ch = len(base.layout.channels)
    origin, shape = cells.origin, cells.shape
    nes = [[NormalEquations(n_folds) for _ in s.axes] for s in sensors]
    before_ss = np.zeros(n_ch)
    before_n = np.zeros(n_ch, dtype=np.int64)
    outside = np.zeros(n_s, dtype=np.int64)
    used = np.zeros(n_s, dtype=np.int64)
    for poses, readings, fold_of in pose_batches(source, path, block_mm, sensors):
        pred, _ = base.predict(poses[:, 0], poses[:, 1], poses[:, 2])
        resid = readings - pred
        signal = readings - base.offset_v  # the gain column's regressor: what the gain scales
        col = 0
        for si, s in enumerate(sensors):
            pw = sensor_world_xy(poses, s.x_mm, s.y_mm)
            *_, inside = grid_cells(pw[:, 0], pw[:, 1], origin[si], step, shape)
            outside[si] += int((~inside).sum())
            used[si] += int(inside.sum())
            for ai, axis in enumerate(s.axes):
                r = resid[:, col + ai]
                for fold in range(n_folds):
                    sel = inside & np.isfinite(r) & (fold_of == fold)
                    if not sel.any():
                        continue
                    gcol = None
                    if two_axis[si]:
                        gcol = (1.0 if axis == "x" else -1.0) * signal[sel, col + ai]
                    a = design_rows(
                        pw[sel, 0], pw[sel, 1], poses[sel, 2], origin[si], step, shape, comps[si], axis, gcol
                    )
                    nes[si][ai].add(a, r[sel], fold)
                    before_ss[col + ai] += float(r[sel] @ r[sel])
                    before_n[col + ai] += int(sel.sum())
            col += len(s.axes)
    return Sums(nes, before_ss, before_n, outside, used)
