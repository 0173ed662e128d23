"""The report's files: the Parquet of per-sample errors with the metrics in its metadata
(``magpipe.report/1``), and the summary JSON."""

from __future__ import annotations

import json
import math

import numpy as np

from .report_metrics import AXIS_UNIT

__all__ = ["REPORT_FORMAT", "clean", "metrics_rows", "write_parquet", "write_json"]

REPORT_FORMAT = "magpipe.report/1"


def clean(obj):
    """JSON-safe copy: numpy scalars to Python, NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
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
        if len(path) == 3 and path[1] in AXIS_UNIT:
            unitless = ("slip_samples", "slip_events", "efficiency", "max_sigmas")
            return "1" if last in unitless else AXIS_UNIT[path[1]]
        return {"half_pitch_mm": "mm", "speed_below_mm_s": "mm/s"}.get(last, "1")
    if head == "precision":
        return AXIS_UNIT[path[1]]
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


def write_parquet(path, runs, summary):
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


def write_json(path, summary):
    import sys

    from .atomic import atomic_path

    text = json.dumps(summary, indent=1) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
