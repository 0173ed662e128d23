"""`magpipe report` as users meet it: exit codes, the gate, the table, `--mcap -` to a pipe."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.estimate import estimate
from magpipe.field.model import load_model
from magpipe.fit import fit_log
from magpipe.schema import validate
from magpipe.simulate import simulate

OUTSIDE_MAP = 8  # magpipe.solvers.common.F_OUTSIDE_MAP


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_report")
    simulate("kawato3", d / "fit.parquet", trajectory="zigzag", duration_s=1.5, rate_hz=800, seed=21)
    fit_log(d / "fit.parquet", "separable", (1, 5)).model.save(d / "model.json")
    simulate("kawato3", d / "log.parquet", trajectory="steps", duration_s=1.0, rate_hz=800, seed=22)
    estimate(d / "log.parquet", d / "model.json", d / "traj.parquet", "nls")
    return d


def _errors_um(d):
    t, r = pq.read_table(d / "traj.parquet"), pq.read_table(d / "log.parquet")
    v = t.column("valid").to_numpy()
    return {
        ax: (t.column(c).to_numpy() - r.column(c).to_numpy())[v] * 1e3
        for ax, c in (("x", "x_mm"), ("y", "y_mm"))
    }


def _run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_report_prints_table_and_writes_json(data, tmp_path):
    res = _run(
        [
            "report",
            data / "traj.parquet",
            "--reference",
            data / "log.parquet",
            "-o",
            tmp_path / "r.parquet",
            "--json",
            tmp_path / "s.json",
        ]
    )
    assert res.exit_code == 0, res.output
    assert "x RMSE [um]" in res.output and "standstill segments" in res.output
    e = _errors_um(data)
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["runs"][0]["accuracy"]["y"]["rmse"] == pytest.approx(np.sqrt(np.mean(e["y"] ** 2)), rel=1e-12)
    assert (tmp_path / "r.parquet").exists()


@pytest.mark.parametrize("metric", ["max", "rmse", "p95"])
def test_gate_exits_3_exactly_above_threshold(data, tmp_path, metric):
    e = _errors_um(data)
    stat = {
        "max": lambda a: np.abs(a).max(),
        "rmse": lambda a: np.sqrt(np.mean(a**2)),
        "p95": lambda a: np.percentile(np.abs(a), 95),
    }[metric]
    worst = max(stat(e["x"]), stat(e["y"]))
    base = [
        "report",
        data / "traj.parquet",
        "--reference",
        data / "log.parquet",
        "-o",
        tmp_path / "r.parquet",
        "--metric",
        metric,
        "--json",
        tmp_path / "s.json",
    ]
    bad = _run([*base, "--fail-above-um", f"{worst * 0.999:.6f}"])
    assert bad.exit_code == 3, bad.output
    assert "Error: gate failed" in bad.output
    assert "x RMSE [um]" in bad.output  # the table comes first
    assert json.loads((tmp_path / "s.json").read_text())["gate"]["passed"] is False
    good = _run([*base, "--fail-above-um", f"{worst * 1.001:.6f}"])
    assert good.exit_code == 0, good.output
    assert "passed" in good.output


def test_gate_needs_a_reference(data, tmp_path):
    res = _run(["report", data / "traj.parquet", "-o", tmp_path / "r.parquet", "--fail-above-um", "10"])
    assert res.exit_code == 1
    assert "Error: --fail-above-um gates the accuracy, which needs a reference" in res.output


def test_no_reference_says_so(data, tmp_path):
    res = _run(["report", data / "traj.parquet", "-o", tmp_path / "r.parquet"])
    assert res.exit_code == 0, res.output
    assert "accuracy needs a reference (--reference LOG.parquet)" in res.output
    assert "NIS ratio" in res.output


def test_bad_inputs_are_errors(data, tmp_path):
    res = _run(["report", tmp_path / "missing.parquet", "-o", tmp_path / "r.parquet"])
    assert res.exit_code == 1
    assert "missing.parquet: no such file" in res.output
    res = _run(["report", data / "traj.parquet", "-o", data / "traj.parquet"])
    assert res.exit_code == 1 and "would overwrite the input" in res.output
    res = _run(["report", data / "traj.parquet", "-o", tmp_path / "r.parquet", "--json", "-", "--mcap", "-"])
    assert res.exit_code == 2


def test_mcap_to_a_pipe(data, tmp_path):
    from mcap.reader import make_reader

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "magpipe",
            "report",
            str(data / "traj.parquet"),
            "--reference",
            str(data / "log.parquet"),
            "-o",
            str(tmp_path / "r.parquet"),
            "--mcap",
            "-",
        ],
        capture_output=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr.decode()
    assert b"x RMSE [um]" in proc.stderr  # the table moves to stderr
    reader = make_reader(io.BytesIO(proc.stdout))
    summ = reader.get_summary()
    assert {c.topic for c in summ.channels.values()} == {
        "/pose/reference",
        "/pose/estimate",
        "/error",
        "/residual",
        "/raw",
    }
    assert sum(summ.statistics.channel_message_counts.values()) == 5 * 200  # 1 s at 200 Hz


def _edit_copy(src, dst, edit):
    """Copy a trajectory Parquet with ``edit(columns)`` applied, keeping its magpipe metadata."""
    pf = pq.ParquetFile(src)
    tab = pf.read()
    cols = {n: tab.column(n).to_numpy().copy() for n in tab.column_names}
    edit(cols)
    footer = {k: v for k, v in pf.metadata.metadata.items() if k == b"magpipe.footer"}
    meta = {**tab.schema.metadata, **footer}
    pq.write_table(pa.table(cols).replace_schema_metadata(meta), dst)


def _outside_map_run(cols):
    """Flag two spans outside the maps (with a 250 um x error there), some invalid samples, other bits."""
    for a, b in ((100, 160), (500, 540)):
        cols["flags"][a:b] |= OUTSIDE_MAP
        cols["x_mm"][a:b] += 0.25
    cols["valid"][120:126] = False  # invalid inside a flagged span: in neither subset
    cols["valid"][300:305] = False
    cols["flags"][600:620] |= 1 | 16  # other flags leave a sample inside the maps
    cols["flags"][700:706] |= OUTSIDE_MAP
    cols["valid"][700:706] = False  # flagged but invalid: not counted


def _standstill(r, speed=0.2, min_samples=50):
    """Standstill segments of the reference, computed here (speed below 0.2 mm/s, >= 50 samples)."""
    still = np.concatenate(
        [[0], np.hypot(np.diff(r["x_mm"]), np.diff(r["y_mm"])) / np.diff(r["t_s"]) < speed, [0]]
    )
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    return [(a, b + 1) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a + 1 >= min_samples]


def _pooled(e, sel, segs):
    ss = sum(np.sum((e[a:b][sel[a:b]] - e[a:b][sel[a:b]].mean()) ** 2) for a, b in segs)
    return np.sqrt(ss / sum(sel[a:b].sum() - 1 for a, b in segs))


def _fisher_rms_um(model, r, sel, noise_v):
    """RMS Cramer-Rao std of x, y (um) over the samples ``sel``, from the model's Jacobian."""
    _, jac = model.predict(r["x_mm"][sel], r["y_mm"][sel], r["theta_rad"][sel])
    j = jac[:, :, :2]
    cov = np.linalg.inv(np.einsum("nci,ncj->nij", j, j) / noise_v**2)
    return np.sqrt(np.mean(np.diagonal(cov, axis1=1, axis2=2), axis=0)) * 1e3


