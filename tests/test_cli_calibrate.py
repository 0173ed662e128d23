"""`magpipe calibrate` and `magpipe apply-cal` as users meet them."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.estimate import estimate
from magpipe.field.model import load_model, model_fingerprint
from magpipe.fit import fit
from magpipe.io.table import read_columns, read_meta, write_table
from magpipe.simulate import simulate
from magpipe.solvers.base import SolverSettings

TRAJ_COLS = ["t_s", "x_mm", "y_mm", "theta_rad", "periods_x", "periods_y", "valid", "flags"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_calibrate")
    simulate("kawato3", d / "log.parquet", trajectory="raster", duration_s=60.0, seed=3)
    simulate("kawato3", d / "other_rate.parquet", trajectory="raster", duration_s=1.0, rate_hz=500.0, seed=3)
    fit(d / "log.parquet", d / "m.json")
    fit(d / "log.parquet", d / "m13.json", harmonics=(1, 3))
    st = SolverSettings(dof=3)
    estimate(d / "log.parquet", d / "m.json", d / "traj.parquet", "nls", st)
    estimate(d / "log.parquet", d / "m13.json", d / "traj13.parquet", "nls", st)
    return d


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _table(files, tmp_path, *extra):
    out = tmp_path / "cal.parquet"
    r = _run(
        "calibrate",
        files / "traj.parquet",
        "--reference",
        files / "log.parquet",
        "--cell-mm",
        "4",
        *extra,
        "-o",
        out,
    )
    assert r.exit_code == 0, r.output
    return out


def test_calibrate_and_apply_happy_path(files, tmp_path):
    r = _run(
        "calibrate",
        files / "traj.parquet",
        "--reference",
        files / "log.parquet",
        "--cell-mm",
        "4",
        "-o",
        tmp_path / "cal.parquet",
    )
    assert r.exit_code == 0, r.output
    assert r.output.startswith("lut: 27 x 27 cells of 4 mm, 48000 valid samples")
    assert f"-> {tmp_path / 'cal.parquet'}" in r.output
    meta = read_meta(tmp_path / "cal.parquet")
    assert meta["format"] == "magpipe.caltable/1"
    assert meta["quantities"] == ["x", "y", "theta"]
    assert meta["built_from"]["model_fingerprint"] == model_fingerprint(load_model(files / "m.json"))
    assert meta["built_from"]["solver"] == "nls" and meta["built_from"]["dof"] == 3
    r = _run(
        "apply-cal",
        files / "traj.parquet",
        "--caltable",
        tmp_path / "cal.parquet",
        "-o",
        tmp_path / "out.parquet",
    )
    assert r.exit_code == 0, r.output
    assert r.output.startswith("applied the table to 48000 samples: ")
    a, _ = read_columns(files / "traj.parquet", TRAJ_COLS)
    b, meta = read_columns(tmp_path / "out.parquet", TRAJ_COLS)
    assert meta["format"] == "magpipe.trajectory/1"
    assert meta["caltable"]["path"] == str(tmp_path / "cal.parquet")
    assert meta["caltable"]["applied"]["samples"] == 48000
    assert meta["stats"]["samples"] == 48000  # the estimate's own metadata is kept
    assert np.array_equal(a["t_s"], b["t_s"])
    moved = b["valid"] & (b["x_mm"] != a["x_mm"])
    assert moved.mean() > 0.9


def test_refuses_a_trajectory_of_another_model(files, tmp_path):
    cal = _table(files, tmp_path)
    out = tmp_path / "out.parquet"
    r = _run("apply-cal", files / "traj13.parquet", "--caltable", cal, "-o", out)
    assert r.exit_code == 1
    fp = model_fingerprint(load_model(files / "m.json"))
    fp13 = model_fingerprint(load_model(files / "m13.json"))
    assert r.output == (
        f"Error: {cal}: the table was built for model {fp} "
        f"({files / 'm.json'}); trajectory {files / 'traj13.parquet'} uses "
        f"model {fp13}: build a table for this model, or pass --force\n"
    )
    assert not out.exists()
    r = _run("apply-cal", files / "traj13.parquet", "--caltable", cal, "--force", "-o", out)
    assert r.exit_code == 0, r.output
    assert read_meta(out)["caltable"]["forced"] is True


def test_refuses_a_trajectory_already_corrected(files, tmp_path):
    cal = _table(files, tmp_path)
    assert (
        _run(
            "apply-cal", files / "traj.parquet", "--caltable", cal, "-o", tmp_path / "once.parquet"
        ).exit_code
        == 0
    )
    r = _run("apply-cal", tmp_path / "once.parquet", "--caltable", cal, "-o", tmp_path / "twice.parquet")
    assert r.exit_code == 1
    assert "is already corrected by" in r.output
    assert not (tmp_path / "twice.parquet").exists()


def _shifted(files, tmp_path, dx_mm):
    """The trajectory moved by dx_mm: beyond the table's edges."""
    cols, meta = read_columns(files / "traj.parquet", TRAJ_COLS)
    cols["x_mm"] = cols["x_mm"] + dx_mm
    write_table(tmp_path / "far.parquet", cols, meta)
    return tmp_path / "far.parquet", cols


