"""Options and inputs that cannot be right, and runs that went wrong, through the CLI (issue 14)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.io.table import read_meta
from magpipe.simulate import simulate


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 1 s zigzag log and its model; a rotating log; a log at a quarter of the amplitude."""
    d = tmp_path_factory.mktemp("options")
    simulate("kawato3", d / "z.parquet", trajectory="zigzag", duration_s=1.0, rate_hz=800, seed=5)
    fit_log(d / "z.parquet", "separable", (1, 5)).model.save(d / "m.json")
    simulate("kawato3", d / "rot.parquet", trajectory="rotation", duration_s=1.0, rate_hz=800, seed=6)
    simulate("kawato3", d / "weak.parquet", duration_s=1.0, rate_hz=800, seed=7, amplitude_v=0.1)
    return d


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["estimate", "{d}/z.parquet", "--model", "{d}/m.json", "--batch-rows", "0"],
            "'--batch-rows': 0 is not",
        ),
        (
            ["estimate", "{d}/z.parquet", "--model", "{d}/m.json", "--accel-std", "nan"],
            "'nan' is not a finite",
        ),
        (["estimate", "{d}/z.parquet", "--model", "{d}/m.json", "--gap-mm", "-3"], "'--gap-mm': -3.0 is not"),
        (["estimate", "{d}/z.parquet", "--model", "{d}/m.json", "--huber", "-1"], "'--huber': -1.0 is not"),
        (["estimate", "{d}/z.parquet", "--model", "{d}/m.json", "--min-valid", "1.5"], "'--min-valid'"),
        (["unwrap", "{d}/z.parquet", "--pitch-mm", "0"], "'--pitch-mm': 0.0 is not in the range x>0"),
        (["simulate", "--rate", "inf"], "'--rate': 'inf' is not a finite number"),
        (["ingest", "{d}/z.parquet", "--layout", "kawato3", "--scale", "0"], "'--scale': '0' must not be 0"),
        (["report", "{d}/z.parquet", "--fail-above-um", "-1"], "'--fail-above-um'"),
    ],
)
def test_impossible_options_are_usage_errors(files, tmp_path, args, message, cli):
    out = tmp_path / "out.parquet"
    r = cli(*[a.format(d=files) for a in args], "-o", out)
    assert r.exit_code == 2, r.output
    assert message in r.stderr
    assert not out.exists()


def test_verbose_after_the_subcommand(files, tmp_path, cli):
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"PAR1 not parquet")
    quiet = cli("fit", bad, "-o", tmp_path / "m.json")
    loud = cli("fit", bad, "-o", tmp_path / "m.json", "-v")
    assert quiet.exit_code == loud.exit_code == 1
    assert "Traceback" not in quiet.stderr and "Traceback" in loud.stderr


@pytest.mark.parametrize(
    ("kind", "edit", "field"),
    [
        (
            "model",
            lambda d: d["coefficients_v"]["B"]["y"].__setitem__(2, float("nan")),
            "coefficients_v.B.y[2]",
        ),
        ("model", lambda d: d["noise_v"].__setitem__("A_x", float("inf")), "noise_v.A_x"),
        (
            "layout",
            lambda d: d["layout"]["sensors"][1].__setitem__("x_mm", float("nan")),
            "layout.sensors[1].x_mm",
        ),
    ],
)
def test_non_finite_numbers_in_a_model_are_refused(files, tmp_path, kind, edit, field, cli):
    doc = json.loads((files / "m.json").read_text())
    edit(doc)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))  # Python writes NaN and Infinity, which json reads back
    r = cli("estimate", files / "z.parquet", "--model", bad, "-o", tmp_path / "t.parquet")
    assert r.exit_code == 1
    assert r.stderr.startswith(f"Error: {bad}")
    assert f"{field}: expected a finite number; got " in r.stderr
    assert not (tmp_path / "t.parquet").exists()


