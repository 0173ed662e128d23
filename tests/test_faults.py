"""Faults in the data: dropouts, spikes, stuck channels, blackouts; and killed runs."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.estimate import estimate, estimate_log
from magpipe.field.model import load_model
from magpipe.io.log import read_log, write_log
from magpipe.io.table import read_columns
from magpipe.simulate import simulate

SOLVERS = ["nls", "glsdc", "ekf", "ukf"]


@pytest.fixture(scope="module")
def faulty(tmp_path_factory, model_path):
    """A zigzag with a 0.5 s dropout of A_x, +-0.5 V spikes on B_y, a stuck C_x, a blackout."""
    d = tmp_path_factory.mktemp("faults")
    clean = d / "clean.parquet"
    simulate("kawato3", clean, trajectory="zigzag", duration_s=8, rate_hz=800, seed=31)
    lg = read_log(clean)
    rng = np.random.default_rng(5)
    v = lg.readings_v
    n = len(lg)
    drop = (lg.t_s >= 2.0) & (lg.t_s < 2.5)
    v[drop, 0] = np.nan
    spikes = rng.choice(np.flatnonzero(~drop), size=60, replace=False)
    v[spikes, 3] += rng.choice([-0.5, 0.5], size=60)
    stuck = (lg.t_s >= 4.0) & (lg.t_s < 5.0)
    v[stuck, 4] = 2.5  # at the rail
    black = (lg.t_s >= 6.0) & (lg.t_s < 6.05)
    v[black] = np.nan
    write_log(d / "faulty.parquet", lg)
    return {
        "log": lg,
        "path": d / "faulty.parquet",
        "drop": drop,
        "spikes": spikes,
        "stuck": stuck,
        "black": black,
        "n": n,
    }


@pytest.mark.parametrize("solver", SOLVERS)
def test_faults_do_not_break_any_solver(solver, faulty, model_path):
    lg, model = faulty["log"], load_model(model_path)
    tr = estimate_log(lg, model, solver)
    valid = tr["valid"]
    # never a NaN pose marked valid
    assert np.all(np.isfinite(tr["x_mm"][valid])) and np.all(np.isfinite(tr["y_mm"][valid]))
    # during the blackout nothing can be measured
    assert not valid[faulty["black"]].any()
    err = np.hypot(tr["x_mm"] - lg.reference["x_mm"], tr["y_mm"] - lg.reference["y_mm"])
    bound = rms_bound(crlb_std(model, lg.reference["x_mm"], lg.reference["y_mm"]))
    after = lg.t_s > 6.5
    # back within the no-fault bound after recovery, periods still right
    rmse_after = np.sqrt(np.mean(err[after & valid] ** 2))
    assert rmse_after < 1.3 * np.hypot(*bound)
    assert err[after].max() < 0.2
    assert valid[after].mean() > 0.99
    np.testing.assert_array_equal(tr["periods_x"][after & valid], np.floor(tr["x_mm"][after & valid] / 50.8))
    # spikes were caught as outliers on B_y
    rejected = tr.meta["stats"]["rejected"]
    assert 0.8 * len(faulty["spikes"]) <= rejected["B_y"] <= 1.5 * len(faulty["spikes"])
    # the stuck channel was excluded and named
    assert tr.meta["stats"]["stuck_excluded"]["C_x"] >= faulty["stuck"].sum() - 64
    assert any("channel C_x is stuck at 2.5 V" in w for w in tr.meta["stats"]["warnings"])


def test_estimate_cli_warns_about_a_stuck_channel(faulty, model_path, tmp_path):
    from click.testing import CliRunner

    from magpipe.cli import main

    out = tmp_path / "t.parquet"
    r = CliRunner().invoke(
        main, ["estimate", str(faulty["path"]), "--model", str(model_path), "-o", str(out)]
    )
    assert r.exit_code == 0, r.output
    assert "warning: channel C_x is stuck at 2.5 V" in r.stderr
    cols, meta = read_columns(out, ["valid"])
    assert meta["stats"]["rejected"]["B_y"] > 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_killing_estimate_leaves_the_earlier_output_intact(sig, model_path, tmp_path):
    log = tmp_path / "long.parquet"
    simulate("kawato3", log, trajectory="zigzag", duration_s=400, rate_hz=2000, seed=3)
    out = tmp_path / "traj.parquet"
    out.write_bytes(b"earlier output")
    cmd = [
        sys.executable,
        "-m",
        "magpipe",
        "estimate",
        str(log),
        "--model",
        str(model_path),
        "--solver",
        "glsdc",
        "--batch-rows",
        "20000",
        "-o",
        str(out),
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # wait until the run is writing its temp file, then kill it
    deadline = time.time() + 60
    while time.time() < deadline and not any(f.name.startswith(".magpipe-") for f in tmp_path.iterdir()):
        time.sleep(0.05)
    time.sleep(0.3)
    assert p.poll() is None, "the run finished before it could be killed"
    os.kill(p.pid, sig)
    p.wait(timeout=30)
    assert p.returncode != 0
    assert out.read_bytes() == b"earlier output"
    leftovers = [f.name for f in tmp_path.iterdir() if f.name.startswith(".magpipe-")]
    if sig == signal.SIGTERM:
        assert leftovers == []  # unwound: the temp file is gone too


def test_a_model_for_other_channels_is_refused_cleanly(tmp_path, model_path):
    from click.testing import CliRunner

    from magpipe.cli import main

    log = tmp_path / "lin.parquet"
    simulate("linear4", log, trajectory="standstill", duration_s=0.2, seed=1)
    r = CliRunner().invoke(
        main, ["estimate", str(log), "--model", str(model_path), "-o", str(tmp_path / "t.parquet")]
    )
    assert r.exit_code == 1
    assert r.stderr.count("\n") == 1 and "fitted for layout kawato3" in r.stderr
    assert not (tmp_path / "t.parquet").exists()
    _ = estimate  # the library call behind the command
