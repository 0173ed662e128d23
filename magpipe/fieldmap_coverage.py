"""Where a run's field maps can go and what the run determines.

The knot spacings ``--map-step-mm auto`` tries (from the gap down to half the run's line
spacing, :class:`Track`), the cells each sensor swept (:func:`covered_cells`), the largest
grid every sensor covers (:func:`largest_common_rectangle`, :func:`place_rectangle`), and the
reports ``calibrate`` prints and stores: the holes of each sensor's swept area and map
(:func:`coverage_report`) and the head's parameters the run cannot determine
(:func:`identifiability_report`).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "STEP_LADDER",
    "MAX_KNOTS",
    "GAIN_MIN_THETA_RAD",
    "step_candidates",
    "HOLDOUT_BLOCK_LINES",
    "holdout_block",
    "HOLE_GAP_FRACTION",
    "HOLE_STEP_FRACTION",
    "hole_distance",
    "far_cells",
    "Track",
    "MAP_CLOSE",
    "covered_cells",
    "largest_common_rectangle",
    "place_rectangle",
    "coverage_report",
    "identifiability_report",
]


STEP_LADDER = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8.0)  # mm, about sqrt(2) apart
MAX_KNOTS = 30_000  # knots per sensor map that auto may choose (the solve's memory and time)
GAIN_MIN_THETA_RAD = np.deg2rad(1.0)  # fit a sensor's x/y gain ratio only above this spread
HOLDOUT_BLOCK_LINES = 5.0  # a held-out stretch of track is this many line spacings long
HOLE_GAP_FRACTION = 0.3  # a map cell whose centre lies farther than this many gaps, and than
HOLE_STEP_FRACTION = 0.75  # this many knot steps, from every sample of its sensor is a hole:
# flagged outside (the field's detail is about a gap wide; the spline bridges a gap of about
# a knot step between samples)
# cells of the closing that bridges gaps between passes (up to twice as many cells) when the
# maps' rectangle is chosen.  2 mapped 40 x 50 mm instead of 23 x 42 of a zigzag turning +-5 deg
# (its far sensors' passes lie up to 2.7 mm apart; 58 % of its samples in the fit instead of
# 30 %, a held-out circle's y 1.53 -> 1.32x the bound, benchmarks/calibration.py), but on the
# bundled raster it took in ragged edges whose maps are poorly determined: outside them the
# ekf lost the held-out circle by 4.5 mm.  Kept at 1 until a sample next to a hole or an edge is
# flagged by the spline's whole support.
MAP_CLOSE = 1
_TRACK_MM = 0.2
_TRACK_MAX = 400_000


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


def holdout_block(line_spacing_mm, extent_mm):
    """Length (mm of track) of the stretches held out for the smoothing and the knot spacing:
    :data:`HOLDOUT_BLOCK_LINES` times the run's line spacing (so most held-out samples lie a
    line spacing from the nearest training one, as a point between passes or in a hole does);
    a tenth of the swept extent for a run without passes."""
    ls = np.asarray(line_spacing_mm, float)
    if np.isfinite(ls).any():
        return HOLDOUT_BLOCK_LINES * float(np.nanmax(ls))
    return 0.1 * float(np.max(np.asarray(extent_mm, float)))


def hole_distance(gap_mm, step_mm):
    """Distance (mm) from every sample beyond which a map cell's centre lies in a hole."""
    return max(HOLE_GAP_FRACTION * float(gap_mm), HOLE_STEP_FRACTION * float(step_mm))


def far_cells(track, origin, step, w, h, dist_mm):
    """(w, h) bool: the cells of a fitted grid (cell (i, j) from ``origin + (i, j) step``)
    whose centres lie farther than ``dist_mm`` from every point of the sensor's ``track``."""
    from scipy.spatial import cKDTree

    if not track.pts or w < 1 or h < 1:
        return np.zeros((max(w, 0), max(h, 0)), bool)
    pts = np.concatenate(track.pts)
    ci, cj = np.meshgrid(np.arange(w), np.arange(h), indexing="ij")
    centres = np.column_stack([origin[0] + (ci.ravel() + 0.5) * step, origin[1] + (cj.ravel() + 0.5) * step])
    d, _ = cKDTree(pts).query(centres, k=1, distance_upper_bound=dist_mm)
    return ~np.isfinite(d).reshape(w, h)


class Track:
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


def covered_cells(counts, min_count, close=1):
    """Cells (nx, ny) counted as swept: at least min_count samples, gaps of up to
    ``2 * close`` cells between swept cells bridged (a morphological closing), never grown
    outwards (the field maps' rectangle: :data:`MAP_CLOSE`)."""
    from scipy.ndimage import binary_closing

    m = np.pad(counts >= min_count, close + 1)
    m = binary_closing(m, structure=np.ones((3, 3), bool), iterations=close)
    return m[close + 1 : -close - 1, close + 1 : -close - 1]


def largest_common_rectangle(masks):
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


def place_rectangle(mask, counts, w, h):
    """Start cell (i, j) of the all-True w x h block of mask holding the most samples."""
    sat = np.pad(np.cumsum(np.cumsum(mask.astype(np.int64), 0), 1), ((1, 0), (1, 0)))
    cs = np.pad(np.cumsum(np.cumsum(counts, 0), 1), ((1, 0), (1, 0)))
    full = (sat[w:, h:] - sat[:-w, h:] - sat[w:, :-h] + sat[:-w, :-h]) == w * h
    tot = cs[w:, h:] - cs[:-w, h:] - cs[w:, :-h] + cs[:-w, :-h]
    i, j = np.unravel_index(np.argmax(np.where(full, tot, -1)), full.shape)
    return int(i), int(j)


def coverage_report(sensors, counts, masks, origin, c0, step, w, h, min_count):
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


def identifiability_report(sensors, th_within, fitted, fit_position):
    """Per sensor: what the run determines beside the maps, what it cannot, and why."""
    out = {}
    for si, s in enumerate(sensors):
        two = "x" in s.axes and "y" in s.axes
        never = ["common gain (the maps take it)"]
        if not fit_position:
            never.append("position error (not fitted: with rotation the tilts take part of it)")
        entry = {"theta_within_cell_deg": float(np.rad2deg(th_within[si])), "not_determined": never}
        if two and fitted[si]:
            entry["fitted"] = ["offsets", "x/y gain ratio", "angle between the axes", "tilts out of plane"]
            entry["fitted"] += ["position error"] if fit_position else []
            # by the maps' curl (left to the maps where its chosen weight is 0: sensor_model)
            entry["fitted"] += ["common rotation of the axes"]
        elif two:
            entry["fitted"] = []
            entry["not_determined"] = [
                "offsets apart from the maps",
                "x/y gain ratio",
                "angle between the axes",
                "common rotation of the axes",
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