def test_outside_policy(files, tmp_path):
    cal = _table(files, tmp_path, "--fill", "nearest")
    far, cols = _shifted(files, tmp_path, 500.0)
    r = _run("apply-cal", far, "--caltable", cal, "-o", tmp_path / "inv.parquet")
    assert r.exit_code == 0, r.output
    assert "48000 outside the table (48000 marked invalid), 0 valid" in r.output
    out, _ = read_columns(tmp_path / "inv.parquet", TRAJ_COLS)
    assert not out["valid"].any()
    assert np.all(out["flags"] & 64)
    assert np.array_equal(out["x_mm"], cols["x_mm"])  # not corrected, not extrapolated
    r = _run("apply-cal", far, "--caltable", cal, "--outside", "clamp", "-o", tmp_path / "clamp.parquet")
    assert r.exit_code == 0, r.output
    out, _ = read_columns(tmp_path / "clamp.parquet", TRAJ_COLS)
    assert np.array_equal(out["valid"], cols["valid"])
    assert np.all(out["flags"] & 64)
    # the table's own policy is the default
    cal2 = tmp_path / "cal_clamp.parquet"
    r = _run(
        "calibrate",
        files / "traj.parquet",
        "--reference",
        files / "log.parquet",
        "--cell-mm",
        "4",
        "--outside",
        "clamp",
        "--fill",
        "nearest",
        "-o",
        cal2,
    )
    assert r.exit_code == 0
    r = _run("apply-cal", far, "--caltable", cal2, "-o", tmp_path / "c2.parquet")
    assert "0 marked invalid" in r.output


def test_errors_leave_no_output(files, tmp_path):
    out = tmp_path / "cal.parquet"
    traj, log = files / "traj.parquet", files / "log.parquet"
    r = _run("calibrate", traj, "--reference", files / "other_rate.parquet", "-o", out)
    assert r.exit_code == 1
    assert r.output == (
        f"Error: {traj} row 2, column t_s: no reference sample at t_s = 0.00125 "
        f"in {files / 'other_rate.parquet'}; calibrate needs the log the "
        "trajectory was estimated from\n"
    )
    assert not out.exists()
    r = _run("calibrate", "--reference", log, "-o", out)
    assert r.exit_code == 2 and "calibrate --kind lut needs TRAJ" in r.output
    r = _run("calibrate", "--reference", log, "--kind", "field", "-o", out)
    assert r.exit_code == 2 and "calibrate --kind field needs --model" in r.output
    r = _run("calibrate", tmp_path / "nope.parquet", "--reference", log, "-o", out)
    assert r.exit_code == 1 and r.output == f"Error: {tmp_path / 'nope.parquet'}: no such file\n"
    r = _run("calibrate", traj, "--reference", log, "-o", traj)
    assert r.exit_code == 1 and "output would overwrite the input" in r.output
    r = _run("calibrate", traj, "--reference", log, "--cell-mm", "-1", "-o", out)
    assert r.exit_code == 2  # a usage error (issue 14): the library's own check stays for API callers
    assert "Invalid value for '--cell-mm': -1.0 is not in the range x>0." in r.output
    r = _run(
        "calibrate",
        traj,
        "--reference",
        log,
        "--smooth",
        "x",
        "--kind",
        "field",
        "--model",
        files / "m.json",
        "-o",
        out,
    )
    assert r.exit_code == 2 and "expected a number or auto" in r.output
    assert not out.exists()
    # a failed apply-cal keeps an older output intact
    old = tmp_path / "old.parquet"
    old.write_bytes(b"old")
    r = _run("apply-cal", traj, "--caltable", log, "-o", old)
    assert r.exit_code == 1
    assert r.output == f"Error: {log}: expected a magpipe.caltable/1 file; got magpipe.log/1\n"
    assert old.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["old.parquet"]  # no temp files left


def test_calibrate_field(files, tmp_path):
    out = tmp_path / "m2.json"
    r = _run(
        "calibrate",
        files / "traj.parquet",
        "--reference",
        files / "log.parquet",
        "--kind",
        "field",
        "--model",
        files / "m.json",
        "--map-step-mm",
        "4",
        "--smooth",
        "0.1",
        "-o",
        out,
    )
    assert r.exit_code == 0, r.output
    assert "field map: cubic B-spline, step 4 mm" in r.output
    assert "is not used" in r.output
    m = load_model(out)
    assert m.residual_map is not None and m.residual_map.info["smooth"]["A"] == 0.1
    r = _run(
        "calibrate",
        "--reference",
        files / "log.parquet",
        "--kind",
        "field",
        "--model",
        files / "m.json",
        "--map-step-mm",
        "0",
        "-o",
        tmp_path / "m3.json",
    )
    assert r.exit_code == 2
    assert "Invalid value for '--map-step-mm': must be a finite positive number; got '0'" in r.output
    assert not (tmp_path / "m3.json").exists()
