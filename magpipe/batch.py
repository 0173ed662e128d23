"""batch: the runs of a manifest (estimate, and report where there is a reference) on dask.distributed.

Each run is one task: a worker reads its inputs itself (only paths go over the wire),
estimates the trajectory (with the run's calibration table), reports it against the
reference, and writes into ``OUTDIR/<label>/``:

- ``trajectory.parquet`` (``magpipe.trajectory/1``),
- ``report.parquet`` and ``summary.json`` (the report's, with a reference only),
- ``run.json`` (``magpipe.batch-run/1``): the run's row of the summary, its fingerprint and
  the inputs' sizes, times and SHA-256s; written last, so it marks a finished run.

The batch then writes ``OUTDIR/summary.parquet`` and ``OUTDIR/summary.json``, one row a
run.  A run is skipped when its ``run.json`` has the fingerprint its inputs have now (the
contents of log, model, reference and table, and the options) and its outputs exist.  A
run that failed on its inputs (a :class:`MagpipeError`) is recorded as failed with the
same fingerprint, so a rerun does not repeat it; one that failed otherwise (an internal
error, a lost worker) is tried again.  Every output goes through a temp file and a rename.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import GateFailed, InputError, MagpipeError
from .manifest import RunSpec, read_manifest
from .report import GATE_METRICS, check_gate

__all__ = [
    "batch",
    "run_one",
    "BatchResult",
    "RunsFailed",
    "SUMMARY_COLUMNS",
    "BATCH_FORMAT",
    "RUN_FORMAT",
    "TRAJECTORY",
    "REPORT",
    "REPORT_JSON",
    "RUN_JSON",
]

BATCH_FORMAT = "magpipe.batch/1"
RUN_FORMAT = "magpipe.batch-run/1"
TRAJECTORY, REPORT, REPORT_JSON, RUN_JSON = "trajectory.parquet", "report.parquet", "summary.json", "run.json"
_NO_DASK = "magpipe batch needs dask.distributed: pip install 'magpipe[dask]'"
_AXES = {"x": "um", "y": "um", "theta": "urad"}
# the summary's columns and Arrow types: one row a run
SUMMARY_COLUMNS = {
    "row": "int64",
    "label": "string",
    "status": "string",
    "error": "string",
    "reused": "bool_",
    "solver": "string",
    "dof": "int64",
    "samples": "int64",
    "valid_share": "float64",
    **{f"{s}_{ax}_{u}": "float64" for ax, u in _AXES.items() for s in ("rmse", "max")},
    **{f"crlb_ratio_{ax}": "float64" for ax in _AXES},
    "samples_per_s": "float64",
    "wall_s": "float64",
    "gate_passed": "bool_",
}


class RunsFailed(MagpipeError):
    """Some runs of a batch failed (exit code 1); ``result`` holds the whole batch."""


@dataclass
class BatchResult:
    """What a batch did: one record per run (manifest order) and the files it wrote."""

    rows: list
    outdir: str
    gate: dict | None = None
    outputs: dict = field(default_factory=dict)
    engine: str = ""

    @property
    def failed(self):
        return [r for r in self.rows if r["status"] != "ok"]

    @property
    def reused(self):
        return [r for r in self.rows if r["reused"]]

    def table(self):
        """The summary as a plain-text table, one line a run."""
        head = (
            f"{'label':<20} {'status':<7} {'samples':>8} {'rmse x/y [um]':>17} "
            f"{'max x/y [um]':>17} {'/bound':>11}"
        )
        lines = [head]
        for r in self.rows:
            if r["status"] != "ok":
                lines.append(f"{r['label']:<20} {r['status']:<7} {r['error']}")
                continue
            lines.append(
                f"{r['label']:<20} {r['status']:<7} {r['samples']:>8} "
                f"{_pair(r['rmse_x_um'], r['rmse_y_um']):>17} {_pair(r['max_x_um'], r['max_y_um']):>17} "
                f"{_pair(r['crlb_ratio_x'], r['crlb_ratio_y'], '.2f'):>11}"
            )
        return "\n".join(lines)


def _pair(a, b, fmt=".1f"):
    if a is None and b is None:
        return "-"
    return " / ".join("-" if v is None else format(v, fmt) for v in (a, b))


# -- fingerprints ----------------------------------------------------------------------------


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _inputs(spec, known=None):
    """``{role: {path, size, mtime_ns, sha256}}`` of a run's input files.

    A file whose size and mtime are those in ``known`` (an earlier run.json's) keeps the
    SHA-256 recorded there instead of being read again.
    """
    out = {}
    for role, path in spec.files().items():
        st = os.stat(path)
        old = (known or {}).get(role) or {}
        same = (
            old.get("path") == path
            and old.get("size") == st.st_size
            and old.get("mtime_ns") == st.st_mtime_ns
        )
        sha = old["sha256"] if same and isinstance(old.get("sha256"), str) else _sha256(path)
        out[role] = {"path": path, "size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha}
    return out


def _fingerprint(spec, inputs):
    doc = {
        "format": RUN_FORMAT,
        "options": spec.options(),
        "inputs": {role: f["sha256"] for role, f in sorted(inputs.items())},
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:32]


def _outputs(spec):
    return [TRAJECTORY, REPORT, REPORT_JSON] if spec.reference is not None else [TRAJECTORY]


def _up_to_date(spec, outdir):
    """The run's earlier record when its fingerprint and outputs still hold, else None."""
    d = Path(outdir) / spec.label
    try:
        rec = json.loads((d / RUN_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != RUN_FORMAT or not rec.get("cacheable"):
        return None
    try:
        fp = _fingerprint(
            spec, _inputs(spec, rec.get("inputs") if isinstance(rec.get("inputs"), dict) else None)
        )
    except OSError:
        return None
    if fp != rec.get("fingerprint"):
        return None
    if rec.get("status") == "ok" and not all((d / name).is_file() for name in _outputs(spec)):
        return None
    return rec


# -- one run (on a worker) -------------------------------------------------------------------


def _one_line(exc):
    msg = " ".join(str(exc).split())
    if isinstance(exc, MagpipeError):
        return msg
    return f"internal error: {type(exc).__name__}: {msg}" if msg else f"internal error: {type(exc).__name__}"


def _metrics(summary):
    """Per-axis rmse, max, p95, p99 and ratio to the bound from a report summary's first run."""
    acc = (summary.get("runs") or [{}])[0].get("accuracy") or {}
    out = {}
    for ax in _AXES:
        m = acc.get(ax)
        if isinstance(m, dict):
            out[ax] = {k: m.get(k) for k in GATE_METRICS} | {"crlb_ratio": m.get("efficiency")}
    return out


def _write_json(path, doc):
    from .atomic import atomic_path

    with atomic_path(path, suffix=".json") as tmp:
        Path(tmp).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def run_one(spec: RunSpec, outdir: str) -> dict:
    """Carry out one run of a batch into ``outdir/<label>/``; return its record (never raises).

    The record is the run's row of the summary (``status`` ok or failed, ``error`` one
    line) with its fingerprint, inputs and metrics; it is also written to ``run.json``
    unless the run failed for a reason its inputs do not decide.
    """
    t0 = time.perf_counter()
    d = Path(outdir) / spec.label
    rec = {
        "format": RUN_FORMAT,
        "row": spec.row,
        "label": spec.label,
        "solver": spec.solver,
        "dof": spec.dof,
        "options": spec.options(),
        "status": "failed",
        "error": None,
        "cacheable": False,
        "samples": None,
        "valid_share": None,
        "samples_per_s": None,
        "metrics": {},
        "outputs": [],
        "host": os.uname().nodename,
    }
    try:
        inputs = _inputs(spec)
        rec["inputs"], rec["fingerprint"] = inputs, _fingerprint(spec, inputs)
        d.mkdir(parents=True, exist_ok=True)
        rec.update(_estimate_and_report(spec, d))
        rec["status"], rec["cacheable"] = "ok", True
    except MagpipeError as exc:
        rec["error"], rec["cacheable"] = _one_line(exc), "fingerprint" in rec
    except Exception as exc:  # a batch never stops on one run: the error goes into its row
        rec["error"] = _one_line(exc)
    rec["wall_s"] = time.perf_counter() - t0
    try:
        if rec["cacheable"]:
            _write_json(d / RUN_JSON, rec)
        else:
            (d / RUN_JSON).unlink(missing_ok=True)  # a stale record must not mark this run done
    except (OSError, MagpipeError) as exc:
        if rec["status"] == "ok":
            rec["status"], rec["error"] = "failed", _one_line(exc)
        rec["cacheable"] = False
    return rec


def _estimate_and_report(spec, d):
    from .estimate import estimate
    from .report import report
    from .solvers.base import SolverSettings

    settings = SolverSettings(dof=spec.dof, start_x_mm=spec.start_x_mm, start_y_mm=spec.start_y_mm)
    res = estimate(spec.log, spec.model, d / TRAJECTORY, spec.solver, settings, caltable=spec.caltable)
    out = {
        "samples": res.samples,
        "valid_share": res.valid / res.samples if res.samples else None,
        "samples_per_s": res.samples_per_s if math.isfinite(res.samples_per_s) else None,
        "outputs": [TRAJECTORY],
    }
    if spec.reference is not None:
        rep = report([d / TRAJECTORY], d / REPORT, reference=spec.reference, json_path=d / REPORT_JSON)
        out["metrics"] = _metrics(rep.summary)
        out["outputs"] += [REPORT, REPORT_JSON]
    return out


# -- the batch (on the client) ---------------------------------------------------------------


def _row(rec, reused, gate_passed):
    """The summary row of a run record."""
    m = rec.get("metrics") or {}
    row = {k: rec.get(k) for k in ("row", "label", "status", "error", "solver", "dof", "samples")}
    row |= {"reused": reused, "valid_share": rec.get("valid_share")}
    for ax, unit in _AXES.items():
        a = m.get(ax) or {}
        row[f"rmse_{ax}_{unit}"], row[f"max_{ax}_{unit}"] = a.get("rmse"), a.get("max")
        row[f"crlb_ratio_{ax}"] = a.get("crlb_ratio")
    row |= {
        "samples_per_s": rec.get("samples_per_s"),
        "wall_s": rec.get("wall_s"),
        "gate_passed": gate_passed,
    }
    return {k: row.get(k) for k in SUMMARY_COLUMNS}


def _gate(rec, fail_above_um, metric):
    """Whether an ok run passes the gate (None without a gate or for a failed run), worst axis."""
    if fail_above_um is None or rec["status"] != "ok":
        return None, None
    worst = None
    for ax in ("x", "y"):
        v = (rec.get("metrics", {}).get(ax) or {}).get(metric)
        if v is None or not v <= fail_above_um:
            if worst is None or (v is not None and (worst[1] is None or v > worst[1])):
                worst = (ax, v)
    return worst is None, worst


def _write_summary(outdir, rows, meta):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .atomic import atomic_path

    schema = pa.schema(
        [pa.field(k, getattr(pa, t)()) for k, t in SUMMARY_COLUMNS.items()],
        metadata={b"magpipe": json.dumps(meta).encode()},
    )
    table = pa.table(
        {k: pa.array([r[k] for r in rows], type=schema.field(k).type) for k in SUMMARY_COLUMNS}, schema=schema
    )
    with atomic_path(Path(outdir) / "summary.parquet", suffix=".parquet") as tmp:
        pq.write_table(table, str(tmp), compression="zstd")
    _write_json(Path(outdir) / "summary.json", {**meta, "runs": rows})


def _check_options(specs, manifest, workers, scheduler, fail_above_um, metric):
    if workers is not None and scheduler is not None:
        raise InputError("give --workers (a local cluster) or --scheduler (a running one), not both")
    if scheduler is not None:
        try:
            from distributed.comm.addressing import get_address_host_port
        except ImportError:
            raise MagpipeError(_NO_DASK) from None
        try:  # before a Client exists: a half-made one hangs on its way out
            get_address_host_port(scheduler)
        except ValueError as exc:
            raise InputError(
                f"--scheduler: expected e.g. tcp://host:8786; got {scheduler!r} ({exc})"
            ) from None
    if workers is not None and (int(workers) != workers or workers < 1):
        raise InputError(f"--workers must be a positive integer; got {workers}")
    check_gate(metric, fail_above_um)
    if fail_above_um is not None:
        for s in specs:
            if s.reference is None:
                raise InputError(
                    "--fail-above-um gates the accuracy, which needs a reference for every run",
                    path=manifest,
                    row=s.row,
                    column="reference",
                )


def default_workers():
    """The machine's cores available to this process."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class _Engine:
    """A dask.distributed client on a new LocalCluster or on a running scheduler's address."""

    def __init__(self, workers, scheduler, n_runs):
        try:
            import dask.distributed as dd
        except ImportError:
            raise MagpipeError(_NO_DASK) from None
        self.dd, self.cluster = dd, None
        if scheduler is not None:
            try:
                self.client = dd.Client(scheduler, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                msg = " ".join(str(exc).split()) or type(exc).__name__
                raise InputError(f"cannot reach the dask scheduler at {scheduler} ({msg})") from None
            n = len(self.client.scheduler_info().get("workers", {}))
            self.describe = f"dask scheduler {scheduler} " + (
                f"({n} worker{'s' if n != 1 else ''})" if n else "(no worker yet: the runs wait for one)"
            )
        else:
            import logging

            n = min(workers or default_workers(), n_runs)
            # one thread a worker (the solvers are single-threaded), a process each; loopback only
            self.cluster = dd.LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            self.client = dd.Client(self.cluster, set_as_default=False)
            self.describe = f"local cluster of {n} worker{'s' if n != 1 else ''}"

    def run(self, specs, outdir, done):
        """Submit every spec; call ``done(record)`` as each finishes (any order)."""
        futures = {
            self.client.submit(
                run_one, s, outdir, key=f"magpipe-batch-{s.row}-{s.label}-{os.urandom(4).hex()}", pure=False
            ): s
            for s in specs
        }
        for fut in self.dd.as_completed(futures, loop=self.client.loop):
            spec = futures[fut]
            exc = fut.exception()
            if exc is None:
                done(fut.result())
            else:  # the task itself never raises: this is the engine's (a lost worker, say)
                done(_lost(spec, exc))
            fut.release()

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _lost(spec, exc):
    return {
        "format": RUN_FORMAT,
        "row": spec.row,
        "label": spec.label,
        "solver": spec.solver,
        "dof": spec.dof,
        "status": "failed",
        "error": f"the run did not finish on the cluster: {_one_line(exc)}",
        "cacheable": False,
    }


def batch(
    manifest,
    outdir,
    *,
    workers=None,
    scheduler=None,
    force=False,
    fail_above_um=None,
    metric="max",
    progress=None,
    note=None,
):
    """Run a manifest's estimates (and reports) on dask.distributed; return a :class:`BatchResult`.

    Parameters
    ----------
    manifest : path of the manifest CSV (see :mod:`magpipe.manifest`)
    outdir : folder for the runs' folders and the summary (created if missing)
    workers : workers of a new LocalCluster (default: the machine's cores, at most one a run)
    scheduler : address of a running dask scheduler instead (``tcp://host:port``)
    force : redo runs that are up to date
    fail_above_um, metric : gate: a run whose ``metric`` error of x or y exceeds this fails it
    progress : ``progress(record, n_done, n_total, n_failed)`` after each run carried out (the
        counts include the runs skipped as up to date)
    note : ``note(message)`` for what the engine does

    Raises :class:`RunsFailed` (exit 1) when a run failed and :class:`GateFailed` (exit 3)
    when the gate failed, after writing the summary; either carries the result as ``.result``.
    """
    specs = read_manifest(manifest)
    _check_options(specs, manifest, workers, scheduler, fail_above_um, metric)
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise InputError("is a file, expected an output folder", path=out)
    from .atomic import check_outputs

    check_outputs({out: "/"})
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder ({exc.strerror})", path=out) from None
    outdir = str(out.resolve())
    say = note or (lambda msg: None)

    records, reused, failed = {}, set(), 0

    def done(rec, was_reused=False):
        nonlocal failed
        records[rec["label"]] = rec
        failed += rec["status"] != "ok"
        if was_reused:
            reused.add(rec["label"])
        elif progress is not None:
            progress(rec, len(records), len(specs), failed)

    todo = []
    for s in specs:
        rec = None if force else _up_to_date(s, outdir)
        if rec is None:
            todo.append(s)
        else:
            done(rec, True)
    if reused:
        before = [s.label for s in specs if s.label in reused and records[s.label]["status"] != "ok"]
        say(
            f"{len(reused)} of {len(specs)} runs up to date, skipped (--force redoes them)"
            + (f"; {len(before)} of them failed before: {', '.join(before)}" if before else "")
        )
    engine = ""
    if todo:
        eng = _Engine(workers, scheduler, len(todo))
        engine = eng.describe
        say(f"{len(todo)} run{'s' if len(todo) != 1 else ''} on a {engine}")
        try:
            eng.run(todo, outdir, done)
        finally:
            eng.close()

    rows, gate_fail = [], []
    for s in specs:
        rec = records[s.label]
        passed, worst = _gate(rec, fail_above_um, metric)
        if passed is False:
            gate_fail.append((s.label, *worst))
        rows.append(_row(rec, s.label in reused, passed))
    gate = None
    if fail_above_um is not None:
        gate = {
            "metric": metric,
            "threshold_um": float(fail_above_um),
            "passed": not gate_fail,
            "failures": [{"label": lab, "axis": ax, "value_um": v} for lab, ax, v in gate_fail],
        }
    meta = {
        "format": BATCH_FORMAT,
        "manifest": str(Path(manifest).resolve()),
        "engine": engine or "none (every run up to date)",
        "runs_total": len(rows),
        "runs_failed": sum(r["status"] != "ok" for r in rows),
        "runs_reused": len(reused),
        "gate": gate,
    }
    _write_summary(outdir, rows, meta)
    result = BatchResult(rows, outdir, gate, {"summary": str(out / "summary.parquet")}, engine)
    result.outputs["json"] = str(out / "summary.json")
    if result.failed:
        first = result.failed[0]
        exc = RunsFailed(
            f"{len(result.failed)} of {len(rows)} runs failed; first {first['label']} "
            f"(row {first['row']}): {first['error']}"
        )
        exc.result = result
        raise exc
    if gate is not None and not gate["passed"]:
        lab, ax, v = max(gate_fail, key=lambda f: -1 if f[2] is None else f[2])
        val = "none (no valid sample)" if v is None else f"{v:.4g} um"
        exc = GateFailed(
            f"gate failed: {metric} error of {ax} is {val} on {lab}, above {fail_above_um:g} um "
            f"({len(gate_fail)} of {len(rows)} runs failing)"
        )
        exc.result = result
        raise exc
    return result
