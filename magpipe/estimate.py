"""estimate: from a log and a fitted model to the platen's trajectory.

Streams the log through the chosen solver in batches (memory stays bounded),
counts the pitches crossed and writes the trajectory format
(``magpipe.trajectory/1``): ``t_s, x_mm, y_mm, theta_rad, periods_x, periods_y,
residual_rms_v, iterations, std_x_mm, std_y_mm, std_theta_rad, valid, flags, nis``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .field.model import load_model
from .io.log import iter_log, log_batches
from .io.trajectory import TRAJ_FORMAT, Trajectory
from .parallel import PARALLEL_SOLVERS, PieceSolver
from .screen import StuckScreen
from .solvers import common as C
from .solvers.base import SolverSettings, get_solver

# rows per streamed batch: ~1.8 kB of working memory a row (readings, pose outputs, the
# Parquet pages read and written); 100k keeps a run of any length near 400 MB
BATCH_ROWS = 100_000
AUTO_JOBS_ROWS = 200_000  # --jobs auto: shorter logs solve in order (a thread costs more)

__all__ = ["Trajectory", "EstimateResult", "estimate", "estimate_log", "TRAJ_FORMAT"]


@dataclass
class EstimateResult:
    """What an estimate run did: counts, events and throughput."""

    output: str | None
    solver: str
    samples: int
    valid: int
    elapsed_s: float
    events: dict
    rejected: dict
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def samples_per_s(self):
        return self.samples / self.elapsed_s if self.elapsed_s > 0 else float("inf")

    def summary(self):
        ev = ", ".join(f"{k} {v}" for k, v in self.events.items() if v)
        rej = ", ".join(f"{k} {v}" for k, v in self.rejected.items() if v)
        lines = [
            f"{self.solver}: {self.samples} samples, {self.valid} valid, "
            f"{self.elapsed_s:.2f} s ({self.samples_per_s:,.0f} samples/s)"
            + (f" -> {self.output}" if self.output else "")
        ]
        if ev:
            lines.append(f"events: {ev}")
        if rej:
            lines.append(f"rejected readings: {rej}")
        lines += [f"note: {n}" for n in self.notes]
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


EVENT_NAMES = (
    "reacquired",
    "ambiguous",
    "lost_lock",
    "predicted",
    "outside_map",
    "invalid",
    "period_uncertain",
)


def _prepare(model, solver_name, settings, noise_v, gap_mm):
    settings = settings or SolverSettings()
    solver = get_solver(solver_name)
    solver.check(model, settings)
    if gap_mm is not None:
        model = model.with_gap(gap_mm)
    if noise_v is not None:
        model = model.with_noise(noise_v)
    st = settings.as_array(model.layout, model.lattice().basis_mm)
    if settings.max_iter == SolverSettings.max_iter and solver_name == "glsdc":
        st[C.S_MAX_ITER] = 200  # alpha = 0.2 needs tens of iterations from a cold start
    inv_var = 1.0 / np.asarray(model.noise_v, float) ** 2
    if model.residual_map is not None:
        # outside its maps a calibrated model is the plain Fourier model: weigh it so there
        before = model.residual_map.info.get("residual_rms_before_v", {})
        out_noise = np.array(
            [max(float(before.get(c, n)), n) for c, n in zip(model.channels, model.noise_v, strict=True)]
        )
        st = np.concatenate([st, 1.0 / out_noise**2])
        slope = model.residual_map.error_slope_v_per_mm
        if slope is not None and model.residual_map.distance_mm is not None:
            # inside the maps a channel's map error grows with its distance to the samples
            far = float(model.residual_map.info.get("hole_distance_mm", np.inf))
            st = np.concatenate([st, np.asarray(slope, float) ** 2, [far]])
    return model, solver, settings, st, inv_var


def _columns(t, out, pitch, zero_x, zero_y, amp):
    valid = out[:, C.O_VALID] > 0.5
    x, y = out[:, C.O_X], out[:, C.O_Y]
    with np.errstate(invalid="ignore"):
        px = np.floor((x - zero_x) / pitch)
        py = np.floor((y - zero_y) / pitch)
    cols = {
        "t_s": t,
        "x_mm": x,
        "y_mm": y,
        "theta_rad": out[:, C.O_TH],
        "periods_x": np.where(np.isfinite(px), px, -(2**62)).astype(np.int64),
        "periods_y": np.where(np.isfinite(py), py, -(2**62)).astype(np.int64),
        "residual_rms_v": out[:, C.O_RES],
        "iterations": out[:, C.O_ITER].astype(np.int64),
        "std_x_mm": out[:, C.O_SX],
        "std_y_mm": out[:, C.O_SY],
        "std_theta_rad": out[:, C.O_STH],
        "valid": valid & np.isfinite(x) & np.isfinite(y),
        "flags": out[:, C.O_FLAGS].astype(np.int64),
        "nis": out[:, C.O_NIS],
    }
    if amp:
        cols["amp_a"] = out[:, C.O_AMP_A]
        cols["amp_b"] = out[:, C.O_AMP_B]
    return cols


def _run(
    batches, model, solver_name, settings, noise_v, gap_mm, sink, progress, total, caltable=None, jobs=1
):
    fingerprint = model.fingerprint()  # of the model as given, before noise or gap
    model, solver, settings, st, inv_var = _prepare(model, solver_name, settings, noise_v, gap_mm)
    absolute = None
    if settings.absolute:  # the first sample's fix over the mapped area: the start hint
        from .absolute import start_from_first_sample

        batches, absolute, _ = start_from_first_sample(batches, model, settings, st, inv_var)
    arrays = model.arrays()
    lay = model.layout
    carry = solver.init_carry(model, settings)
    rejected = np.zeros(len(lay.channels), dtype=np.int64)
    events = np.zeros(C.N_EVENTS, dtype=np.int64)
    screen = StuckScreen(lay.channels)
    gaps = _GapCount()
    motion = _MotionCheck() if solver_name in ("ekf", "ukf") else None
    first_unc = None
    n = n_valid = 0
    pieces = None
    if jobs > 1 and solver_name in PARALLEL_SOLVERS:
        pieces = PieceSolver(solver, model, settings, inv_var, arrays, st, carry, model.lattice(), jobs)
    t0 = time.perf_counter()
    for lg in batches:
        t = np.ascontiguousarray(lg.t_s, dtype=np.float64)
        gaps.add(t)
        readings = np.ascontiguousarray(screen.apply(t, lg.readings_v), dtype=np.float64)
        if pieces is not None:
            out = pieces.run(t, readings, rejected, events)
        else:
            out = np.empty((len(t), C.N_OUT), order="F")  # columns contiguous for the outputs
            carry = solver.run_batch(t, readings, inv_var, arrays, st, carry, out, rejected, events)
        cols = _columns(t, out, lay.pitch_mm, lay.zero_x_mm, lay.zero_y_mm, settings.estimate_amplitude)
        if caltable is not None:
            cols = caltable.apply_columns(cols)
        if first_unc is None and events[C.E_UNCERTAIN]:
            k = np.flatnonzero(cols["flags"] & C.F_PERIOD_UNCERTAIN)
            first_unc = float(t[k[0]]) if k.size else None
        if motion is not None:
            motion.add(cols)
        n += len(t)
        n_valid += int(cols["valid"].sum())
        sink(cols)
        if progress is not None:
            progress(len(t), total)
    elapsed = time.perf_counter() - t0
    if pieces is not None:
        pieces.close()
    sym = model.lattice()
    warnings = screen.warnings() + gaps.warnings()
    if motion is not None:
        warnings += motion.warnings(settings.accel_std_mm_s2)
    ev = dict(zip(EVENT_NAMES, map(int, events), strict=True))
    if ev["period_uncertain"]:
        warnings.append(
            f"the motion could not bridge a gap in the readings (at t = {first_unc:.6g} s): "
            f"look-alike poses lie {sym.lookalike_mm:.3g} mm apart, so the period count from "
            "there on may be off (flags bit 16)"
        )
    if ev["ambiguous"]:
        warnings.append(
            f"{ev['ambiguous']} acquisitions could not choose between look-alike poses "
            f"(flags bit 2): {sym.describe()}"
        )
    info = {
        "solver": solver_name,
        "settings": settings.to_dict(),
        "model": {
            "basis": model.basis,
            "harmonics": list(model.harmonics),
            "gap_mm": model.gap_mm,
            "source": model.fit_info.get("source"),
            "fingerprint": fingerprint,
            "residual_map": model.residual_map is not None,
            "symmetry": sym.to_dict(),
        },
        "noise_v": dict(zip(lay.channels, map(float, model.noise_v), strict=True)),
        "layout": lay.to_dict(),
        "absolute": absolute,
    }
    stats = {
        "samples": n,
        "valid": n_valid,
        "elapsed_s": elapsed,
        "samples_per_s": n / elapsed if elapsed > 0 else None,
        "events": ev,
        "rejected": dict(zip(lay.channels, map(int, rejected), strict=True)),
        "stuck_excluded": dict(zip(lay.channels, map(int, screen.excluded), strict=True)),
        "warnings": warnings,
        "time_gaps": gaps.to_dict(),
    }
    if pieces is not None:
        stats["pieces"] = pieces.to_dict()
    if motion is not None:
        stats["accel_p99_mm_s2"] = motion.p99
    return info, stats


class _MotionCheck:
    """The estimated motion's acceleration against the filters' process noise.

    A constant-velocity filter told a fraction of the stage's acceleration lags on hard
    moves, by about a dt^2 / 2 a step, and its gates, wide where the model is loose, can
    pass such lagging fixes.  That matters where the lag exceeds the filter's own position
    deviation (at 100 Hz and 2.7 g: 1.3 mm; at 10 kHz the same move lags 0.1 um).  The
    acceleration comes from second differences of the valid output over 20 ms (at 10 kHz
    the positions' noise would swamp one sample's): its 99th percentile, batch by batch,
    the largest kept, with that batch's interval and median deviation.
    """

    BASE_S = 0.02
    STRIDE_DIV = 8  # second differences centred every BASE_S / 8 (every sample below 400 Hz)
    DT_ROWS = 4096  # the interval: the median over a batch's first rows
    RATIO = 3.0  # warn above this many accel_std

    def __init__(self):
        self.p99 = 0.0
        self.dt = 0.0
        self.std = np.inf

    def add(self, cols):
        t, valid = cols["t_s"], cols["valid"]
        if len(t) < 3:
            return
        dt = float(np.median(np.diff(t[: self.DT_ROWS])))
        h = max(1, int(round(self.BASE_S / dt))) if dt > 0.0 else 0
        if not h or len(t) < 2 * h + 1:
            return
        # centres every h / 8 samples (a 20 ms second difference barely changes between
        # them): at 10 kHz, over every row, this check cost 8.4-8.8 M instructions per 20k
        # rows, 4-7 % of an ekf call (callgrind)
        n, k = len(t), max(1, h // self.STRIDE_DIV)
        c, lo, hi = slice(h, n - h, k), slice(0, n - 2 * h, k), slice(2 * h, n, k)
        tau = t[c] - t[lo]
        ok = valid[lo] & valid[c] & valid[hi] & (np.abs((t[hi] - t[c]) - tau) < 0.1 * tau) & (tau > 0.0)
        if not ok.any():
            return
        d2 = [cols[q][hi] - 2.0 * cols[q][c] + cols[q][lo] for q in ("x_mm", "y_mm")]
        acc2 = (d2[0] * d2[0] + d2[1] * d2[1])[ok] / tau[ok] ** 4  # squared: no hypot per sample
        p99 = float(np.sqrt(np.percentile(acc2, 99)))
        if p99 > self.p99:
            self.p99, self.dt = p99, dt
            sx, sy = cols["std_x_mm"][c][ok], cols["std_y_mm"][c][ok]  # at the centres
            self.std = float(np.sqrt(np.median(sx * sx + sy * sy)))

    def warnings(self, accel_std):
        lag = 0.5 * self.p99 * self.dt**2
        if not (self.p99 > self.RATIO * accel_std and lag > self.std):
            return []
        return [
            f"the estimated motion accelerates at up to {self.p99:.3g} mm/s^2 (99th percentile), "
            f"over {self.RATIO:g}x --accel-std {accel_std:g}: the filter lags by up to "
            f"{lag:.2g} mm a sample (its deviation: {self.std:.2g} mm) and may pass fixes off "
            f"by more than the noise; try --accel-std {self.p99 / 2.5:.2g}"
        ]


class _GapCount:
    """Gaps in a log's time base, batch by batch: rows missing, against the typical interval."""

    def __init__(self):
        self.last = None
        self.interval = None
        self.count = 0
        self.largest = 0.0
        self.at = None

    def add(self, t):
        if not len(t):
            return
        d = np.diff(t) if self.last is None else np.diff(np.concatenate([[self.last], t]))
        if self.interval is None and d.size:
            self.interval = float(np.median(d))
        if self.interval and d.size:
            big = d > 2.0 * self.interval
            self.count += int(big.sum())
            j = int(np.argmax(d))
            if d[j] > self.largest:
                self.largest = float(d[j])
                self.at = float(t[j] if self.last is None else np.concatenate([[self.last], t])[j])
        self.last = float(t[-1])

    def to_dict(self):
        return {"interval_s": self.interval, "gaps": self.count, "largest_s": self.largest, "at_s": self.at}

    def warnings(self):
        if not self.count:
            return []
        return [
            f"the log's time base has {self.count} gaps over 2 sample intervals (largest "
            f"{self.largest:.4g} s after t = {self.at:.6g} s): predicted across, re-acquired "
            "with continuity"
        ]


