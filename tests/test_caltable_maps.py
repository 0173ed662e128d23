"""The 2D table computed from field maps (``calibrate --surface maps``), through the CLI.

The truth here is a field-mapped model: a Fourier field plus a smooth world-fixed error
(every sensor over the same magnets), the readings of a held-out run are that model's at
the simulated poses plus 1 mV of noise, and the runs are estimated with the Fourier model
alone.  The table must take the run to the Cramér-Rao bound of that noise, checked against
the simulated poses.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.crlb import crlb_std, rms_bound
from magpipe.field.model import ResidualMap, load_model
from magpipe.io.log import write_log
from magpipe.io.table import open_table, read_columns
from magpipe.layout import load_layout
from magpipe.simulate import default_truth_model

NOISE_V = 1e-3


def _run(*args, code=0):
    res = CliRunner().invoke(main, [str(a) for a in args])
    assert res.exit_code == code, res.output
    return res.output


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal_maps")
    lay = load_layout("kawato3")
    # the Fourier model alone, its noise what a fit would leave: the maps' field error
    plain = default_truth_model(lay)
    plain = replace(plain, noise_v=np.full(len(lay.channels), 0.008))
    rng = np.random.default_rng(4)
    # knots 2 mm apart, each sensor's from where it lies with the platen at (-30, -30) mm: the
    # maps hold at platen positions x, y in [-30, 96] mm (theta = 0); about 7 mV rms
    g = rng.standard_normal((len(lay.sensors), 3, 64, 64)) * 0.012
    origin = np.array([[s.x_mm - 30.0, s.y_mm - 30.0] for s in lay.sensors])
    rm = ResidualMap(2.0, origin, g, {})
    mapped = replace(plain, residual_map=rm, noise_v=np.full(len(lay.channels), NOISE_V))
    plain.save(d / "plain.json")
    mapped.save(d / "mapped.json")
    # a held-out run: a slow Lissajous inside the maps, theta = 0
    t = np.arange(0.0, 6.0, 1 / 800)
    x = 30.0 + 14.0 * np.sin(2 * np.pi * t / 6.0)
    y = 28.0 + 12.0 * np.sin(2 * np.pi * t / 2.1)
    h, _ = mapped.predict(x, y, 0.0)
    v = h + rng.normal(scale=NOISE_V, size=h.shape)
    write_log(d / "run.parquet", t, v, lay, {"x_mm": x, "y_mm": y, "theta_rad": np.zeros_like(t)})
    _run(
        "estimate", d / "run.parquet", "--model", d / "plain.json", "--solver", "nls",
        "--start-x-mm", x[0], "--start-y-mm", y[0], "-o", d / "run_nls.parquet",
    )  # fmt: skip
    bound = rms_bound(crlb_std(mapped, x, y, 0.0, dof=2, noise_v=NOISE_V))[:2]
    return {"dir": d, "x": x, "y": y, "bound": bound, "mapped": mapped, "layout": lay}


def _rmse(traj, s):
    tr, _ = read_columns(traj, ["x_mm", "y_mm", "valid", "flags"])
    ex, ey = tr["x_mm"] - s["x"], tr["y_mm"] - s["y"]
    v = tr["valid"].astype(bool)
    return np.array([np.sqrt(np.mean(ex[v] ** 2)), np.sqrt(np.mean(ey[v] ** 2))]), v, tr["flags"]


def test_the_table_from_maps_takes_a_run_to_the_bound(setup, tmp_path):
    d = setup["dir"]
    said = _run(
        "calibrate", "--surface", "maps", "--maps", d / "mapped.json", "--model", d / "plain.json",
        "--cell-mm", 0.25, "-o", tmp_path / "tab.parquet",
    )  # fmt: skip
    assert "computed from field maps" in said
    meta = open_table(tmp_path / "tab.parquet")[1]
    assert meta["built_from"]["model_fingerprint"] == load_model(d / "plain.json").fingerprint()
    assert meta["built_from"]["maps"]["fingerprint"] == setup["mapped"].fingerprint()
    _run(
        "apply-cal",
        d / "run_nls.parquet",
        "--caltable",
        tmp_path / "tab.parquet",
        "-o",
        tmp_path / "cor.parquet",
    )
    before, v0, _ = _rmse(d / "run_nls.parquet", setup)
    after, v1, _ = _rmse(tmp_path / "cor.parquet", setup)
    bound = setup["bound"]
    print(f"bound {1e3 * bound} um, before {1e3 * before} um, after {1e3 * after} um")
    assert v0.all() and v1.all()
    assert np.all(before > 4.0 * bound)  # the field error the maps hold
    assert np.all(after < 1.25 * bound)


def test_cells_off_the_maps_are_empty_and_say_so(setup, tmp_path):
    """The maps hold the platen in [-30, 96] mm: the table's grid lies there and no farther,
    and a sample beyond it is outside the table (flag 64, no correction), never extrapolated."""
    d = setup["dir"]
    _run(
        "calibrate", "--surface", "maps", "--maps", d / "mapped.json", "--model", d / "plain.json",
        "--cell-mm", 0.5, "-o", tmp_path / "tab.parquet",
    )  # fmt: skip
    from magpipe.caltable import load_caltable

    tab = load_caltable(tmp_path / "tab.parquet")
    lo = tab.origin_mm
    hi = tab.origin_mm + np.asarray(tab.shape) * tab.step_mm
    assert np.all(lo >= -30.0 - 0.5) and np.all(lo < -30.0 + 8.0)  # a cubic map's first knots: no data
    assert np.all(hi <= 96.0 + 0.5) and np.all(hi > 96.0 - 8.0)
    assert np.isfinite(tab.err["x"]).mean() > 0.9
    corr, inside = tab.correction(np.array([hi[0] + 3.0, 30.0]), np.array([30.0, 30.0]))
    assert not inside[0] and inside[1] and np.all(np.isfinite(corr[1]))


def test_surface_maps_refuses_what_it_cannot_use(setup, tmp_path):
    d = setup["dir"]
    out = tmp_path / "tab.parquet"
    said = _run("calibrate", "--surface", "maps", "--model", d / "plain.json", "-o", out, code=2)
    assert "--maps" in said
    said = _run(
        "calibrate",
        "--surface",
        "maps",
        "--maps",
        d / "plain.json",
        "--model",
        d / "plain.json",
        "-o",
        out,
        code=1,
    )
    assert "no residual maps" in said and len(said.strip().splitlines()) == 1
    said = _run(
        "calibrate", d / "run_nls.parquet", "--surface", "maps", "--maps", d / "mapped.json",
        "--model", d / "plain.json", "-o", out, code=2,
    )  # fmt: skip
    assert "takes no run" in said
    assert not out.exists()
    doc = json.loads((d / "mapped.json").read_text())
    assert "residual_map" in doc  # the input is untouched
