"""`magpipe report` as users meet it: exit codes, the gate, the table, `--mcap -` to a pipe."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.estimate import estimate
from magpipe.fit import fit_log
from magpipe.simulate import simulate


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


def test_layout_check_and_report_registered():
    assert {"report", "layout-check"} <= set(main.commands)


def test_every_command_has_help_text():
    runner = CliRunner()
    for name, cmd in main.commands.items():
        assert cmd.help and cmd.help.strip(), f"command {name} has no help text"
        res = runner.invoke(main, [name, "--help"])
        assert res.exit_code == 0 and "Usage:" in res.output, name


def test_report_options_have_help_text():
    import click

    for name in ("report", "layout-check"):
        for p in main.commands[name].params:
            if isinstance(p, click.Option):
                assert p.help, f"{name} {p.opts[0]} has no help text"
