"""report: how good an estimated run is, for a person, for Foxglove and for CI.

With a reference log, the accuracy of each trajectory: per-axis error statistics, the
resolution at standstill, period slips, the Cramer-Rao bound over the run and the
efficiency RMSE / bound.  Without one, what a run says of itself: residuals, the noise
it assumed, covariance-based precision and NIS consistency.

A run estimated with field maps (a field-calibrated model) whose valid samples include some
flagged outside the maps (``F_OUTSIDE_MAP``: the plain Fourier model was used there) also gets
the accuracy over the valid samples inside the maps (``accuracy["inside_maps"]``).

Conventions: error = estimate - reference; x, y in um, theta in urad (wrapped to
(-pi, pi]).  Accuracy statistics use the valid samples only; the valid share says how
many those are.  Outputs: a Parquet of per-sample errors whose metadata holds the
metrics (``schemas/report.schema.json``), a summary JSON (``schemas/summary.schema.json``),
an MCAP (:mod:`magpipe.report_mcap`) and PNG plots (:mod:`magpipe.plots`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import GateFailed, InputError
from .flags import F_OUTSIDE_MAP

__all__ = [
    "report",
    "ReportResult",
    "RunData",
    "format_table",
    "match_times",
    "standstill_segments",
    "REPORT_FORMAT",
    "SUMMARY_FORMAT",
    "GATE_METRICS",
]

REPORT_FORMAT = "magpipe.report/1"
SUMMARY_FORMAT = "magpipe.summary/1"
GATE_METRICS = ("max", "rmse", "p95", "p99")
NO_REFERENCE = "accuracy needs a reference (--reference LOG.parquet)"
KALMAN_SOLVERS = ("ekf", "ukf")  # their NIS is an innovation statistic: E = channels
TRAJ_READ = (
    "t_s",
    "x_mm",
    "y_mm",
    "theta_rad",
    "residual_rms_v",
    "iterations",
    "std_x_mm",
    "std_y_mm",
    "std_theta_rad",
    "valid",
    "nis",
)
OPTIONAL_READ = ("flags",)  # bitmask of magpipe.flags F_*; absent in older files read as 0
INSIDE_MAPS = "valid samples with every sensor inside its field map (flag 8 clear)"
_SCALE = {"x": 1e3, "y": 1e3, "theta": 1e6}  # mm -> um, rad -> urad
_UNIT = {"x": "um", "y": "um", "theta": "urad"}
_LEVER_MM = 100.0  # turns an angular rate into a speed for the standstill test


@dataclass
class RunData:
    """One trajectory of the report: its columns, metadata and (with a reference) errors.

    ``ref_idx`` (N,) indexes the reference log's samples at the trajectory's t_s;
    ``err`` maps ``x``, ``y``, ``theta`` to (N,) errors in um / urad.
    """

    index: int
    path: str
    label: str
    meta: dict
    cols: dict
    ref_idx: np.ndarray | None = None
    err: dict | None = None

    @property
    def dof(self):
        return int(self.meta.get("settings", {}).get("dof", 2))

    @property
    def solver(self):
        return str(self.meta.get("solver", "?"))


@dataclass
class ReportResult:
    """What a report found: the summary document (also SUMMARY.json) and what it wrote."""

    summary: dict
    runs: list
    outputs: dict = field(default_factory=dict)

    @property
    def notes(self):
        return self.summary["notes"]

    @property
    def gate(self):
        return self.summary["gate"]

    def table(self):
        """The metrics as a plain-text table, one column per run."""
        return format_table(self.summary)


# -- matching and metrics ------------------------------------------------------------------


def match_times(t_s, ref_t_s, path="<trajectory>", ref_path="<reference>"):
    """Index (N,) of the reference sample at each trajectory time; InputError if one has none.

    Times match within 1 ns (plus 1e-12 relative), i.e. the trajectory was estimated from
    this log or from a part of it.
    """
    t = np.asarray(t_s, float)
    r = np.asarray(ref_t_s, float)
    if len(r) == 0:
        raise InputError("the reference log has no samples", path=ref_path)
    if len(t) == len(r) and np.array_equal(t, r):
        return np.arange(len(t))
    right = np.clip(np.searchsorted(r, t), 0, len(r) - 1)
    left = np.maximum(right - 1, 0)
    j = np.where(np.abs(r[left] - t) <= np.abs(r[right] - t), left, right)
    tol = 1e-9 + 1e-12 * np.abs(t)
    bad = np.flatnonzero(~(np.abs(r[j] - t) <= tol))
    if bad.size:
        i = bad[0]
        raise InputError(
            f"{bad.size} of {len(t)} trajectory samples have no reference sample at the same "
            f"t_s (first at t_s={t[i]!r}; nearest reference t_s={r[j[i]]!r}); the reference "
            f"log spans {r[0]!r}..{r[-1]!r} s: was the trajectory estimated from {ref_path}?",
            path=path,
        )
    return j


def standstill_segments(t_s, x_mm, y_mm, theta_rad=None, speed_mm_s=0.2, min_samples=50):
    """Segments ``(start, stop)`` (sample index slices) where the reference rests.

    A segment is a run of consecutive samples between which the speed (translation,
    and rotation times a 100 mm lever) stays below ``speed_mm_s``, at least
    ``min_samples`` samples long.
    """
    t = np.asarray(t_s, float)
    if len(t) < 2:
        return []
    dt = np.diff(t)
    v = np.hypot(np.diff(x_mm), np.diff(y_mm)) / dt
    if theta_rad is not None:
        v = np.maximum(v, np.abs(np.diff(theta_rad)) * _LEVER_MM / dt)
    still = np.concatenate([[False], v < speed_mm_s, [False]])
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    segs = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):  # intervals a..b-1 -> samples a..b
        if b - a + 1 >= min_samples:
            segs.append((int(a), int(b + 1)))
    return segs


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _stats(e):
    """RMSE, mean, max |e|, p95 and p99 of |e| of a 1-D error array (finite values)."""
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {k: None for k in ("rmse", "mean", "max", "p95", "p99")}
    a = np.abs(e)
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "max": float(a.max()),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
    }


def _pooled_std(e, valid, segs):
    """Pooled std within segments (each segment's own mean removed), valid samples only."""
    ss, dof = 0.0, 0
    for a, b in segs:
        s = e[a:b][valid[a:b] & np.isfinite(e[a:b])]
        if s.size >= 2:
            ss += float(np.sum((s - s.mean()) ** 2))
            dof += s.size - 1
    return math.sqrt(ss / dof) if dof else None


def _slip_events(mask):
    """Count the runs of True in a 1-D bool array."""
    return int(np.count_nonzero(np.diff(np.concatenate([[0], mask.astype(np.int8)])) == 1))


def _crlb_rms(model, x, y, th, dof, channels_ok, subsets=(), chunk=100_000):
    """RMS over samples of the Cramer-Rao std (x, y mm, theta rad), over all and over subsets.

    Parameters
    ----------
    model, dof, channels_ok : as :func:`magpipe.crlb.crlb_std`
    x, y, th : (N,) poses (mm, rad)
    subsets : (N,) bool masks to aggregate over as well
    chunk : samples per bound evaluation (bounds the memory)

    Returns
    -------
    list of (dof,) arrays : over all samples, then one per subset (NaN where empty)
    """
    from .crlb import crlb_std

    masks = [np.ones(len(x), bool), *subsets]
    ss = np.zeros((len(masks), dof))
    for i in range(0, len(x), chunk):
        sl = slice(i, i + chunk)
        std = crlb_std(
            model, x[sl], y[sl], th[sl], dof, channels_ok=None if channels_ok is None else channels_ok[sl]
        )
        for k, m in enumerate(masks):
            ss[k] += np.sum(std[m[sl]] ** 2, axis=0)
    counts = [int(m.sum()) for m in masks]
    return [np.sqrt(s / n) if n else np.full(dof, np.nan) for s, n in zip(ss, counts, strict=True)]


def _axis_metrics(ax, e, sel, segs, bound):
    """Error statistics of one axis over the samples ``sel``, with their bound and efficiency.

    Parameters
    ----------
    ax : ``x``, ``y`` or ``theta``
    e : (N,) errors in um / urad
    sel : (N,) bool, the samples the statistics cover
    segs : standstill segments ``(start, stop)`` for the resolution
    bound : RMS Cramer-Rao std over ``sel`` in mm / rad, or None without a model

    Returns
    -------
    dict : unit, rmse, mean, max, p95, p99, resolution, crlb_rms, efficiency
    """
    m = {"unit": _UNIT[ax], **_stats(e[sel]), "resolution": _pooled_std(e, sel, segs)}
    b = None if bound is None else float(bound * _SCALE[ax])
    m["crlb_rms"] = b
    m["efficiency"] = m["rmse"] / b if b and m["rmse"] is not None and math.isfinite(b) else None
    return m


def _inside_maps(err, valid, inside, axes, segs, bound):
    """The accuracy over the valid samples inside the field maps: ``accuracy["inside_maps"]``.

    Parameters
    ----------
    err : dict of (N,) errors per axis
    valid, inside : (N,) bool; ``inside`` is a subset of ``valid``
    axes : the axes of the run
    segs : standstill segments for the resolution
    bound : (dof,) RMS Cramer-Rao std over ``inside`` (mm, rad), or None without a model

    Returns
    -------
    dict : subset (what it is), samples, share (of the valid samples) and one block per axis
    """
    n_valid = int(valid.sum())
    doc = {
        "subset": INSIDE_MAPS,
        "samples": int(inside.sum()),
        "share": int(inside.sum()) / n_valid,
    }
    for k, ax in enumerate(axes):
        doc[ax] = _axis_metrics(ax, err[ax], inside, segs, None if bound is None else bound[k])
    return doc


def _accuracy(run, ref, ref_path, model, pitch_mm, speed_mm_s, min_samples):
    c, idx = run.cols, run.ref_idx
    rx, ry = ref["x_mm"][idx], ref["y_mm"][idx]
    rth = ref["theta_rad"][idx] if "theta_rad" in ref else np.zeros(len(idx))
    err = {
        "x": (c["x_mm"] - rx) * 1e3,
        "y": (c["y_mm"] - ry) * 1e3,
        "theta": _wrap(c["theta_rad"] - rth) * 1e6,
    }
    run.err = err
    valid = c["valid"]
    segs = standstill_segments(ref["t_s"][idx], rx, ry, rth, speed_mm_s, min_samples)
    axes = ("x", "y", "theta") if run.dof == 3 else ("x", "y")
    outside = valid & ((c["flags"] & F_OUTSIDE_MAP) != 0)
    inside = valid & ~outside if outside.any() else None  # the subset exists where a sample is outside
    bound = bound_in = None
    if model is not None and valid.any():
        ok = ref.get("channels_ok")
        bound, *rest = _crlb_rms(
            model,
            rx[valid],
            ry[valid],
            rth[valid],
            run.dof,
            None if ok is None else ok[idx][valid],
            subsets=() if inside is None else (inside[valid],),
        )
        bound_in = rest[0] if rest else None
    acc = {
        "reference": str(ref_path),
        "matched_samples": int(len(idx)),
        "standstill": {
            "segments": len(segs),
            "samples": int(sum(b - a for a, b in segs)),
            "speed_below_mm_s": speed_mm_s,
            "min_samples": min_samples,
        },
        "slips": None,
    }
    any_slip = np.zeros(len(idx), bool)
    for k, ax in enumerate(axes):
        e = err[ax]
        m = _axis_metrics(ax, e, valid, segs, None if bound is None else bound[k])
        if ax != "theta":
            slip = valid & (np.abs(e) > pitch_mm / 2 * 1e3)
            any_slip |= slip
            m["slip_samples"] = int(slip.sum())
            m["slip_events"] = _slip_events(slip[valid])
        acc[ax] = m
    acc["slips"] = {
        "samples": int(any_slip.sum()),
        "events": _slip_events(any_slip[valid]),
        "half_pitch_mm": pitch_mm / 2,
    }
    if inside is not None:
        acc["inside_maps"] = _inside_maps(err, valid, inside, axes, segs, bound_in)
    return acc


def _consistency(run):
    c, meta = run.cols, run.meta
    valid = c["valid"]
    layout = meta.get("layout") or {}
    n_ch = sum(len(s.get("axes", [])) for s in layout.get("sensors", [])) or None
    res = c["residual_rms_v"][np.isfinite(c["residual_rms_v"])]
    it = c["iterations"]
    prec = {}
    for ax, col in (("x", "std_x_mm"), ("y", "std_y_mm"), ("theta", "std_theta_rad")):
        if ax == "theta" and run.dof != 3:
            continue
        s = c[col][valid & np.isfinite(c[col])]
        prec[ax] = {
            "unit": _UNIT[ax],
            "std_rms": float(np.sqrt(np.mean(s**2)) * _SCALE[ax]) if s.size else None,
        }
    nis = c["nis"][valid & np.isfinite(c["nis"])]
    kalman = run.solver in KALMAN_SOLVERS
    expected = None if n_ch is None else (n_ch if kalman else n_ch - run.dof)
    nis_mean = float(nis.mean()) if nis.size else None
    stats = meta.get("stats") or {}
    thr = None
    if stats.get("elapsed_s") is not None:
        thr = {
            "samples": stats.get("samples"),
            "elapsed_s": stats.get("elapsed_s"),
            "samples_per_s": stats.get("samples_per_s"),
        }
    return {
        "residual_rms_v": {
            "mean": float(res.mean()) if res.size else None,
            "p95": float(np.percentile(res, 95)) if res.size else None,
        },
        "iterations": {
            "mean": float(it.mean()) if it.size else None,
            "max": int(it.max()) if it.size else None,
        },
        "noise_v": meta.get("noise_v") or {},
        "precision": prec,
        "nis": {
            "mean": nis_mean,
            "expected": expected,
            "channels": n_ch,
            "statistic": "innovation (channels)" if kalman else "residual (channels - dof)",
            "ratio": nis_mean / expected if nis_mean is not None and expected else None,
        },
        "throughput": thr,
        "events": stats.get("events") or {},
        "rejected": stats.get("rejected") or {},
    }


# -- loading ---------------------------------------------------------------------------------


def _load_run(path, index):
    from .io.table import iter_batches, open_table
    from .io.trajectory import TRAJ_FORMAT

    pf, meta = open_table(path, TRAJ_FORMAT)
    names = set(pf.schema_arrow.names)
    read = TRAJ_READ + tuple(c for c in OPTIONAL_READ if c in names)
    parts = list(iter_batches(pf, read, path))
    if not parts or not sum(len(p["t_s"]) for p in parts):
        raise InputError("the trajectory has no samples", path=path)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in read}
    cols["valid"] = cols["valid"].astype(bool)
    if "flags" not in cols:
        cols["flags"] = np.zeros(len(cols["t_s"]), np.int64)
    cols["flags"] = np.nan_to_num(cols["flags"], nan=0.0).astype(np.int64)  # nulls (read as NaN): none set
    return RunData(index, str(path), Path(str(path)).stem, meta, cols)


