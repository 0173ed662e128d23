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

The parts: the spline's evaluation and taper in :mod:`magpipe.field.bspline`; where maps can
go, the knot spacings tried and the coverage and identifiability reports in
:mod:`magpipe.fieldmap_coverage`; the sparse least squares in :mod:`magpipe.fieldmap_lsq`;
the head's physical model fitted with the maps in :mod:`magpipe.fieldmap_head`.  This module
runs the passes over the log and assembles the model.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import InputError, ModelError
from .field.basis import sensor_world_xy
from .field.bspline import grid_cells, residual_field_v, taper_knots, taper_pad
from .field.model import FieldModel, ResidualMap, load_model
from .field.model import world_components as _world_components
from .fieldmap_coverage import (
    GAIN_MIN_THETA_RAD,
    Track,
    coverage_report,
    covered_cells,
    far_cells,
    holdout_block,
    hole_distance,
    identifiability_report,
    largest_common_rectangle,
    place_rectangle,
    step_candidates,
)
from .fieldmap_head import SENSOR_PARAMS, fit_sensor_model
from .fieldmap_lsq import (
    NormalEquations,
    batches,
    choose_smooth,
    curvature_penalty,
    design_rows,
    fold_sets,
    pose_batches,
    ref_poses,
    solve_maps,
)
from .io.log import Log

__all__ = [
    "FieldCalResult",
    "fit_field_map",
    "calibrate_field",
    "residual_field_v",  # lives in magpipe.field.bspline; here for the simulator's import
    "DEFAULT_STEP_MM",
    "DEFAULT_MIN_COUNT",
]