def _log_gap(log, model, gap_mm):
    """The gap to evaluate the model at: as given, else a log's constant z_mm column."""
    if gap_mm is not None or "z_mm" not in log.reference or not len(log):
        return gap_mm
    z = log.reference["z_mm"]
    if (
        np.all(z == z[0])
        and np.isfinite(z[0])
        and abs(z[0] - model.gap_mm) > 1e-9
        and model.residual_map is None
    ):
        return float(z[0])
    return None


def estimate_log(
    log, model, solver="nls", settings=None, *, noise_v=None, gap_mm=None, batch_rows=BATCH_ROWS, jobs=1
):
    """Estimate the trajectory of an in-memory :class:`Log`; return a :class:`Trajectory`.

    Parameters
    ----------
    log : Log
    model : FieldModel or path to a model JSON
    solver : ``nls``, ``glsdc``, ``ekf`` or ``ukf``
    settings : SolverSettings
    noise_v : reading noise per channel (V rms), default the model's fit residual
    gap_mm : air gap to evaluate the model at (default: the gap it was fitted at)
    jobs : threads (pieces of each batch solved at once and stitched at the seams, see
        :mod:`magpipe.parallel`); 1 solves in order
    """
    model = load_model(model)
    model.check_fits(log.layout)
    gap_mm = _log_gap(log, model, gap_mm)
    parts = []
    info, stats = _run(
        log_batches(log, batch_rows),
        model,
        solver,
        settings,
        noise_v,
        gap_mm,
        parts.append,
        None,
        len(log),
        jobs=jobs,
    )
    if len(parts) == 1:
        cols = parts[0]
    else:
        cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    return Trajectory(cols, {"format": TRAJ_FORMAT, **info, "stats": stats})