def _load_reference(path):
    from .io.log import read_log

    lg = read_log(path)
    if not lg.has_reference:
        raise InputError(
            "the log has no reference columns x_mm, y_mm; a report's accuracy "
            "needs a log with the true positions",
            path=path,
        )
    ref = {"t_s": lg.t_s, **lg.reference}
    ref["channels_ok"] = np.isfinite(lg.readings_v)
    return lg, ref


def _same_file(logged, reference, traj_path):
    """Whether the log a trajectory names is the reference (unknown counts as the same)."""
    if not logged:
        return True
    cands = [Path(logged)] if Path(logged).is_absolute() else [Path(logged), Path(traj_path).parent / logged]
    for c in cands:
        if c.is_file():
            try:
                return c.samefile(reference)
            except OSError:
                return False
    return Path(logged).name == Path(reference).name


def _find_model(run, model_path):
    """The model for the bound (``model_path``, else the trajectory's), or None and why not."""
    from .field.model import load_model

    if model_path is None:
        p = run.meta.get("model_path")
        if not p:
            return None, (f"{run.label}: no Cramer-Rao bound: the trajectory names no model (give --model)")
        cands = [Path(p)] if Path(p).is_absolute() else [Path(p), Path(run.path).parent / p]
        found = next((c for c in cands if c.is_file()), None)
        if found is None:
            return None, f"{run.label}: no Cramer-Rao bound: model {p} not found (give --model)"
        model_path = found
    model = load_model(model_path)
    return model, None


