"""`magpipe batch` as users meet it: a local dask cluster, a running one, resume, manifest errors.

The summary's numbers are checked against the trajectory files and the logs' reference
columns, computed here without magpipe's report.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.crlb import crlb_std
from magpipe.estimate import estimate
from magpipe.field.model import load_model
from magpipe.fit import fit_log
from magpipe.schema import validate
from magpipe.simulate import simulate
from magpipe.solvers.base import SolverSettings

GOOD = ("a", "b", "c", "d")
SOLVERS = {"a": "ukf", "b": "ekf", "c": "nls", "d": "glsdc"}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Four 2 s circle logs (+-5 deg: dof 3), a truncated copy, a model; logs in a subfolder."""
    d = tmp_path_factory.mktemp("batch")
    (d / "logs").mkdir()
    simulate("kawato3", d / "fit.parquet", trajectory="zigzag", duration_s=3.0, rate_hz=800, seed=31)
    fit_log(d / "fit.parquet", "separable", (1, 5)).model.save(d / "model.json")
    for i, lab in enumerate(GOOD):
        simulate("kawato3", d / "logs" / f"{lab}.parquet", trajectory="circle", duration_s=2.0, seed=40 + i)
    # compile (or load) every solver's kernels here once, so the workers only load numba's cache
    for solver in set(SOLVERS.values()):
        estimate(d / "fit.parquet", d / "model.json", d / "warm.parquet", solver, SolverSettings(dof=3))
    raw = (d / "logs" / "a.parquet").read_bytes()
    (d / "logs" / "broken.parquet").write_bytes(raw[: len(raw) // 2])
    return d


def _manifest(d, rows, name="manifest.csv"):
    lines = ["label,log,model,reference,solver,dof"]
    lines += [
        f"{lab},logs/{log}.parquet,model.json,logs/{log}.parquet,{solver},3" for lab, log, solver in rows
    ]
    path = d / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(*args):
    return CliRunner().invoke(main, ["batch", *map(str, args)])


def _summary(out):
    t = pq.read_table(out / "summary.parquet").to_pylist()
    doc = validate(json.loads((out / "summary.json").read_text()), "batch-summary", out / "summary.json")
    assert doc["runs"] == json.loads(json.dumps(t))  # the JSON holds the same rows
    return t, doc


def _expected(d, out, lab):
    """Samples, valid share, rmse and max (um) and ratio to the bound of a run, from its files."""
    tr = pq.read_table(out / lab / "trajectory.parquet").to_pydict()
    ref = pq.read_table(d / "logs" / f"{lab}.parquet").to_pydict()
    valid = np.asarray(tr["valid"])
    out = {"samples": len(valid), "valid_share": valid.mean()}
    truth = [np.asarray(ref[c])[valid] for c in ("x_mm", "y_mm", "theta_rad")]
    std = crlb_std(load_model(d / "model.json"), *truth, 3)
    for k, (ax, col, unit, scale) in enumerate(
        [("x", "x_mm", "um", 1e3), ("y", "y_mm", "um", 1e3), ("theta", "theta_rad", "urad", 1e6)]
    ):
        e = np.asarray(tr[col])[valid] - truth[k]
        e = (e + np.pi) % (2 * np.pi) - np.pi if ax == "theta" else e
        out[f"rmse_{ax}_{unit}"] = np.sqrt(np.mean(e**2)) * scale
        out[f"max_{ax}_{unit}"] = np.abs(e).max() * scale
        out[f"crlb_ratio_{ax}"] = np.sqrt(np.mean(e**2) / np.mean(std[:, k] ** 2))
    return out


def _inodes(out):
    return {lab: os.stat(out / lab / "trajectory.parquet").st_ino for lab in GOOD}


def test_local_cluster_broken_log_rerun_and_force(data):
    d, out = data, data / "out"
    rows = [(lab, lab, SOLVERS[lab]) for lab in GOOD[:2]] + [("broken", "broken", "nls")]
    rows += [(lab, lab, SOLVERS[lab]) for lab in GOOD[2:]]
    manifest = _manifest(d, rows)

    res = _run(manifest, "-o", out, "--workers", 2)
    assert res.exit_code == 1, res.output
    broken_msg = f"{d / 'logs' / 'broken.parquet'}: not a readable Parquet file"
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"Error: 1 of 5 runs failed; first broken (row 3): {broken_msg}")
    assert "5 runs on a local cluster of 2 workers" in res.stderr
    assert "[5/5]" in res.stderr and "(1 failed so far)" in res.stderr
    table, doc = _summary(out)
    assert [r["label"] for r in table] == ["a", "b", "broken", "c", "d"]
    assert [r["row"] for r in table] == [1, 2, 3, 4, 5]
    broken = table[2]
    assert broken["status"] == "failed" and broken["error"].startswith(broken_msg)
    assert "\n" not in broken["error"] and broken["samples"] is None and broken["rmse_x_um"] is None
    assert doc["runs_total"] == 5 and doc["runs_failed"] == 1 and doc["runs_reused"] == 0
    for r in table:
        if r["label"] == "broken":
            continue
        assert r["status"] == "ok" and r["error"] is None and not r["reused"]
        assert r["solver"] == SOLVERS[r["label"]] and r["dof"] == 3
        exp = _expected(d, out, r["label"])
        assert r["samples"] == exp["samples"] == 1600
        for k, v in exp.items():
            assert r[k] == pytest.approx(v, rel=1e-9), (r["label"], k)
        assert r["valid_share"] > 0.99 and 0.8 < r["crlb_ratio_x"] < 1.3  # a sound run, not a slip
        assert r["samples_per_s"] > 0 and r["wall_s"] > 0
        files = sorted(p.name for p in (out / r["label"]).iterdir())
        assert files == ["report.parquet", "run.json", "summary.json", "trajectory.parquet"]
    assert not list(out.rglob("*.tmp"))

    # a rerun does nothing: no cluster, no run; the failure is remembered with its inputs
    before = _inodes(out)
    res = _run(manifest, "-o", out, "--workers", 2)
    assert res.exit_code == 1, res.output
    assert "5 of 5 runs up to date, skipped (--force redoes them); 1 of them failed before: broken" in (
        res.stderr
    )
    assert "local cluster" not in res.stderr and "[" not in res.stderr
    assert _inodes(out) == before
    again, doc = _summary(out)
    assert all(r["reused"] for r in again) and doc["runs_reused"] == 5
    assert [{k: v for k, v in r.items() if k != "reused"} for r in again] == [
        {k: v for k, v in r.items() if k != "reused"} for r in table
    ]

    # --force redoes them all
    res = _run(manifest, "-o", out, "--workers", 2, "--force")
    assert res.exit_code == 1, res.output
    assert "5 runs on a local cluster of 2 workers" in res.stderr
    assert all(v != before[k] for k, v in _inodes(out).items())
    table, _ = _summary(out)
    assert not any(r["reused"] for r in table) and table[2]["status"] == "failed"


@pytest.fixture
def dask_cluster(tmp_path):
    """A `dask scheduler` and one `dask worker` as subprocesses on 127.0.0.1; yields the address."""
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask, "the dask command (dask[distributed]) is not installed"
    sched_file = tmp_path / "scheduler.json"
    common = ["--no-dashboard"]
    procs = []
    logs = [open(tmp_path / f"{n}.log", "wb") for n in ("scheduler", "worker")]  # noqa: SIM115
    try:
        procs.append(
            subprocess.Popen(
                [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--scheduler-file", sched_file]
                + common,
                stdout=logs[0],
                stderr=subprocess.STDOUT,
            )
        )
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline and procs[0].poll() is None:
            time.sleep(0.1)
        assert sched_file.exists(), (tmp_path / "scheduler.log").read_text()
        time.sleep(0.2)  # the file is written whole, but give the writer its close
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(
            subprocess.Popen(
                [dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1", "--nthreads", "1"]
                + common,
                stdout=logs[1],
                stderr=subprocess.STDOUT,
            )
        )
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for p in reversed(procs):  # the worker first: it leaves while its scheduler is there
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        for f in logs:
            f.close()


def test_batch_on_a_running_scheduler_with_gate(data, dask_cluster, tmp_path):
    d = data
    manifest = _manifest(d, [("a", "a", "ukf"), ("b", "b", "ekf")], name="two.csv")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "magpipe", "batch", str(manifest), "-o", str(out)]
    cmd += ["--scheduler", dask_cluster]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    assert f"2 runs on a dask scheduler {dask_cluster} (1 worker)" in first.stderr
    table, _ = _summary(out)
    assert [r["status"] for r in table] == ["ok", "ok"]
    for r in table:
        exp = _expected(d, out, r["label"])
        for k, v in exp.items():
            assert r[k] == pytest.approx(v, rel=1e-9), (r["label"], k)
    # the gate, between the two runs' worst rmse: reruns nothing, exits 3 for the worse one
    worst = [max(r["rmse_x_um"], r["rmse_y_um"]) for r in table]
    cut = float(np.mean(worst))
    gated = subprocess.run(
        [*cmd, "--fail-above-um", f"{cut:.6f}", "--metric", "rmse"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert gated.returncode == 3, gated.stderr
    bad = table[int(np.argmax(worst))]["label"]
    assert f"on {bad}, above {cut:g} um (1 of 2 runs failing)" in gated.stderr.strip().splitlines()[-1]
    assert "2 of 2 runs up to date" in gated.stderr
    table, doc = _summary(out)
    assert [r["gate_passed"] for r in table] == [lab != bad for lab in ("a", "b")]
    assert doc["gate"]["metric"] == "rmse" and not doc["gate"]["passed"]

    # a changed option redoes that run only; a touched but unchanged log does not count
    before = {lab: os.stat(out / lab / "trajectory.parquet").st_ino for lab in ("a", "b")}
    _manifest(d, [("a", "a", "nls"), ("b", "b", "ekf")], name="two.csv")
    st = os.stat(d / "logs" / "b.parquet")
    os.utime(d / "logs" / "b.parquet", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "1 of 2 runs up to date" in res.stderr and "1 run on a dask scheduler" in res.stderr
    now = {lab: os.stat(out / lab / "trajectory.parquet").st_ino for lab in ("a", "b")}
    assert now["a"] != before["a"] and now["b"] == before["b"]
    table, _ = _summary(out)
    assert table[0]["solver"] == "nls" and not table[0]["reused"] and table[1]["reused"]


def _err(res):
    assert res.exit_code == 1, res.output
    assert res.stderr.count("\n") == 1
    return res.stderr.strip()


def test_manifest_errors_name_row_and_column(data, tmp_path):
    d = data
    model, log = d / "model.json", d / "logs" / "a.parquet"

    def case(text):
        m = tmp_path / "m.csv"
        m.write_text(text)
        res = _run(m, "-o", tmp_path / "out")
        assert not (tmp_path / "out").exists()
        return _err(res).replace(str(tmp_path / "m.csv"), "m.csv")

    ok = f"a,{log},{model}\n"
    assert (
        case("label,log\n") == "Error: m.csv column model: missing column; a manifest needs label, log, model"
    )
    assert case("label,log,model,speed\n" + ok) == (
        "Error: m.csv column speed: unknown column 'speed' (header field 4); expected label, log, model, "
        "solver, dof, reference, caltable, start_x_mm, start_y_mm"
    )
    assert case("label,log,model\n") == "Error: m.csv: no runs: the manifest has a header but no rows"
    assert (
        case(f"label,log,model,dof\n{ok.strip()},4\n")
        == "Error: m.csv row 1, column dof: expected 2 or 3; got '4'"
    )
    assert case(f"label,log,model,solver\n{ok.strip()},kf\n") == (
        "Error: m.csv row 1, column solver: expected one of nls, glsdc, ekf, ukf; got 'kf'"
    )
    assert case(f"label,log,model\n{ok}A,{log},{model}\n") == (
        "Error: m.csv row 2, column label: label 'A' is already the label of row 1"
    )
    assert case(f"label,log,model\n{ok}b,nowhere.parquet,{model}\n") == (
        f"Error: m.csv row 2, column log: no such file: {tmp_path / 'nowhere.parquet'}"
    )
    assert case(f"label,log,model\n../up,{log},{model}\n").startswith(
        "Error: m.csv row 1, column label: a label names the run's folder"
    )
    assert case(f"label,log,model\nSummary.json,{log},{model}\n") == (
        "Error: m.csv row 1, column label: 'Summary.json' is the name of the batch's summary file; "
        "choose another label"
    )
    assert case(f"label,log,model,start_x_mm\n{ok.strip()},nan\n") == (
        "Error: m.csv row 1, column start_x_mm: expected a finite number (mm); got 'nan'"
    )
    assert (
        case(f"label,log,model\n{ok.strip()},extra\n")
        == "Error: m.csv row 1: 4 fields, the header has 3 columns"
    )
    m = tmp_path / "m.csv"
    m.write_text("label,log,model\n" + ok)
    res = _run(m, "-o", tmp_path / "out", "--fail-above-um", 50)
    assert _err(res) == (
        f"Error: {m} row 1, column reference: --fail-above-um gates the accuracy, which needs a "
        "reference for every run"
    )
    res = _run(m, "-o", tmp_path / "out", "--workers", 2, "--scheduler", "tcp://127.0.0.1:1")
    assert _err(res) == "Error: give --workers (a local cluster) or --scheduler (a running one), not both"
    res = _run(m, "-o", tmp_path / "out", "--scheduler", "tcp://127.0.0.1")
    assert _err(res).startswith("Error: --scheduler: expected e.g. tcp://host:8786; got 'tcp://127.0.0.1' (")
    assert _run(m, "-o", tmp_path / "out", "--workers", 0).exit_code == 2


def test_cli_does_not_import_dask():
    code = "import sys, magpipe.cli; print(sorted(m for m in ('dask', 'distributed') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_failures_on_the_inputs_are_remembered_others_are_retried(data, tmp_path, monkeypatch):
    import magpipe.batch as B
    from magpipe.errors import ModelError
    from magpipe.manifest import read_manifest

    spec = read_manifest(_manifest(data, [("a", "a", "nls")], name="one.csv"))[0]
    out = tmp_path / "out"

    def boom(exc):
        def f(spec, d):
            raise exc

        return f

    monkeypatch.setattr(B, "_estimate_and_report", boom(ModelError("model m.json does not fit\nthe log")))
    rec = B.run_one(spec, str(out))
    assert rec["status"] == "failed" and rec["error"] == "model m.json does not fit the log"
    assert rec["cacheable"] and (out / "a" / "run.json").is_file()
    assert B._up_to_date(spec, str(out))["error"] == rec["error"]  # not repeated

    monkeypatch.setattr(B, "_estimate_and_report", boom(RuntimeError("worker ran out of disk")))
    rec = B.run_one(spec, str(out))
    assert rec["error"] == "internal error: RuntimeError: worker ran out of disk" and not rec["cacheable"]
    assert not (out / "a" / "run.json").exists() and B._up_to_date(spec, str(out)) is None  # tried again