def estimate(
    log_path,
    model_path,
    output,
    solver="nls",
    settings=None,
    *,
    noise_v=None,
    gap_mm=None,
    caltable=None,
    caltable_outside=None,
    force=False,
    progress=None,
    batch_rows=BATCH_ROWS,
    jobs=1,
):
    """Estimate the trajectory of a log file and write it to ``output`` (Parquet, atomic).

    ``caltable`` (path) applies a calibration table to the estimate (see
    :func:`magpipe.calibrate.apply_cal`), with its outside policy unless
    ``caltable_outside`` (``invalid`` or ``clamp``) is given; ``force`` applies a table
    built for another model or layout.  ``progress(n_done, n_total)`` is called per batch.
    ``jobs`` threads solve each batch in pieces (``auto``: all cores on logs of
    :data:`AUTO_JOBS_ROWS` rows or more).  Returns an :class:`EstimateResult`.
    """
    import pyarrow.parquet as pq

    from .atomic import check_not_input
    from .io.prefetch import WriteBehind, read_ahead
    from .io.table import TableWriter

    check_not_input(output, [log_path, model_path, caltable])
    model = load_model(model_path)
    batches = iter_log(log_path, batch_rows)
    first = next(batches, None)
    if first is None:
        raise InputError("the log has no samples", path=log_path)
    model.check_fits(first.layout, log_path, model_path)
    gap_mm = _log_gap(first, model, gap_mm)
    total = pq.ParquetFile(str(log_path)).metadata.num_rows
    if jobs == "auto":
        jobs = (os.cpu_count() or 1) if total >= AUTO_JOBS_ROWS else 1
    cal = None
    if caltable is not None:
        from .caltable import load_caltable

        cal = load_caltable(caltable, outside=caltable_outside, force=force)
        cal.check_compatible(model, caltable)

    def all_batches():
        yield first
        yield from batches

    writer = TableWriter(output, {"format": TRAJ_FORMAT, "log": str(log_path), "model_path": str(model_path)})
    with writer:
        # the next batch read and the last one written on threads while this one solves
        with WriteBehind(writer.write) as sink:
            info, stats = _run(
                read_ahead(all_batches()),
                model,
                solver,
                settings,
                noise_v,
                gap_mm,
                sink,
                progress,
                total,
                cal,
                jobs,
            )
        writer.footer = {**info, "stats": stats, "caltable": None if cal is None else cal.describe(caltable)}
    result = EstimateResult(
        str(output),
        solver,
        stats["samples"],
        stats["valid"],
        stats["elapsed_s"],
        stats["events"],
        stats["rejected"],
        stats["warnings"],
        [] if model.lattice().is_pitch else [model.lattice().describe()],
    )
    if info["absolute"]:
        result.notes.insert(0, info["absolute"]["note"])
    return result