def _bound_model(model, run, model_path):
    """The model as the estimate used it: its gap and assumed noise; checked against the layout."""
    from .layout import Layout

    if run.meta.get("layout"):
        model.check_fits(Layout.from_dict(run.meta["layout"]), run.path, str(model_path))
    used = run.meta.get("model") or {}
    # the same preparation as estimate's: its gap, then its noise (the fingerprint covers both)
    if used.get("gap_mm") is not None:
        model = model.with_gap(float(used["gap_mm"]))
    noise = run.meta.get("noise_v")
    if isinstance(noise, dict) and all(ch in noise for ch in model.channels):
        model = model.with_noise([noise[ch] for ch in model.channels])
    fp = used.get("fingerprint")
    note = None
    if fp and fp != model.fingerprint():
        note = (
            f"{run.label}: the model for the Cramer-Rao bound ({model_path}) is not the one the estimate used"
        )
    return model, note


# -- the entry point -------------------------------------------------------------------------


def check_gate(metric, fail_above_um):
    """Raise InputError where the gate's statistic or threshold cannot be right."""
    if metric not in GATE_METRICS:
        raise InputError(f"--metric must be one of {', '.join(GATE_METRICS)}; got {metric!r}")
    if fail_above_um is not None and not (math.isfinite(fail_above_um) and fail_above_um > 0):
        raise InputError(f"--fail-above-um must be a positive number; got {fail_above_um}")


