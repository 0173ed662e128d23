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

This module is the entry point; the metrics are in :mod:`magpipe.report_metrics`, reading
the inputs in :mod:`magpipe.report_inputs`, the Parquet and JSON in
:mod:`magpipe.report_files` and the text table in :mod:`magpipe.report_table`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import GateFailed, InputError
from .report_files import REPORT_FORMAT, clean, write_json, write_parquet
from .report_inputs import RunData, bound_model, find_model, load_reference, load_run, same_file
from .report_metrics import accuracy, consistency, match_times, standstill_segments
from .report_table import format_table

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

SUMMARY_FORMAT = "magpipe.summary/1"
GATE_METRICS = ("max", "rmse", "p95", "p99")
NO_REFERENCE = "accuracy needs a reference (--reference LOG.parquet)"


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


def check_gate(metric, fail_above_um):
    """Raise InputError where the gate's statistic or threshold cannot be right."""
    if metric not in GATE_METRICS:
        raise InputError(f"--metric must be one of {', '.join(GATE_METRICS)}; got {metric!r}")
    if fail_above_um is not None and not (math.isfinite(fail_above_um) and fail_above_um > 0):
        raise InputError(f"--fail-above-um must be a positive number; got {fail_above_um}")


def _check_options(paths, output, reference, model, caltable, json_path, mcap, limits, rate, noise_mv):
    """Raise InputError on options that cannot be right or go together, before any work.

    ``limits``: the gate's (metric, fail_above_um); ``rate``: the MCAP's rate limit, Hz."""
    if not paths:
        raise InputError("give at least one trajectory")
    metric, fail_above_um = limits
    if noise_mv is not None and not (math.isfinite(noise_mv) and noise_mv > 0):
        raise InputError(f"--noise-mv must be a positive number; got {noise_mv}")
    check_gate(metric, fail_above_um)
    if fail_above_um is not None and reference is None:
        raise InputError(
            "--fail-above-um gates the accuracy, which needs a reference (--reference LOG.parquet)"
        )
    if rate is not None and not rate > 0:
        raise InputError(f"the MCAP rate limit must be positive; got {rate} Hz")
    outs = [o for o in (output, json_path, mcap) if o is not None and str(o) != "-"]
    if len({str(Path(o).resolve()) for o in outs}) < len(outs):
        raise InputError("the outputs must be different files")
    if json_path is not None and mcap is not None and str(json_path) == str(mcap) == "-":
        raise InputError("only one of --json and --mcap can go to stdout")
    from .atomic import check_not_input

    inputs = [*paths, reference, model, caltable]
    for o in outs:
        check_not_input(o, inputs)


def _run_doc(r, log, ref, reference, model, noise_mv, standstill, notes):
    """The summary of one run: its accuracy (with a reference) and consistency; adds to ``notes``."""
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
        bmodel, bnote = find_model(r, model)
        if bnote:
            notes.append(bnote)
        if bmodel is not None:
            bmodel, bnote = bound_model(bmodel, r, model or r.meta.get("model_path"))
            if bnote:
                notes.append(bnote)
            if noise_mv is not None:
                bmodel = bmodel.with_noise(np.full(len(bmodel.channels), 1e-3 * noise_mv))
        pitch = float((r.meta.get("layout") or log.layout.to_dict())["pitch_mm"])
        doc["accuracy"] = accuracy(r, ref, reference, bmodel, pitch, *standstill)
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
    doc.update(consistency(r))
    return doc


def _gate(run_docs, metric, fail_above_um):
    """The gate's verdict: the runs whose x or y ``metric`` is above ``fail_above_um``."""
    failures = []
    for d in run_docs:
        for ax in ("x", "y"):
            v = d["accuracy"][ax][metric]
            if v is None or not v <= fail_above_um:
                failures.append({"run": d["run"], "label": d["label"], "axis": ax, "value_um": v})
    return {
        "metric": metric,
        "threshold_um": float(fail_above_um),
        "passed": not failures,
        "failures": failures,
    }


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
    limits = (metric, fail_above_um)
    _check_options(
        paths, output, reference, model, caltable, json_path, mcap, limits, mcap_max_rate_hz, noise_mv
    )

    runs = [load_run(p, i) for i, p in enumerate(paths)]
    seen = {}
    for r in runs:
        seen[r.label] = seen.get(r.label, 0) + 1
    for r in runs:
        if seen[r.label] > 1:
            r.label = f"{r.index}:{r.label}"

    notes = []
    log = ref = None
    if reference is not None:
        log, ref = load_reference(reference)
        for r in runs:
            r.ref_idx = match_times(r.cols["t_s"], ref["t_s"], r.path, reference)
            if not same_file(r.meta.get("log"), reference, r.path):
                notes.append(
                    f"{r.label} was estimated from {r.meta.get('log')}, not from the "
                    f"reference {reference}: matched by t_s only"
                )
    else:
        notes.append(NO_REFERENCE)

    standstill = (standstill_speed_mm_s, standstill_min_samples)
    run_docs = [_run_doc(r, log, ref, reference, model, noise_mv, standstill, notes) for r in runs]
    gate = None if fail_above_um is None else _gate(run_docs, metric, fail_above_um)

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
    result.summary = clean(
        {
            "format": SUMMARY_FORMAT,
            "reference": None if reference is None else str(reference),
            "has_reference": reference is not None,
            "notes": notes,
            "gate": gate,
            "runs": run_docs,
        }
    )
    write_parquet(output, runs, result.summary)
    result.outputs["report"] = str(output)
    if json_path is not None:
        write_json(json_path, result.summary)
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