def _table(tab):
    return {n: tab.column(n).to_numpy() for n in tab.column_names}


def test_inside_maps_metrics_beside_the_full_run(data, tmp_path):
    flagged = tmp_path / "fieldcal.parquet"
    _edit_copy(data / "traj.parquet", flagged, _outside_map_run)
    args = [
        "report",
        flagged,
        data / "traj.parquet",
        "--reference",
        data / "log.parquet",
        "--noise-mv",
        "1",
        "-o",
        tmp_path / "r.parquet",
        "--json",
        tmp_path / "s.json",
    ]
    res = _run(args)
    assert res.exit_code == 0, res.output
    t, r = _table(pq.read_table(flagged)), _table(pq.read_table(data / "log.parquet"))
    assert np.array_equal(t["t_s"], r["t_s"])
    v = t["valid"]
    inside = v & ((t["flags"] & OUTSIDE_MAP) == 0)
    assert inside.sum() == v.sum() - 60 - 40 + 6  # two spans out, 6 of them already invalid
    doc = json.loads((tmp_path / "s.json").read_text())
    validate(doc, "summary", "s.json")
    acc = doc["runs"][0]["accuracy"]
    sub = acc["inside_maps"]
    assert sub["samples"] == inside.sum()
    assert sub["share"] == pytest.approx(inside.sum() / v.sum(), rel=1e-12)
    assert "flag 8" in sub["subset"]
    model = load_model(data / "model.json")
    b_in, b_all = _fisher_rms_um(model, r, inside, 1e-3), _fisher_rms_um(model, r, v, 1e-3)
    segs = _standstill(r)
    assert segs
    for k, (ax, col) in enumerate((("x", "x_mm"), ("y", "y_mm"))):
        e = (t[col] - r[col]) * 1e3
        for got, sel, b in ((sub[ax], inside, b_in[k]), (acc[ax], v, b_all[k])):
            a = np.abs(e[sel])
            assert got["rmse"] == pytest.approx(np.sqrt(np.mean(e[sel] ** 2)), rel=1e-12)
            assert got["mean"] == pytest.approx(np.mean(e[sel]), rel=1e-9, abs=1e-12)
            assert got["max"] == pytest.approx(a.max(), rel=1e-12)
            assert got["p95"] == pytest.approx(np.percentile(a, 95), rel=1e-12)
            assert got["p99"] == pytest.approx(np.percentile(a, 99), rel=1e-12)
            assert got["resolution"] == pytest.approx(_pooled(e, sel, segs), rel=1e-9)
            assert got["crlb_rms"] == pytest.approx(b, rel=1e-9)
            assert got["efficiency"] == pytest.approx(got["rmse"] / b, rel=1e-9)
    assert acc["x"]["max"] > sub["x"]["max"] + 150  # the outside samples dominate the full run
    assert acc["x"]["rmse"] > 2 * sub["x"]["rmse"]
    assert "inside_maps" not in doc["runs"][1]["accuracy"]  # the unflagged run: no sub-block
    # the text table: the subset in one line, then its rows; '-' for the run without one
    lines = res.output.splitlines()
    head = [i for i, ln in enumerate(lines) if ln.startswith("accuracy inside the field maps:")]
    assert len(head) == 1 and "flag 8" in lines[head[0]]
    share = lines[head[0] + 1].split()
    assert share[-3:] == [f"{100 * inside.sum() / v.sum():.2f}", "%", "-"]
    rmse = [ln for ln in lines[head[0] :] if ln.strip().startswith("x RMSE [um]")][0].split()
    assert float(rmse[-2]) == pytest.approx(sub["x"]["rmse"], abs=0.01) and rmse[-1] == "-"
    # REPORT.parquet: the metrics table holds the sub-block's numbers, in their units
    meta = json.loads(pq.ParquetFile(tmp_path / "r.parquet").metadata.metadata[b"magpipe"])
    validate(meta, "report", "r.parquet")
    rows = {(m["run"], m["metric"]): m for m in meta["metrics"]}
    assert rows[(0, "accuracy.inside_maps.x.rmse")]["value"] == sub["x"]["rmse"]
    assert rows[(0, "accuracy.inside_maps.y.crlb_rms")]["unit"] == "um"
    assert rows[(0, "accuracy.inside_maps.x.efficiency")]["unit"] == "1"
    assert rows[(0, "accuracy.inside_maps.share")]["value"] == sub["share"]
    assert rows[(0, "accuracy.x.rmse")]["value"] == acc["x"]["rmse"]
    assert not any(run == 1 and "inside_maps" in m for run, m in rows)
    # the gate keeps gating the full run: the inside maps would pass, the run does not
    thr = max(sub["x"]["max"], sub["y"]["max"], doc["runs"][1]["accuracy"]["x"]["max"]) + 10
    assert acc["x"]["max"] > thr
    bad = _run([*args, "--fail-above-um", f"{thr:.6f}"])
    assert bad.exit_code == 3, bad.output
    gate = json.loads((tmp_path / "s.json").read_text())["gate"]
    fails = {(f["run"], f["axis"]): f["value_um"] for f in gate["failures"]}
    assert fails[(0, "x")] == acc["x"]["max"]
    assert set(fails) == {
        (d["run"], ax) for d in doc["runs"] for ax in "xy" if d["accuracy"][ax]["max"] > thr
    }