def report(
    trajectories,
    output,
    *,
    reference=None,
    model=None,
    json_path=None,
    mcap=None,
    plots=None,
    caltable=None,
    fail_above_um=None,
    metric="max",
    mcap_max_rate_hz=200.0,
    standstill_speed_mm_s=0.2,
    standstill_min_samples=50,
    noise_mv=None,
):
    """Report on one or more trajectories; write the outputs; return a :class:`ReportResult`.

    Parameters
    ----------
    trajectories : path or sequence of paths of ``magpipe.trajectory/1`` files
    output : REPORT.parquet to write (per-sample errors; the metrics in its metadata)
    reference : log with reference columns, matched to each trajectory by t_s
    model : model JSON for the Cramer-Rao bound (default: each trajectory's ``model_path``)
    json_path : SUMMARY.json to write (``-`` for stdout)
    mcap : REPORT.mcap to write (``-`` for stdout), decimated to ``mcap_max_rate_hz``
    plots : folder for PNG plots (created if missing)
    caltable : calibration table Parquet to show in the MCAP as a foxglove.Grid (skipped,
        with a note, when the file does not exist)
    fail_above_um : gate: raise :class:`GateFailed` (after writing every output) when
        ``metric`` of x or y exceeds this on any run
    metric : ``max``, ``rmse``, ``p95`` or ``p99`` for the gate
    standstill_speed_mm_s, standstill_min_samples : what counts as standstill
    noise_mv : the sensors' own reading noise (mV, one for all channels) for the Cramer-Rao
        bound; default the noise the estimate assumed, which for a model with residual error
        (a calibrated one: its held-out residual) is above the sensors' and so loosens the bound
    """
    paths = [trajectories] if isinstance(trajectories, (str, Path)) else list(trajectories)
    if not paths:
        raise InputError("give at least one trajectory")
    if noise_mv is not None and not (math.isfinite(noise_mv) and noise_mv > 0):
        raise InputError(f"--noise-mv must be a positive number; got {noise_mv}")
    check_gate(metric, fail_above_um)
    if fail_above_um is not None:
        if reference is None:
            raise InputError(
                "--fail-above-um gates the accuracy, which needs a reference (--reference LOG.parquet)"
            )
    if mcap_max_rate_hz is not None and not mcap_max_rate_hz > 0:
        raise InputError(f"the MCAP rate limit must be positive; got {mcap_max_rate_hz} Hz")
    outs = [o for o in (output, json_path, mcap) if o is not None and str(o) != "-"]
    if len({str(Path(o).resolve()) for o in outs}) < len(outs):
        raise InputError("the outputs must be different files")
    if json_path is not None and mcap is not None and str(json_path) == str(mcap) == "-":
        raise InputError("only one of --json and --mcap can go to stdout")
    from .atomic import check_not_input

    inputs = [*paths, reference, model, caltable]
    for o in outs:
        check_not_input(o, inputs)

    runs = [_load_run(p, i) for i, p in enumerate(paths)]
    seen = {}
    for r in runs:
        seen[r.label] = seen.get(r.label, 0) + 1
    for r in runs:
        if seen[r.label] > 1:
            r.label = f"{r.index}:{r.label}"

    notes = []
    log = ref = None
    if reference is not None:
        log, ref = _load_reference(reference)
        for r in runs:
            r.ref_idx = match_times(r.cols["t_s"], ref["t_s"], r.path, reference)
            if not _same_file(r.meta.get("log"), reference, r.path):
                notes.append(
                    f"{r.label} was estimated from {r.meta.get('log')}, not from the "
                    f"reference {reference}: matched by t_s only"
                )
    else:
        notes.append(NO_REFERENCE)

    run_docs = []
    for r in runs:
        doc = {
            "run": r.index,
            "label": r.label,
            "trajectory": r.path,
            "solver": r.solver,
            "dof": r.dof,
            "samples": int(len(r.cols["t_s"])),
            "valid_share": float(np.mean(r.cols["valid"])),
            "accuracy": None,
        }
        if ref is not None:
            bmodel, bnote = _find_model(r, model)
            if bnote:
                notes.append(bnote)
            if bmodel is not None:
                bmodel, bnote = _bound_model(bmodel, r, model or r.meta.get("model_path"))
                if bnote:
                    notes.append(bnote)
                if noise_mv is not None:
                    bmodel = bmodel.with_noise(np.full(len(bmodel.channels), 1e-3 * noise_mv))
            pitch = float((r.meta.get("layout") or log.layout.to_dict())["pitch_mm"])
            doc["accuracy"] = _accuracy(
                r, ref, reference, bmodel, pitch, standstill_speed_mm_s, standstill_min_samples
            )
            doc["accuracy"]["crlb_noise"] = (
                None
                if bmodel is None
                else "the estimate's assumed noise (noise_v)"
                if noise_mv is None
                else f"{noise_mv:g} mV per channel (--noise-mv)"
            )
            st = doc["accuracy"]["standstill"]
            notes.append(
                f"{r.label}: {st['segments']} standstill segment"
                f"{'' if st['segments'] == 1 else 's'} found "
                f"({st['samples']} samples) for the resolution"
            )
        doc.update(_consistency(r))
        run_docs.append(doc)

    gate = None
    if fail_above_um is not None:
        failures = []
        for d in run_docs:
            for ax in ("x", "y"):
                v = d["accuracy"][ax][metric]
                if v is None or not v <= fail_above_um:
                    failures.append({"run": d["run"], "label": d["label"], "axis": ax, "value_um": v})
        gate = {
            "metric": metric,
            "threshold_um": float(fail_above_um),
            "passed": not failures,
            "failures": failures,
        }

    result = ReportResult({}, runs)
    if mcap is not None:
        from .report_mcap import write_report_mcap

        cal = caltable
        if cal is not None and not Path(cal).is_file():
            notes.append(f"calibration table {cal} not found: no grid in the MCAP")
            cal = None
        info = write_report_mcap(mcap, runs, log, caltable=cal, max_rate_hz=mcap_max_rate_hz)
        result.outputs["mcap"] = str(mcap)
        if info["decimated"]:
            notes.append(f"MCAP decimated to at most {mcap_max_rate_hz:g} Hz (every sample is in {output})")
    if plots is not None:
        from .plots import write_plots

        result.outputs["plots"] = write_plots(plots, runs, log)
    result.summary = _clean(
        {
            "format": SUMMARY_FORMAT,
            "reference": None if reference is None else str(reference),
            "has_reference": reference is not None,
            "notes": notes,
            "gate": gate,
            "runs": run_docs,
        }
    )
    _write_parquet(output, runs, result.summary)
    result.outputs["report"] = str(output)
    if json_path is not None:
        _write_json(json_path, result.summary)
        result.outputs["json"] = str(json_path)
    if gate is not None and not gate["passed"]:
        worst = max(gate["failures"], key=lambda f: -1 if f["value_um"] is None else f["value_um"])
        val = "none (no valid sample)" if worst["value_um"] is None else f"{worst['value_um']:.4g} um"
        exc = GateFailed(
            f"gate failed: {metric} error of {worst['axis']} is {val} on "
            f"{worst['label']}, above {fail_above_um:g} um "
            f"({len(gate['failures'])} axis/run failing)"
        )
        exc.result = result
        raise exc
    return result


