"""Field maps over a run with a hole: the cells far from every sample are flagged outside.

Through the CLI as a user runs it: ``simulate --field halbach`` (magnets 1 % / 1 deg /
0.05 mm, 2.5 mm gap, 1 mV noise) along a zigzag of passes 1 mm apart, two passes cut short
over 6 mm (the samples there dropped from the log: a hole 3 mm between the passes left),
``fit`` and ``calibrate --kind field --map-step-mm 1``; then ``estimate`` and ``report`` on a
held-out run standing still in the hole and on a point the passes covered.

The calibration holds out whole stretches of track (5 line spacings long) for its choices;
the maps' cells whose centres lie farther than 0.75 mm (0.3 gaps, 0.75 knots) from every
sample are stored as holes and the solvers flag a sensor there (bit 8, weighed as off its
map).  The run's truth (the trajectory made here) says where the hole is.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.field.basis import sensor_world_xy
from magpipe.flags import F_OUTSIDE_MAP
from magpipe.io.log import read_log, write_log

RATE_HZ = 300.0
ARRAY = (
    "--field halbach --gap-mm 2.5 --remanence-spread 0.01 --direction-error-deg 1 "
    "--magnet-pos-error-mm 0.05 --magnet-seed 7"
).split()
HOLE_X, HOLE_Y = (9.0, 15.0), (11.0, 13.0)  # the two passes at y 11.5, 12.5 dropped there
IN_HOLE, COVERED = (12.0, 12.0), (6.0, 6.0)


def _run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r


def _zigzag(path):
    """24 passes 1 mm apart (y = 0.5 .. 23.5 mm) over x 0 .. 24 mm, 0.5 s a pass."""
    t = np.arange(0.0, 12.0, 1 / RATE_HZ)
    line, frac = np.floor(2 * t), 2 * t - np.floor(2 * t)
    pd.DataFrame(
        {
            "t_s": t,
            "x_mm": 24.0 * np.where(line % 2 == 0, frac, 1 - frac),
            "y_mm": 0.5 + line,
            "theta_rad": 0.0 * t,
        }
    ).to_csv(path, index=False)


def _standstill(path):
    """2 s in the hole, then 2 s on a covered point (a 0.1 s move between)."""
    t = np.arange(0.0, 4.0, 1 / RATE_HZ)
    s = np.clip((t - 2.0) / 0.1, 0.0, 1.0)
    pd.DataFrame(
        {
            "t_s": t,
            "x_mm": IN_HOLE[0] + s * (COVERED[0] - IN_HOLE[0]),
            "y_mm": IN_HOLE[1] + s * (COVERED[1] - IN_HOLE[1]),
            "theta_rad": 0.0 * t,
        }
    ).to_csv(path, index=False)


@pytest.fixture(scope="module")
def holed(tmp_path_factory):
    d = tmp_path_factory.mktemp("holes")
    _zigzag(d / "zz.csv")
    _standstill(d / "still.csv")
    for name, seed in (("zz", 5), ("still", 6)):
        _run("simulate", "--trajectory", d / f"{name}.csv", "--pattern", "crossed", *ARRAY, "--noise-mv", 1,
             "--seed", seed, "-o", d / f"{name}_full.parquet")  # fmt: skip
    full = read_log(d / "zz_full.parquet")
    x, y = full.reference["x_mm"], full.reference["y_mm"]
    cut = (x > HOLE_X[0]) & (x < HOLE_X[1]) & (y > HOLE_Y[0]) & (y < HOLE_Y[1])
    assert 0 < cut.sum() < 0.05 * len(full)
    write_log(d / "zz.parquet", full.slice(np.flatnonzero(~cut)))
    _run("fit", d / "zz_full.parquet", "--terms", "full", "--harmonics", "1,3,5", "--gap-mm", 2.5,
         "-o", d / "model.json")  # fmt: skip
    cal = _run("calibrate", "--reference", d / "zz.parquet", "--kind", "field", "--model", d / "model.json",
               "--map-step-mm", 1, "-o", d / "cal.json")  # fmt: skip
    _run("estimate", d / "still_full.parquet", "--model", d / "cal.json", "--solver", "nls", "--dof", 2,
         "--start-x-mm", IN_HOLE[0], "--start-y-mm", IN_HOLE[1], "-o", d / "est.parquet")  # fmt: skip
    return {"dir": d, "stderr": cal.output, "doc": json.loads((d / "cal.json").read_text())}


def test_the_hole_is_flagged_in_the_model(holed):
    """Every sensor's map marks the cells of the hole, and only cells near it."""
    rm = holed["doc"]["residual_map"]
    info, step = rm["info"], rm["step_mm"]
    assert step == 1.0
    assert info["hole_distance_mm"] == pytest.approx(0.75)
    assert info["holdout_block_mm"] == pytest.approx(5 * 1.0, rel=0.1)  # 5 line spacings
    assert "flagged outside" in holed["stderr"]
    assert "passes lie at most 1.5 mm apart at every sensor" in holed["stderr"]
    lay = read_log(holed["dir"] / "zz.parquet").layout
    for s in lay.sensors:
        e = rm["sensors"][s.id]
        ij = np.asarray(e["holes"], float)
        assert len(ij) >= 4
        centres = np.asarray(e["origin_mm"]) + (ij + 0.5) * step  # world cell centres
        # the hole in the sensor's world frame (theta = 0: the platen's, shifted)
        (hx0, hy0), (hx1, hy1) = sensor_world_xy(
            np.array([[HOLE_X[0], HOLE_Y[0], 0.0], [HOLE_X[1], HOLE_Y[1], 0.0]]), s.x_mm, s.y_mm
        )
        assert np.all((centres[:, 0] > hx0) & (centres[:, 0] < hx1))
        assert np.all((centres[:, 1] > hy0) & (centres[:, 1] < hy1))
        assert info["coverage"][s.id]["hole_cells_flagged"] == len(ij)
    # the solvers' noise: every 5th sample held out, not the stretches (those cross the passes)
    for ch, v in holed["doc"]["noise_v"].items():
        assert v == pytest.approx(max(info["residual_rms_after_v"][ch], info["holdout_rows_rms_v"][ch]))
        assert info["holdout_rows_rms_v"][ch] < info["holdout_rms_v"][ch]


def test_estimates_in_the_hole_are_flagged_outside(holed):
    """Standing in the hole: flagged outside the maps; on the covered point: inside and on
    the truth within 5x the per-sample bound's scale (the flag changes nothing there)."""
    tr = pq.read_table(holed["dir"] / "est.parquet").to_pandas()
    ref = read_log(holed["dir"] / "still_full.parquet").reference
    t = tr["t_s"].to_numpy()
    out = (tr["flags"].to_numpy() & F_OUTSIDE_MAP) != 0
    valid = tr["valid"].to_numpy()
    in_hole, covered = (t > 0.1) & (t < 1.9), t > 2.3
    assert valid[in_hole].all() and valid[covered].all()
    assert out[in_hole].all()
    assert not out[covered].any()
    err = np.hypot(tr["x_mm"].to_numpy() - ref["x_mm"], tr["y_mm"].to_numpy() - ref["y_mm"])
    assert np.sqrt(np.mean(err[covered] ** 2)) < 0.010  # mm
