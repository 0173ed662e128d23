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
(``step_mm`` square) it swept: each holds at least ``min_count`` of its samples, or lies in
a gap of up to two cells between such cells (the cells farther than the hole distance
from every sample are holes, flagged as outside).  The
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
the head's physical model fitted with the maps, and the maps held curl-free with it, in
:mod:`magpipe.fieldmap_head`; how far to
trust the maps where a sensor is (its distance to the samples) in
:mod:`magpipe.fieldmap_trust`.  This module runs the passes over the log and assembles the model.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from .errors import InputError, ModelError
from .field.bspline import residual_field_v, taper_knots, taper_pad
from .field.model import FieldModel, ResidualMap, load_model, world_components
from .fieldmap_coverage import (
    GAIN_MIN_THETA_RAD,
    coverage_report,
    far_cells,
    holdout_block,
    hole_distance,
    identifiability_report,
    step_candidates,
)
from .fieldmap_head import CURL_CANDIDATES, SENSOR_PARAMS, fit_sensor_model
from .fieldmap_lsq import fold_sets, solve_sensor_maps
from .fieldmap_passes import cell_grid, normal_equations, sweep_extent
from .fieldmap_trust import map_trust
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
            tried = ", ".join(f"{t['step_mm']:g} mm {1e3 * t['score_v']:.2f} mV" for t in sc["tried"])
            ls = [v for v in sc["line_spacing_mm"].values() if v is not None]
            lines.append(
                f"knot spacing auto: gap {sc['gap_mm']:g} mm, line spacing "
                + (f"{max(ls):.2f} mm" if ls else "unknown")
                + f"; held out (between passes and next to samples) {tried} -> {sc['chosen_mm']:g} mm"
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
        if any(cov.get("hole_cells_flagged") for cov in inf.get("coverage", {}).values()):
            # between passes the maps' error grows with the distance to the nearest sample (the
            # crossed +-5 deg zigzag: 1.0 mV within 0.5 mm, 2-7 mV at 0.5-1 mm, 15 mV at 1-1.5 mm)
            lines.append(
                f"  to fill the holes: a run whose passes lie at most {2 * inf['hole_distance_mm']:.2g} mm "
                "apart at every sensor (a run that turns spreads them: a sensor r mm from the centre "
                "moves r dtheta across them)"
            )
        if self.model.residual_map.error_slope_v_per_mm is not None:
            slopes = zip(self.model.channels, self.model.residual_map.error_slope_v_per_mm, strict=True)
            lines.append(
                "maps' error with the distance to the samples (held out between passes; weighs the "
                "channels): " + ", ".join(f"{ch} {1e3 * v:.2f}" for ch, v in slopes) + " mV/mm"
            )
        for sid, p in inf.get("sensor_model", {}).items():
            lines.append(
                f"  sensor {sid}: y/x gain ratio {np.exp(-p['gain_ratio']):.5f}, axes at "
                f"{90 - np.rad2deg(p['axis_angle']):.3f} deg"
                + (
                    f" turned {np.rad2deg(p['axis_rotation']):.3f} deg (curl weight {p['curl_weight']:g})"
                    if p.get("curl_weight", 0) > 0
                    else " (their common turn held by the maps: curl weight 0)"
                )
                + f", tilts {np.rad2deg(p['tilt_x']):.3f} / "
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
    curl_weights=CURL_CANDIDATES,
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
        (:func:`_step_score`, with the head's model fitted where the run turns) falls by 3 %,
        and keeps the one with the smallest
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
    curl_weights : the weights of the penalty on the in-plane curl of the plain model plus the
        maps (the field above the magnets is a gradient) tried where the head's model is
        fitted, relative as ``smooth``; the one with the least held-out residual between
        passes is kept per sensor.  ``(0.0,)`` leaves the maps free of it, and the axes'
        common rotation to the maps

    The maps end in a band of :func:`taper_knots` knots where they fall smoothly to zero
    (the plain model beyond): a pose leaving the maps moves its estimate smoothly, never
    by a jump; the solvers flag it (``F_OUTSIDE_MAP``) from the band's inner edge on.
    """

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
    ext = sweep_extent(source, base, path, model_path)
    lo, hi, tracks = ext.lo, ext.hi, ext.tracks
    base, gap_note = _at_run_gap(base, ext.z_lo, ext.z_hi, path)
    spacing = [t.line_spacing() for t in tracks]
    block_mm = holdout_block(spacing, hi - lo) if holdout_block_mm == "auto" else holdout_block_mm
    common = dict(
        ext=ext,
        block_mm=block_mm,
        smooth=smooth,
        min_count=int(min_count),
        path=path,
        fit_gain=fit_gain,
        fit_position=fit_position,
        curl_weights=tuple(float(k) for k in curl_weights),
    )
    if not auto_step:
        res = _fit_at(source, base, step, **common)
    else:
        cands = step_candidates(spacing, base.gap_mm, hi - lo)
        tried, res = [], None
        for st in cands:  # coarse to fine: stop once a finer step no longer helps
            # each step scored with the head's model where the run turns: on the maps alone
            # the head's heading-dependent readings count as misfit at every step, and the
            # choice stopped too coarse (1.4 mm on a superposed +-5 deg zigzag, where 1 mm took
            # a held-out circle from 1.65 / 2.08 to 1.16 / 1.28x the bound,
            # benchmarks/calibration.py)
            try:
                r = _fit_at(source, base, st, **common)
            except ModelError:  # too fine for the run's coverage
                break
            tried.append(
                {
                    "step_mm": st,
                    "holdout_rms_v": r.info["holdout_score_v"],
                    "holdout_rows_rms_v": r.info["holdout_rows_score_v"],
                    "score_v": _step_score(r.info),
                }
            )
            if res is None or _step_score(r.info) < _step_score(res.info):
                better = res is None or _step_score(r.info) < STEP_GAIN * _step_score(res.info)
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
    res.info["base_model"] = {"path": str(model_path), **res.info["base_model"]}
    if gap_note is not None:
        res.info["gap_moved"] = gap_note
    return res


def _at_run_gap(base, z_lo, z_hi, path):
    """(model, note): ``base`` moved to the log's constant gap where its reference has one
    other than the model's (the maps hold at the log's gap); a varying gap is refused."""
    if not np.isfinite(z_lo):
        return base, None
    if z_hi - z_lo > GAP_TOL_MM:
        raise InputError(
            f"the log's gap z_mm varies from {z_lo:g} to {z_hi:g} mm; a field map holds at "
            "one gap: calibrate on a run at a constant gap",
            path=path,
            column="z_mm",
        )
    z_run = 0.5 * (z_lo + z_hi)
    if abs(z_run - base.gap_mm) <= GAP_TOL_MM:
        return base, None
    return base.with_gap(z_run), {"model_gap_mm": float(base.gap_mm), "log_gap_mm": z_run}


def _fit_at(
    source, base, step, *, ext, smooth, min_count, path, fit_gain, fit_position, block_mm, curl_weights
):
    """The maps at one knot spacing (passes 2 and 3 and the solve) over the run's extent
    ``ext`` (pass 1, :class:`~magpipe.fieldmap_passes.Extent`): a FieldCalResult."""
    from .field.model import model_fingerprint

    lo, hi, tracks, n_rows = ext.lo, ext.hi, ext.tracks, ext.n_rows
    lay = base.layout
    sensors = lay.sensors
    n_s = len(sensors)

    cells = cell_grid(source, sensors, lo, hi, step, min_count, path)
    c0, counts, masks, th_within, w, h, shape, origin = cells
    comps = [world_components(s.axes) for s in sensors]
    two_axis = [
        fit_gain and "x" in s.axes and "y" in s.axes and th_within[si] >= GAIN_MIN_THETA_RAD
        for si, s in enumerate(sensors)
    ]
    n_folds, train, test, train_n, test_n = fold_sets(block_mm)
    every = tuple(range(n_folds))
    sums = normal_equations(source, base, cells, step, comps, two_axis, n_folds, block_mm, path)
    nes, before_ss, before_n, outside, used = sums

    # solve per sensor, the smoothing chosen by held-out residual
    weights = 1.0 / np.asarray(base.noise_v, float) ** 2
    coef = np.zeros((n_s, 3, shape[0], shape[1]))
    gain = np.ones(len(lay.channels))
    after_ss = np.zeros(len(lay.channels))
    holdout_rms, noise_rms = {}, {}
    chosen, tried, head_smooth, tried_rows = {}, {}, {}, {}
    phys = [si for si, s in enumerate(sensors) if two_axis[si] and tuple(s.axes) == ("x", "y")]

    folds = (train, test, train_n, test_n, every)
    col = 0
    for si, s in enumerate(sensors):
        n_ax, n_comp = len(s.axes), len(comps[si])
        n_map = shape[0] * shape[1] * n_comp
        if any(ne.n_rows() == 0 for ne in nes[si]):
            raise ModelError(f"sensor {s.id} has no readings inside its mapped area", path=path)
        wts = weights[col : col + n_ax]
        head = si in phys
        sol = solve_sensor_maps(nes[si], wts, (shape, n_comp, two_axis[si]), smooth, folds, head)
        chosen[s.id], head_smooth[s.id] = sol.smooth, sol.head_smooth
        if sol.trial is not None:
            tried[s.id] = sol.trial
        if sol.trial_rows is not None:
            tried_rows[s.id] = sol.trial_rows
        for ai in range(n_ax):
            ne = nes[si][ai]
            after_ss[col + ai] = ne.ss(sol.c_all)
            holdout_rms[lay.channels[col + ai]] = _rms(ne, sol.c_tr, test)
            noise_rms[lay.channels[col + ai]] = _rms(ne, sol.c_n, test_n)
        if two_axis[si]:
            eps = float(sol.c_all[n_map])
            for ai, axis in enumerate(s.axes):
                gain[col + ai] = (
                    1.0 / (1.0 - eps) if axis == "x" else 1.0 / (1.0 + eps) if axis == "y" else 1.0
                )
        grid = sol.c[:n_map].reshape(shape[0], shape[1], n_comp)
        for ci, j in enumerate(comps[si]):
            coef[si, j] = grid[:, :, ci]
        col += n_ax

    # the physical sensor model where the run turns enough to determine it
    head = _Head(np.array(base.offset_v, float), np.zeros((len(lay.channels), 2)), np.zeros((n_s, 2)), {})
    if phys:
        args = (origin, shape, coef, head_smooth, weights, phys, path, smooth == "auto", fit_position)
        coef, models, nes_p, sols, _ = fit_sensor_model(
            source, base, step, *args, block_mm, chosen, curl_weights
        )
        for si in phys:
            cx0 = lay.channels.index(f"{sensors[si].id}_x")
            c_tr, sol, c_n = sols[si]
            sm = models[si]
            for ai in range(2):
                o, g, delta, tau, _ = sm.channel(ai)
                head.offset[cx0 + ai], gain[cx0 + ai] = o, g
                head.axis_rad[cx0 + ai] = delta, tau
                ne = nes_p[si][ai]
                after_ss[cx0 + ai] = ne.ss(sol)
                holdout_rms[lay.channels[cx0 + ai]] = _rms(ne, c_tr, test)
                noise_rms[lay.channels[cx0 + ai]] = _rms(ne, c_n, test_n)
            head.sensor_off[si] = sm.p[6:8]
            keep = [n for n in SENSOR_PARAMS if fit_position or not n.startswith("position")]
            head.params[sensors[si].id] = {n: float(sm.p[SENSOR_PARAMS.index(n)]) for n in keep}
            head.params[sensors[si].id]["curl_weight"] = float(sm.curl_weight)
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
        "base_model": {"fingerprint": model_fingerprint(base)},  # its path: fit_field_map's
        "n_samples": int(n_rows),
        "residual_rms_before_v": dict(zip(ch, map(float, rms_before), strict=True)),
        "residual_rms_after_v": dict(zip(ch, map(float, rms_after), strict=True)),
        "holdout_rms_v": holdout_rms,
        "holdout_block_mm": None if block_mm is None else float(block_mm),
        "holdout_rows_rms_v": noise_rms,
        **_boxes(sensors, lo, hi, origin, w, h, step),
        "gain": dict(zip(ch, map(float, gain), strict=True)),
        "theta_within_cell_rad": {s.id: float(th_within[si]) for si, s in enumerate(sensors)},
        "gain_fitted": {s.id: bool(two_axis[si]) for si, s in enumerate(sensors)},
        "samples_in_map": {s.id: int(used[si]) for si, s in enumerate(sensors)},
        "outside_samples": {s.id: int(outside[si]) for si, s in enumerate(sensors)},
        "coverage": coverage_report(sensors, counts, masks, origin, c0, step, w, h, int(min_count)),
        "identifiability": identifiability_report(sensors, th_within, two_axis, fit_position),
    }
    info["holdout_score_v"] = float(np.sqrt(np.mean([v**2 for v in holdout_rms.values()])))
    info["holdout_rows_score_v"] = float(np.sqrt(np.mean([v**2 for v in noise_rms.values()])))
    pad = taper_knots(step)
    info["margin_knots"] = pad
    info["taper"] = (
        f"each map falls smoothly to zero over {pad - 3} knots beyond its fitted grid and is zero "
        "over the last 3 (the plain model beyond); flagged outside from the fitted grid's edge"
    )
    holes = _holes(sensors, tracks, base.gap_mm, origin, step, w, h, shape, pad, info)
    grid = (shape[0] + 2 * pad, shape[1] + 2 * pad)
    dist, slopes = map_trust(lay, tracks, origin - pad * step, step, grid, block_mm, holdout_rms, noise_rms)
    rmap = ResidualMap(step, origin - pad * step, taper_pad(coef, pad), info, holes, dist, slopes)
    # the solvers' noise: the residual of every 5th sample held out (what the map does next to
    # its samples; the stretches held out for the choices are the harder case of its holes),
    # never less than the residual on the data it was fitted to
    held = np.array([noise_rms.get(c, np.nan) for c in ch])
    noise = np.where(before_n > 0, np.fmax(np.maximum(rms_after, 1e-9), held), base.noise_v)
    fit_info = {**base.fit_info, "field_map": {"source": str(path), "step_mm": step}}
    extra = {}
    if head.params:
        info["sensor_model"] = head.params
        extra = {"axis_rad": head.axis_rad, "offset_v": head.offset}
        if fit_position:
            extra["sensor_offset_mm"] = head.sensor_off
    gains = gain if any(two_axis) else None
    new = replace(base, residual_map=rmap, noise_v=noise, fit_info=fit_info, gain=gains, **extra)
    return FieldCalResult(new, info)


def _step_score(info):
    """A knot spacing's score: the held-out residuals between passes (stretches of track held
    out) and next to the samples (every 5th row) in quadrature, as a held-out run meets both.
    Between passes alone, a turning zigzag's 1.4 and 1 mm knots scored alike (4.08 and 4.06 mV)
    where next to the samples 1 mm was 11 % better.  Next to the samples alone cannot see the
    holes."""
    return float(np.hypot(info["holdout_score_v"], info["holdout_rows_score_v"]) / np.sqrt(2.0))


def _rms(ne, c, folds):
    """The rms residual of the solution ``c`` on the rows of ``folds``."""
    return float(np.sqrt(ne.ss(c, folds) / max(ne.n_rows(folds), 1)))


class _Head(NamedTuple):
    """The head's parameters beside the maps: per channel offset (V) and axis angles (rad),
    per sensor its position error (mm), and by sensor id the fitted parameters."""

    offset: np.ndarray
    axis_rad: np.ndarray
    sensor_off: np.ndarray
    params: dict


def _boxes(sensors, lo, hi, origin, w, h, step):
    """The model info's ``swept_mm`` and ``mapped_mm``: each sensor's swept and mapped box."""

    def box(x0, x1, y0, y1):
        return {"x": [float(x0), float(x1)], "y": [float(y0), float(y1)]}

    return {
        "swept_mm": {s.id: box(lo[si, 0], hi[si, 0], lo[si, 1], hi[si, 1]) for si, s in enumerate(sensors)},
        "mapped_mm": {
            s.id: box(origin[si, 0], origin[si, 0] + w * step, origin[si, 1], origin[si, 1] + h * step)
            for si, s in enumerate(sensors)
        },
    }


def _holes(sensors, tracks, gap_mm, origin, step, w, h, shape, pad, info):
    """The cells too far from every sample (the run's holes) as the maps' padded (S, Gx, Gy)
    mask, or None: flagged outside, so the solvers weigh that sensor as off its map there
    rather than trust a map nothing determined.  Counts go into ``info``."""
    far_mm = hole_distance(gap_mm, step)
    far = [far_cells(tracks[si], origin[si], step, w, h, far_mm) for si in range(len(tracks))]
    for s, f in zip(sensors, far, strict=True):
        info["coverage"][s.id]["hole_cells_flagged"] = int(f.sum())
    info["hole_distance_mm"] = far_mm
    if not any(f.any() for f in far):
        return None
    holes = np.zeros((len(tracks), shape[0] + 2 * pad, shape[1] + 2 * pad), bool)
    for si, f in enumerate(far):
        holes[si, pad : pad + w, pad : pad + h] = f
    return holes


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