# -- writing ---------------------------------------------------------------------------------


def _clean(obj):
    """JSON-safe copy: numpy scalars to Python, NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def _unit(path):
    """Unit of a summary number by its key path, e.g. ("accuracy", "x", "rmse") -> um."""
    head, last = path[0], path[-1]
    if head == "accuracy" and len(path) > 2 and path[1] == "inside_maps":
        path = (head, *path[2:])  # the subset's numbers have the units of the full run's
    if head == "accuracy":
        if len(path) == 3 and path[1] in _UNIT:
            return "1" if last in ("slip_samples", "slip_events", "efficiency") else _UNIT[path[1]]
        return {"half_pitch_mm": "mm", "speed_below_mm_s": "mm/s"}.get(last, "1")
    if head == "precision":
        return _UNIT[path[1]]
    if head in ("residual_rms_v", "noise_v"):
        return "V"
    if head == "throughput":
        return {"elapsed_s": "s", "samples_per_s": "1/s"}.get(last, "1")
    return "1"


def metrics_rows(summary):
    """The summary as a long table: rows ``{run, label, metric, unit, value}`` of every number."""
    rows = []

    def walk(d, path, run):
        for k, v in d.items():
            if k in ("unit", "run", "label", "trajectory", "solver", "reference", "statistic", "crlb_noise"):
                continue
            p = (*path, k)
            if v is None and k in ("accuracy", "throughput"):
                continue
            if isinstance(v, dict):
                walk(v, p, run)
            elif isinstance(v, (int, float)) and not isinstance(v, bool) or v is None:
                rows.append(
                    {
                        "run": run["run"],
                        "label": run["label"],
                        "metric": ".".join(p),
                        "unit": _unit(p),
                        "value": v,
                    }
                )

    for run in summary["runs"]:
        walk(run, (), run)
    return rows


def _write_parquet(path, runs, summary):
    from .io.table import TableWriter

    meta = {
        "format": REPORT_FORMAT,
        "reference": summary["reference"],
        "trajectories": [r.path for r in runs],
        "summary": summary,
        "metrics": metrics_rows(summary),
    }
    with TableWriter(path, meta) as w:
        for r in runs:
            n = len(r.cols["t_s"])
            nan = np.full(n, np.nan)
            e = r.err or {}
            w.write(
                {
                    "t_s": r.cols["t_s"],
                    "run": np.full(n, r.index, np.int64),
                    "x_mm": r.cols["x_mm"],
                    "y_mm": r.cols["y_mm"],
                    "err_x_um": e.get("x", nan),
                    "err_y_um": e.get("y", nan),
                    "err_theta_urad": e.get("theta", nan),
                    "valid": r.cols["valid"],
                    "residual_rms_v": r.cols["residual_rms_v"],
                    "nis": r.cols["nis"],
                }
            )


def _write_json(path, summary):
    import sys

    from .atomic import atomic_path

    text = json.dumps(summary, indent=1) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# -- the table -------------------------------------------------------------------------------


def _num(v, unit=""):
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{v:,d}"
    a = abs(v)
    s = (
        f"{v:,.0f}"
        if a >= 1e4
        else f"{v:.1f}"
        if a >= 100
        else f"{v:.2f}"
        if a >= 1
        else f"{v:.3f}"
        if a >= 0.01
        else f"{v:.3g}"
    )
    return s + unit


def _get(d, *keys):
    for k in keys:
        if d is None:
            return None
        d = d.get(k)
    return d


_AXIS_ROWS = (
    ("rmse", "RMSE"),
    ("mean", "mean"),
    ("max", "max |e|"),
    ("p95", "p95 |e|"),
    ("p99", "p99 |e|"),
    ("resolution", "resolution"),
    ("crlb_rms", "CRLB rms"),
)


def _axis_rows(blocks, axes):
    """Table rows of per-axis accuracy statistics.

    Parameters
    ----------
    blocks : per run, a dict holding one block per axis (``accuracy`` or its
        ``inside_maps``), or None where the run has none
    axes : the axes to show

    Returns
    -------
    list of (name, cells)
    """
    rows = []
    for ax in axes:
        u = _UNIT[ax]
        for key, name in _AXIS_ROWS:
            rows.append((f"  {ax} {name} [{u}]", [_num(_get(b, ax, key)) for b in blocks]))
        rows.append((f"  {ax} RMSE / CRLB", [_num(_get(b, ax, "efficiency")) for b in blocks]))
    return rows


def _inside_rows(runs, axes):
    """Table rows of the accuracy inside the field maps; none when no run has samples outside."""
    blocks = [_get(r, "accuracy", "inside_maps") for r in runs]
    if all(b is None for b in blocks):
        return []
    share = [None if b is None else f"{100 * b['share']:.2f} %" for b in blocks]
    return [
        (f"accuracy inside the field maps: {INSIDE_MAPS}", None),
        ("  share of the valid samples", ["-" if s is None else s for s in share]),
        *_axis_rows(blocks, axes),
    ]


def format_table(summary):
    """The summary as a plain-text table: a row per metric, a column per run."""
    runs = summary["runs"]
    rows = [
        ("", [r["label"] for r in runs]),
        ("solver", [r["solver"] for r in runs]),
        ("samples", [_num(r["samples"]) for r in runs]),
        ("valid", [f"{100 * r['valid_share']:.2f} %" for r in runs]),
    ]
    if summary["has_reference"]:
        rows.append(("accuracy (estimate - reference)", None))
        axes = ("x", "y", "theta") if any(r["dof"] == 3 for r in runs) else ("x", "y")
        rows += _axis_rows([r["accuracy"] for r in runs], axes)
        rows.append(
            ("  standstill segments", [_num(_get(r, "accuracy", "standstill", "segments")) for r in runs])
        )
        rows.append(
            (
                "  period slips (samples/events)",
                [
                    f"{_get(r, 'accuracy', 'slips', 'samples')}/{_get(r, 'accuracy', 'slips', 'events')}"
                    for r in runs
                ],
            )
        )
        rows += _inside_rows(runs, axes)
    rows.append(("consistency", None))
    rows.append(("  residual mean [mV]", [_num(_ms(_get(r, "residual_rms_v", "mean"))) for r in runs]))
    rows.append(("  residual p95 [mV]", [_num(_ms(_get(r, "residual_rms_v", "p95"))) for r in runs]))
    rows.append(
        (
            "  iterations mean/max",
            [f"{_num(_get(r, 'iterations', 'mean'))}/{_num(_get(r, 'iterations', 'max'))}" for r in runs],
        )
    )
    for ax in ("x", "y", "theta"):
        if any(ax in r["precision"] for r in runs):
            rows.append(
                (
                    f"  {ax} precision (cov) [{_UNIT[ax]}]",
                    [_num(_get(r, "precision", ax, "std_rms")) for r in runs],
                )
            )
    rows.append(
        (
            "  NIS mean/expected",
            [f"{_num(_get(r, 'nis', 'mean'))}/{_num(_get(r, 'nis', 'expected'))}" for r in runs],
        )
    )
    rows.append(("  NIS ratio", [_num(_get(r, "nis", "ratio")) for r in runs]))
    rows.append(
        (
            "  noise mean [mV]",
            [_num(_ms(np.mean(list(r["noise_v"].values()))) if r["noise_v"] else None) for r in runs],
        )
    )
    rows.append(("  throughput [samples/s]", [_num(_get(r, "throughput", "samples_per_s")) for r in runs]))
    for group in ("events", "rejected"):
        names = sorted({k for r in runs for k, v in r[group].items() if v})
        for k in names:
            rows.append(
                (
                    f"  {group[:-1] if group == 'events' else 'rejected'} {k}",
                    [_num(r[group].get(k)) for r in runs],
                )
            )
    w0 = max(len(name) for name, cells in rows if cells is not None)  # a heading may overhang
    widths = [max(len(str(cells[i])) for _, cells in rows if cells is not None) for i in range(len(runs))]
    lines = []
    for name, cells in rows:
        if cells is None:
            lines.append(name)
            continue
        lines.append(
            name.ljust(w0) + "".join("  " + str(c).rjust(w) for c, w in zip(cells, widths, strict=True))
        )
    for note in summary["notes"]:
        lines.append(f"note: {note}")
    gate = summary["gate"]
    if gate is not None:
        lines.append(
            f"gate: {gate['metric']} of x and y <= {gate['threshold_um']:g} um: "
            + ("passed" if gate["passed"] else "FAILED")
        )
    return "\n".join(lines)


def _ms(v):
    return None if v is None else float(v) * 1e3
