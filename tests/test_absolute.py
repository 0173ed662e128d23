"""Absolute position from the magnets' fingerprint (issue 13, item 6): ``estimate --absolute``.

Through the CLI as a user runs it, on the physical Halbach matrix with the issue's errors
(magnets 1 % / 1 deg / 0.05 mm; a head at +-20 mV, +-2 % gains, +-0.1 mm, axes up to 1 deg off
in and out of plane; 2.5 mm gap; 1 mV noise), both patterns: ``fit`` on a sparse raster over
3 x 3 pitches, ``calibrate --kind field`` on a dense one (lines 1 mm apart, 0.8 mm between
samples, 1-1.5 mm knots, a fixed smoothing: a few tens of seconds), then first samples anywhere
on the map with no hint, checked against the simulation's truth: the right pitch and twin on
>= 99 % of them and never a wrong fix accepted (the rest refused, with the reason).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from test_sensor_model_halbach import ARRAY, HEAD  # the magnets and head, 2.5 mm gap

from magpipe import absolute as A
from magpipe.cli import main
from magpipe.field.model import load_model
from magpipe.io.log import read_log

PITCH_MM = 50.8
AREA_MM = 1.5 * PITCH_MM  # first samples anywhere on the 3 x 3 pitches about the zero
HALF_MM = AREA_MM + 8.0  # the rasters overshoot them by 8 mm (a map's last knots are its worst)
N_FIRST = 300  # first samples drawn uniformly over the 3 x 3 pitches
# knot spacing: the crossed matrix's twins (p/2, p/2) apart need the finer maps (with 1.5 mm
# knots 98.4 % of 500 first samples came out right, 1.6 % refused; with 1 mm 99.4 %)
STEP_MM = {"superposed": 1.5, "crossed": 1.0}


def _run(*args, code=0):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == code, r.output
    return r


def _raster(path, spacing_mm, speed_mm_s, rate_hz):
    """A serpentine raster over +-HALF_MM in x and y, lines ``spacing_mm`` apart, theta 0."""
    n_lines = int(round(2 * HALF_MM / spacing_mm)) + 1
    t_line = 2 * HALF_MM / speed_mm_s
    t = np.arange(0.0, n_lines * t_line, 1 / rate_hz)
    line = np.minimum(np.floor(t / t_line), n_lines - 1)
    frac = t / t_line - line
    pd.DataFrame(
        {
            "t_s": t,
            "x_mm": -HALF_MM + 2 * HALF_MM * np.where(line % 2 == 0, frac, 1 - frac),
            "y_mm": -HALF_MM + spacing_mm * (line + frac),
        }
    ).to_csv(path, index=False)


def _circle(path, x0, y0, turn_deg=0.0, rate_hz=200.0):
    """2 s about a 3 mm circle from (x0, y0), the heading turning by +-turn_deg."""
    t = np.arange(0.0, 2.0, 1 / rate_hz)
    w = np.pi * t
    pd.DataFrame(
        {
            "t_s": t,
            "x_mm": x0 + 3 * np.sin(w),
            "y_mm": y0 + 3 * (1 - np.cos(w)),
            "theta_rad": np.deg2rad(turn_deg) * np.sin(w),
        }
    ).to_csv(path, index=False)


def _simulate(d, name, traj, pattern, seed):
    out = d / f"{name}.parquet"
    _run("simulate", "--trajectory", traj, "--pattern", pattern, *ARRAY, *HEAD, "--seed", seed, "-o", out)
    return out


def _far(d, pattern):
    """The held-out run from (55, -48) mm, two pitches from the zero (simulated once)."""
    log = d / "far.parquet"
    if not log.exists():
        _circle(d / "far.csv", 55.0, -48.0)
        _simulate(d, "far", d / "far.csv", pattern, 21)
    return log


@pytest.fixture(scope="module", params=["superposed", "crossed"])
def mapped(request, tmp_path_factory):
    """(folder, pattern, the base model, the calibrated model) of a 3 x 3-pitch map."""
    p = request.param
    d = tmp_path_factory.mktemp(f"absolute_{p}")
    _raster(d / "sparse.csv", 2.0, 160.0, 100.0)  # 8100 samples: the Fourier model's fit
    _raster(d / "dense.csv", 1.0, 320.0, 400.0)  # 32k samples, 0.8 mm apart along 1 mm lines
    sparse = _simulate(d, "sparse", d / "sparse.csv", p, 5)
    dense = _simulate(d, "dense", d / "dense.csv", p, 6)
    base = d / "model.json"
    _run("fit", sparse, "--terms", "full", "--harmonics", "1,2,3,4,5,7,9", "-o", base)
    cal = d / "model_cal.json"
    _run(
        "calibrate", "--reference", dense, "--kind", "field", "--model", base,
        "--map-step-mm", STEP_MM[p], "--smooth", 0.001, "--min-count", 1, "-o", cal,
    )  # fmt: skip
    return d, p, base, cal


def test_first_samples_anywhere_on_the_map(mapped):
    # N_FIRST first samples uniformly over the 3 x 3 pitches, each acquired on its own as
    # `estimate --absolute` does (no hint): the right pitch and twin
    # on >= 99 %, and no wrong fix accepted
    d, p, _, cal = mapped
    model = load_model(cal)
    x0, x1, y0, y1 = A.mapped_box(model)
    assert x0 < -AREA_MM and x1 > AREA_MM and y0 < -AREA_MM and y1 > AREA_MM  # 3 x 3 pitches mapped
    rng = np.random.default_rng(17)
    pd.DataFrame(
        {
            "t_s": np.arange(N_FIRST, dtype=float),
            "x_mm": rng.uniform(-AREA_MM, AREA_MM, N_FIRST),
            "y_mm": rng.uniform(-AREA_MM, AREA_MM, N_FIRST),
        }
    ).to_csv(d / "first.csv", index=False)
    lg = read_log(_simulate(d, "first", d / "first.csv", p, 8))
    cands = A.Candidates.build(model, 2)
    inv_var = 1.0 / model.noise_v**2
    right = wrong = 0
    refused = []
    for i in range(len(lg)):
        fix, _, why = A.acquire(cands, lg.readings_v[i], inv_var)
        err = math.hypot(fix.pose[0] - lg.reference["x_mm"][i], fix.pose[1] - lg.reference["y_mm"][i])
        if why:
            refused.append(why)
        elif err < 0.5:  # a fix within the noise: the right pitch and twin
            right += 1
        else:
            wrong += 1
    assert wrong == 0
    assert right >= 0.99 * N_FIRST, refused


@pytest.mark.parametrize("solver", ["nls", "ukf"])
def test_estimate_absolute_tracks_from_no_hint(mapped, solver):
    # a run that starts two pitches from the mechanical zero: the first sample acquired over
    # the whole map, then tracked as usual; the margin on stderr and in the output's metadata
    d, p, _, cal = mapped
    log = _far(d, p)
    out = d / f"far_{solver}.parquet"
    r = _run("estimate", log, "--model", cal, "--solver", solver, "--absolute", "-o", out)
    assert "absolute: first sample (t = 0 s) at (" in r.output and "margin" in r.output
    truth = pd.read_parquet(log)
    est = pd.read_parquet(out)
    assert est["valid"].all()
    err = np.hypot(est["x_mm"] - truth["x_mm"], est["y_mm"] - truth["y_mm"])
    assert err.max() < 0.1
    footer = json.loads(pq.read_metadata(out).metadata[b"magpipe.footer"])
    a = footer["absolute"]
    assert a["margin_sigma"] > 10 and a["chi2"] < 5 * a["channels"]
    assert abs(a["pose"]["x_mm"] - 55.0) < 0.05 and abs(a["pose"]["y_mm"] + 48.0) < 0.05
    assert footer["settings"]["absolute"] is True
    if solver == "nls":  # the same run from the default hint (the zero) counts the wrong pitch
        plain = d / "far_plain.parquet"
        _run("estimate", log, "--model", cal, "--min-valid", 0, "-o", plain)
        e = pd.read_parquet(plain)
        assert np.nanmedian(np.hypot(e["x_mm"] - truth["x_mm"], e["y_mm"] - truth["y_mm"])) > 20


def test_estimate_absolute_dof3(mapped):
    # a turning run (+-2 deg) with --dof 3: theta searched too
    d, p, _, cal = mapped
    _circle(d / "turn.csv", -40.0, 30.0, turn_deg=2.0)
    log = _simulate(d, "turn", d / "turn.csv", p, 22)
    out = d / "turn_nls.parquet"
    _run("estimate", log, "--model", cal, "--dof", 3, "--absolute", "-o", out)
    truth, est = pd.read_parquet(log), pd.read_parquet(out)
    ok = est["valid"].to_numpy()
    assert ok[0] and ok.mean() > 0.99
    assert np.hypot(est["x_mm"] - truth["x_mm"], est["y_mm"] - truth["y_mm"])[ok].max() < 0.1
    assert np.abs(est["theta_rad"] - truth["theta_rad"])[ok].max() < np.deg2rad(0.05)


def test_absolute_refuses_what_it_cannot_tell(mapped):
    d, p, base, cal = mapped
    log = _far(d, p)
    out = d / "refused.parquet"
    # no maps: nothing to tell the cells apart by
    r = _run("estimate", log, "--model", base, "--absolute", "-o", out, code=1)
    assert "needs a model with field maps" in r.output
    # a hint and --absolute do not go together (a usage error)
    r = _run("estimate", log, "--model", cal, "--absolute", "--start-x-mm", 50, "-o", out, code=2)
    assert "no start hint" in r.output
    # a margin asked for beyond what the fingerprint gives: refused, naming the runner-up
    r = _run("estimate", log, "--model", cal, "--absolute", "--absolute-margin", 1000, "-o", out, code=1)
    assert "alike" in r.output and "--start-x-mm" in r.output
    # a run that starts off the maps fits no pose inside them
    _circle(d / "off.csv", 150.0, 0.0)
    off = _simulate(d, "off", d / "off.csv", p, 23)
    r = _run("estimate", off, "--model", cal, "--absolute", "-o", out, code=1)
    assert "fits no pose inside the field maps" in r.output
    assert not out.exists()


def test_layout_check_reports_uniqueness(mapped):
    d, p, _, cal = mapped
    r = _run("layout-check", "kawato3", "--model", cal, "--grid", 8)
    assert "uniqueness (estimate --absolute)" in r.output
    from magpipe.layout_check import layout_check

    u = layout_check("kawato3", cal, grid=8, uniqueness_per_pitch=4).uniqueness
    assert u["poses_checked"] >= 144
    assert u["margin_sigma"]["median"] > 10
    assert u["first_sample_right"] > 0.99