def test_no_inside_maps_block_without_flagged_valid_samples(data, tmp_path):
    t = _table(pq.read_table(data / "traj.parquet"))
    assert not (t["flags"] & OUTSIDE_MAP).any()

    def invalid_only(cols):
        cols["valid"][200:210] = False
        cols["flags"][200:210] |= OUTSIDE_MAP

    _edit_copy(data / "traj.parquet", tmp_path / "invalid.parquet", invalid_only)
    _edit_copy(data / "traj.parquet", tmp_path / "noflags.parquet", lambda c: c.pop("flags"))
    runs = [data / "traj.parquet", tmp_path / "invalid.parquet", tmp_path / "noflags.parquet"]
    res = _run(
        [
            "report",
            *runs,
            "--reference",
            data / "log.parquet",
            "-o",
            tmp_path / "r.parquet",
            "--json",
            tmp_path / "s.json",
        ]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "s.json").read_text())
    assert all("inside_maps" not in run["accuracy"] for run in doc["runs"])
    assert "inside the field maps" not in res.output and "share of the valid" not in res.output
    meta = json.loads(pq.ParquetFile(tmp_path / "r.parquet").metadata.metadata[b"magpipe"])
    assert not any("inside_maps" in m["metric"] for m in meta["metrics"])
    assert doc["runs"][2]["accuracy"]["x"] == doc["runs"][0]["accuracy"]["x"]


def test_layout_check_and_report_registered():
    assert {"report", "layout-check"} <= set(main.commands)