DEFAULT_STEP_MM = "auto"
STEP_GAIN = 0.97  # a finer step must cut the held-out residual by 3 % to be tried further
GAP_TOL_MM = 1e-3
DEFAULT_MIN_COUNT = 2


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
                    + (
                        f"; {cov['hole_cells_flagged']} cells farther than {inf['hole_distance_mm']:.2g} mm "
                        "from every sample flagged outside"
                        if cov.get("hole_cells_flagged")
                        else ""
                    )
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
    holdout_block_mm="auto",
):
    """Fit per-sensor residual maps of a calibration run; return a :class:`FieldCalResult`.

    Parameters
    ----------
    source : Log or path of a log with reference columns x_mm, y_mm (theta_rad, z_mm)
    model : FieldModel or path; an existing residual map is replaced, not refined.  A log
        whose ``z_mm`` is another gap than the model's moves the model there first
        (:meth:`FieldModel.with_gap`): the maps hold at the log's gap
    step_mm : float or ``"auto"``: the spline's knot spacing, mm.  ``auto`` tries the steps of
        :data:`~magpipe.fieldmap_coverage.STEP_LADDER` from half the run's line spacing
        (see :func:`~magpipe.fieldmap_coverage.step_candidates`) up to the gap (the field's
        finest detail is about the gap wide), coarse to fine while the held-out residual
        falls, and keeps the one with the smallest
    smooth : float or ``"auto"``: curvature weight relative to the mean data weight per
        coefficient; ``auto`` tries :data:`~magpipe.fieldmap_lsq.SMOOTH_CANDIDATES` per sensor
        (and further decades up to :data:`~magpipe.fieldmap_lsq.SMOOTH_RANGE` while the best
        is at an end) and keeps the one with the smallest held-out residual (every 5th
        sample held out)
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
    block_mm = holdout_block(spacing, hi - lo) if holdout_block_mm == "auto" else holdout_block_mm
    common = dict(
        block_mm=block_mm,
        tracks=tracks,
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
            tried.append(
                {
                    "step_mm": st,
                    "holdout_rms_v": r.info["holdout_score_v"],
                    "holdout_rows_rms_v": r.info["holdout_rows_score_v"],
                }
            )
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
    block_mm=None,
    tracks=None,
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
    masks = [covered_cells(c, int(min_count)) for c in counts]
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

    # pass 3: normal equations per channel, training and held-out rows
    comps = [_world_components(s.axes) for s in sensors]
    two_axis = [
        fit_gain and "x" in s.axes and "y" in s.axes and th_within[si] >= GAIN_MIN_THETA_RAD
        for si, s in enumerate(sensors)
    ]
    n_folds, train, test, train_n, test_n = fold_sets(block_mm)
    every = tuple(range(n_folds))
    nes = [[NormalEquations(n_folds) for _ in s.axes] for s in sensors]
    before_ss = np.zeros(len(lay.channels))
    before_n = np.zeros(len(lay.channels), dtype=np.int64)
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
                for fold in every:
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

    # solve per sensor, the smoothing chosen by held-out residual
    weights = 1.0 / np.asarray(base.noise_v, float) ** 2
    coef = np.zeros((n_s, 3, shape[0], shape[1]))
    gain = np.ones(len(lay.channels))
    after_ss = np.zeros(len(lay.channels))
    holdout_rms, noise_rms = {}, {}
    chosen, tried, head_smooth, tried_rows = {}, {}, {}, {}
    phys = [si for si, s in enumerate(sensors) if two_axis[si] and tuple(s.axes) == ("x", "y")]

    def rms(ne, c, fs):
        return float(np.sqrt(ne.ss(c, fs) / max(ne.n_rows(fs), 1)))

    col = 0
    for si, s in enumerate(sensors):
        n_ax, n_comp = len(s.axes), len(comps[si])
        n_map = shape[0] * shape[1] * n_comp
        n_coef = n_map + int(two_axis[si])
        if any(ne.n_rows() == 0 for ne in nes[si]):
            raise ModelError(f"sensor {s.id} has no readings inside its mapped area", path=path)
        pen = curvature_penalty(shape[0], shape[1], n_comp)
        if two_axis[si]:  # the gain difference is not smoothed
            import scipy.sparse as sp

            pen = sp.block_diag([pen, sp.csc_matrix((1, 1))]).tocsc()
        wts = weights[col : col + n_ax]
        chosen[s.id], c_tr, trial = choose_smooth(nes[si], wts, pen, n_coef, smooth, train=train, held=test)
        if trial is not None:
            tried[s.id] = trial
        smooth_n = chosen[s.id]
        if smooth == "auto" and train_n != train:
            # every 5th sample held out chooses too: the maps take the heavier of the two
            # choices (the stretches alone can choose a lighter smoothing that leaves the
            # maps' noise where they are well sampled)
            smooth_n, c_h, trial_n = choose_smooth(nes[si], wts, pen, n_coef, smooth, train=train_n, held=test_n)
            tried_rows[s.id] = trial_n
            if smooth_n > chosen[s.id]:
                chosen[s.id] = smooth_n
                c_tr = solve_maps(nes[si], wts, pen, smooth_n, train, n_coef, x0=c_tr)
        c = solve_maps(nes[si], wts, pen, chosen[s.id], every, n_coef, x0=c_tr)
        c_n = c_tr if train_n == train else solve_maps(nes[si], wts, pen, chosen[s.id], train_n, n_coef, x0=c)
        for ai in range(n_ax):
            ne = nes[si][ai]
            after_ss[col + ai] = ne.ss(c)
            holdout_rms[lay.channels[col + ai]] = rms(ne, c_tr, test)
            noise_rms[lay.channels[col + ai]] = rms(ne, c_n, test_n)
        if two_axis[si]:
            eps = float(c[n_map])
            for ai, axis in enumerate(s.axes):
                gain[col + ai] = (
                    1.0 / (1.0 - eps) if axis == "x" else 1.0 / (1.0 + eps) if axis == "y" else 1.0
                )
        head_smooth[s.id] = chosen[s.id]
        if physical and si in phys and train_n != train:
            # the head's parameters are fitted with maps smoothed as every 5th sample held out
            # says: the stretches' heavier smoothing biases the maps where they are well
            # sampled, and the axes and tilts would take the bias
            if smooth != "auto":
                smooth_n, c_h, _ = choose_smooth(nes[si], wts, pen, n_coef, smooth, train=train_n, held=test_n)
            head_smooth[s.id] = smooth_n
            c = solve_maps(nes[si], wts, pen, head_smooth[s.id], every, n_coef, x0=c_h)
        grid = c[:n_map].reshape(shape[0], shape[1], n_comp)
        for ci, j in enumerate(comps[si]):
            coef[si, j] = grid[:, :, ci]
        col += n_ax

    # the physical sensor model where the run turns enough to determine it
    offset = np.array(base.offset_v, float)
    axis_rad = np.zeros((len(lay.channels), 2))
    sensor_off = np.zeros((n_s, 2))
    sensor_params = {}
    if phys and physical:
        coef, models, nes_p, sols, history = fit_sensor_model(
            source,
            base,
            step,
            origin,
            shape,
            coef,
            head_smooth,
            weights,
            phys,
            path,
            smooth == "auto",
            fit_position,
            block_mm,
            chosen,
        )
        for si in phys:
            cx0 = lay.channels.index(f"{sensors[si].id}_x")
            c_tr, sol, c_n = sols[si]
            sm = models[si]
            for ai in range(2):
                o, g, delta, tau, _ = sm.channel(ai)
                offset[cx0 + ai], gain[cx0 + ai] = o, g
                axis_rad[cx0 + ai] = delta, tau
                ne = nes_p[si][ai]
                after_ss[cx0 + ai] = ne.ss(sol)
                holdout_rms[lay.channels[cx0 + ai]] = rms(ne, c_tr, test)
                noise_rms[lay.channels[cx0 + ai]] = rms(ne, c_n, test_n)
            sensor_off[si] = sm.p[6:8]
            names = SENSOR_PARAMS if fit_position else SENSOR_PARAMS[:6]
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
        "smooth_head_fit": head_smooth,
        "smooth_candidates": tried,
        "smooth_candidates_rows": tried_rows,
        "min_count": int(min_count),
        "source": str(path),
        "base_model": {"path": str(model_path), "fingerprint": model_fingerprint(base)},
        "n_samples": int(n_rows),
        "residual_rms_before_v": dict(zip(ch, map(float, rms_before), strict=True)),
        "residual_rms_after_v": dict(zip(ch, map(float, rms_after), strict=True)),
        "holdout_rms_v": holdout_rms,
        "holdout_block_mm": None if block_mm is None else float(block_mm),
        "holdout_rows_rms_v": noise_rms,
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
        "coverage": coverage_report(sensors, counts, masks, origin, c0, step, w, h, int(min_count)),
        "identifiability": identifiability_report(sensors, th_within, two_axis, fit_position),
    }
    info["physical_possible"] = bool(phys) and not physical
    info["holdout_score_v"] = float(np.sqrt(np.mean([v**2 for v in holdout_rms.values()])))
    info["holdout_rows_score_v"] = float(np.sqrt(np.mean([v**2 for v in noise_rms.values()])))
    pad = taper_knots(step)
    info["margin_knots"] = pad
    info["taper"] = (
        f"each map falls smoothly to zero over {pad - 3} knots beyond its fitted grid and is zero "
        "over the last 3 (the plain model beyond); flagged outside from the fitted grid's edge"
    )
    # the cells too far from every sample (the run's holes): flagged outside, so the solvers
    # weigh that sensor as off its map there rather than trust a map nothing determined
    holes = None
    if tracks is not None:
        far_mm = hole_distance(base.gap_mm, step)
        far = [far_cells(tracks[si], origin[si], step, w, h, far_mm) for si in range(n_s)]
        for si, s in enumerate(sensors):
            info["coverage"][s.id]["hole_cells_flagged"] = int(far[si].sum())
        info["hole_distance_mm"] = far_mm
        if any(f.any() for f in far):
            holes = np.zeros((n_s, shape[0] + 2 * pad, shape[1] + 2 * pad), bool)
            for si in range(n_s):
                holes[si, pad : pad + w, pad : pad + h] = far[si]
    rmap = ResidualMap(
        step_mm=step, origin_mm=origin - pad * step, coef=taper_pad(coef, pad), info=info, holes=holes
    )
    # the solvers' noise: the residual of every 5th sample held out (what the map does next to
    # its samples; the stretches held out for the choices are the harder case of its holes),
    # never less than the residual on the data it was fitted to
    held = np.array([noise_rms.get(c, np.nan) for c in ch])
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
