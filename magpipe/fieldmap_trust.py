"""How far to trust the field maps where a sensor is: its distance to the calibration samples.

Between a calibration run's passes the maps interpolate, and their error grows with the
distance d from a sensor's point to the nearest sample of that sensor.  On a crossed matrix's
zigzag turning +-5 deg (passes 1 mm apart at the head's centre, up to 2.7 mm at its far
sensors) a held-out circle read 1.15, 1.40, 1.90 and 2.67 mV rms at d of 0-0.25, 0.25-0.5,
0.5-0.75 and 0.75-1 mm: the noise, plus a map error of about ``slope * d``
(``benchmarks/map_weights.py``).  So the solvers weigh a channel inside its sensor's map by
``1 / (noise^2 + (slope d)^2)`` (:func:`magpipe.solvers.common.outside_weights`), not alike
everywhere.  Cells farther than the hole distance stay flagged outside
(:func:`magpipe.fieldmap_coverage.far_cells`), and their weight goes on falling with the
distance (as its square beyond the hole distance), never below the plain model's: a weight
that dropped at a hole cell's edge put a sample whose true pose had a sensor in the hole, and
whose estimate did not, 30-260 um off on the held-out circles of ``benchmarks/calibration.py``.

- :func:`sample_distances`: d at the centres of each map cell's four quarters (half a knot
  step apart: at whole cells the weights follow the passes too coarsely, and a held-out circle
  came out worse than with none);
- :func:`holdout_mean_sq_distance`: the mean d^2 of the samples a hold-out of stretches of
  track leaves out (:func:`magpipe.fieldmap_lsq.pose_batches`), from the points it keeps;
- :func:`error_slopes`: per channel, the slope that explains the hold-out's excess residual
  between passes over the one next to the samples (the solvers' noise).
"""

from __future__ import annotations

import numpy as np

from .fieldmap_lsq import HOLDOUT_EVERY

__all__ = [
    "QUARTERS",
    "D_MAX_MM",
    "sample_distances",
    "holdout_mean_sq_distance",
    "error_slopes",
    "map_trust",
]

QUARTERS = 2  # distances kept at 2 x 2 points a map cell
D_MAX_MM = 99.0  # distances stored no larger (the model's JSON holds finite numbers)


def sample_distances(tracks, origin_mm, step, gx, gy):
    """(S, 2 gx, 2 gy) distances (mm, at most :data:`D_MAX_MM`): entry ``[s, 2 i + a, 2 j + b]``
    from the centre of quarter (a, b) of cell (i, j) of sensor s's map grid (cell (i, j) from
    ``origin_mm[s] + (i, j) step``) to the nearest point of the sensor's track."""
    from scipy.spatial import cKDTree

    q = QUARTERS
    out = np.full((len(tracks), q * gx, q * gy), D_MAX_MM)
    for si, tr in enumerate(tracks):
        if not tr.pts:
            continue
        pu = origin_mm[si][0] + (np.arange(q * gx) + 0.5) * step / q
        pv = origin_mm[si][1] + (np.arange(q * gy) + 0.5) * step / q
        pts = np.column_stack([np.repeat(pu, len(pv)), np.tile(pv, len(pu))])
        d, _ = cKDTree(np.concatenate(tr.pts)).query(pts, k=1, distance_upper_bound=D_MAX_MM)
        out[si] = np.minimum(d, D_MAX_MM).reshape(q * gx, q * gy)
    return out


def holdout_mean_sq_distance(track, block_mm):
    """Mean squared distance (mm^2) from the track's points that a hold-out of stretches
    ``block_mm`` long (every :data:`HOLDOUT_EVERY`-th, along the track) leaves out to the
    nearest point it keeps; NaN where there is no such split."""
    from scipy.spatial import cKDTree

    if block_mm is None or not track.pts:
        return float("nan")
    pts, arc = np.concatenate(track.pts), np.concatenate(track.arc)
    held = np.floor(arc / block_mm).astype(np.int64) % HOLDOUT_EVERY == 2
    if not held.any() or held.all():
        return float("nan")
    d, _ = cKDTree(pts[~held]).query(pts[held], k=1)
    return float(np.mean(d**2))


def error_slopes(block_rms_v, rows_rms_v, mean_sq_mm2):
    """Per channel, the map error's growth (V/mm) with the distance to the samples:
    ``sqrt((block^2 - rows^2) / mean d^2)`` from the residual held out between passes
    (``block_rms_v``) and next to the samples (``rows_rms_v``), ``mean_sq_mm2`` the held-out
    samples' mean squared distance (each channel's sensor's); 0 where undetermined."""
    block, rows = np.asarray(block_rms_v, float), np.asarray(rows_rms_v, float)
    msd = np.asarray(mean_sq_mm2, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.maximum(block**2 - rows**2, 0.0) / msd
    return np.where(np.isfinite(a) & (msd > 0), np.sqrt(a), 0.0)


def map_trust(layout, tracks, origin_mm, step, grid, block_mm, block_rms_v, rows_rms_v):
    """(distances (S, 2 Gx, 2 Gy) of :func:`sample_distances` over the padded grid ``grid``
    (Gx, Gy) from ``origin_mm``, slopes (C,) V/mm of :func:`error_slopes`) of a calibration
    run; the hold-outs' residuals come as {channel: V}."""
    msd = [holdout_mean_sq_distance(tr, block_mm) for tr in tracks]
    ch_msd = [m for s, m in zip(layout.sensors, msd, strict=True) for _ in s.axes]
    chans = layout.channels
    slopes = error_slopes([block_rms_v[c] for c in chans], [rows_rms_v[c] for c in chans], ch_msd)
    dist = sample_distances(tracks, origin_mm, step, grid[0], grid[1])
    return dist, slopes