def test_layout_file_with_nan_is_refused(files, tmp_path, cli):
    doc = json.loads((files / "m.json").read_text())["layout"]
    doc["pitch_mm"] = float("nan")
    lay = tmp_path / "lay.json"
    lay.write_text(json.dumps(doc))
    r = cli("simulate", "--layout", lay, "--duration", 1, "-o", tmp_path / "z.parquet")
    assert r.exit_code == 1
    assert r.stderr == f"Error: {lay}: pitch_mm: expected a finite number; got nan\n"


def test_min_valid_gate_writes_the_output_and_exits_3(files, tmp_path, cli):
    out = tmp_path / "t.parquet"
    r = cli("estimate", files / "weak.parquet", "--model", files / "m.json", "-o", out)
    assert r.exit_code == 3, r.output
    assert "samples valid" in r.stderr and "below --min-valid 0.5" in r.stderr
    assert out.exists()
    r = cli("estimate", files / "weak.parquet", "--model", files / "m.json", "--min-valid", 0, "-o", out)
    assert r.exit_code == 0


def test_reacquisition_warning_names_the_likely_cause(files, tmp_path, cli):
    out = tmp_path / "t.parquet"
    r = cli("estimate", files / "rot.parquet", "--model", files / "m.json", "--min-valid", 0, "-o", out)
    assert r.exit_code == 0
    line = next(x for x in r.stderr.splitlines() if x.startswith("warning:") and "re-acquired" in x)
    assert "likely causes: the stage rotates but --dof 2 holds theta (try --dof 3)" in line
    meta = read_meta(out)
    stats = meta["stats"]["events"]
    assert stats["reacquired"] + stats["lost_lock"] > 0.05 * meta["stats"]["samples"]
    # a clean run says nothing
    r = cli("estimate", files / "z.parquet", "--model", files / "m.json", "-o", out)
    assert r.exit_code == 0 and "re-acquired" not in r.stderr


def test_epoch_timestamps_keep_their_precision(tmp_path, cli):
    t0 = 1_700_000_000_000_000_000  # ns since 1970
    t_ns = t0 + np.arange(400) * 1_250_000
    t_ns[200:] += 5_000_000  # one gap of 5 ms more
    rng = np.random.default_rng(2)
    lines = ["time,A_x,A_y,B_x,B_y,C_x,C_y"]
    lines += [f"{t}," + ",".join(f"{v:.6f}" for v in rng.normal(0, 0.3, 6)) for t in t_ns]
    raw = tmp_path / "epoch.csv"
    raw.write_text("\n".join(lines) + "\n")
    out = tmp_path / "log.parquet"
    r = cli("ingest", raw, "--layout", "kawato3", "--time-unit", "ns", "-o", out)
    assert r.exit_code == 0, r.output
    log = read_log(out)
    assert log.meta["epoch_offset_s"] == 1_700_000_000
    np.testing.assert_array_equal(log.t_s, (t_ns - t0) / 1e9)  # to the nanosecond
    assert "into " + str(out) + ": 0.50375 s at " in r.stderr
    assert "t_s is relative to epoch 1700000000 s (2023-11-14T22:13:20Z" in r.stderr
    assert "largest gap 6.25 ms, 1 gap over 2 intervals" in r.stderr
    assert "interval 1.25 ms (median), jitter " in r.stderr


def test_fit_refusal_says_what_is_missing(tmp_path, cli):
    log = tmp_path / "z.parquet"
    assert cli("simulate", "--trajectory", "zigzag", "--duration", 4, "-o", log).exit_code == 0
    r = cli("fit", log, "--terms", "full", "--harmonics", "1,3,5,7,9", "-o", tmp_path / "m.json")
    assert r.exit_code == 1
    assert "(full basis, harmonics 1,3,5,7,9; condition number" in r.stderr
    assert "covers 101.6 x 101.6 mm, but harmonic 9 is only determined by samples less than" in r.stderr
    assert "pitch/(2 x 9) = 2.8 mm apart" in r.stderr
    assert "at least one pitch" not in r.stderr  # it covered two
    short = tmp_path / "s.parquet"
    assert cli("simulate", "--trajectory", "standstill", "--duration", 1, "-o", short).exit_code == 0
    r = cli("fit", short, "-o", tmp_path / "m.json")
    assert r.exit_code == 1 and "less than one pitch (50.8 mm) in each direction" in r.stderr
