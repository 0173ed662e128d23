"""The sensor model fitted with the maps on the physical Halbach matrix, both patterns.

Through the CLI as a user runs it: ``simulate --field halbach`` (magnets 1 % / 1 deg /
0.05 mm, a head at +-20 mV, +-2 % gains, +-0.1 mm, axes up to 1 deg off in and out of
plane, 2.5 mm gap, 1 mV noise) along a zigzag over one pitch plus 5 mm turning +-5 deg,
``fit`` on the zigzag, ``calibrate --kind field`` (1 mm knots, else its defaults); the JSON it writes
is checked against the simulator's drawn head.  The field is not the model's: the maps hold
the magnets' errors, and the head's parameters are found beside them.

Measured on these runs (recovered - drawn), with the maps held curl-free (the field above the
magnets is a gradient): gain ratios within 0.037 % (superposed) / 0.042 % (crossed), each
axis's in-plane angle within 0.029 / 0.030 deg, tilts within 0.011 deg, positions 1.5 / 1.4 um
rms (without the curl: 0.036 / 0.084 %, the angle between the axes within 0.014 / 0.034 deg and
their common rotation not determined, tilts 0.030 / 0.078 deg, positions 6 / 13 um).  The test
holds the issue's 0.05 % and 0.05 deg for gains, each axis's angle and the tilts, positions
within 20 um rms (of +-0.1 mm drawn), and the readings at every heading against the noise.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.field.kernels import predict_many
from magpipe.field.model import load_model
from magpipe.io.log import read_log

RATE_HZ = 150.0  # along a pass 0.37 mm between samples: enough for 1 mm knots
ARRAY = (
    "--field halbach --gap-mm 2.5 --remanence-spread 0.01 --direction-error-deg 1 "
    "--magnet-pos-error-mm 0.05 --magnet-seed 7"
).split()
HEAD = (
    "--noise-mv 1 --offset-mv 20 --gain-error 0.02 --sensor-pos-error-mm 0.1 --axis-error-deg 1 "
    "--tilt-deg 1 --uniform-errors --sensor-seed 3"
).split()


def _run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r


def _zigzag(path, turn_deg=5.0, passes=60, y0_mm=-3.0):
    """Passes 1 mm apart over one pitch plus 5 mm, 1 s a pass, the heading turning."""
    t = np.arange(0.0, float(passes), 1 / RATE_HZ)
    line, frac = np.floor(t), t - np.floor(t)
    pd.DataFrame(
        {
            "t_s": t,
            "x_mm": -3 + 55.8 * np.where(line % 2 == 0, frac, 1 - frac),
            "y_mm": y0_mm + line + frac,
            "theta_rad": np.deg2rad(turn_deg) * np.sin(2 * np.pi * t / 7.3),
        }
    ).to_csv(path, index=False)


@pytest.fixture(scope="module", params=["superposed", "crossed"])
def calibrated(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"halbach_{request.param}")
    _zigzag(d / "zz.csv")
    log = d / "zz.parquet"
    _run(
        "simulate",
        "--trajectory",
        d / "zz.csv",
        "--pattern",
        request.param,
        *ARRAY,
        *HEAD,
        "--seed",
        5,
        "-o",
        log,
    )
    _run("fit", log, "--terms", "full", "--harmonics", "1,3,5", "--gap-mm", 2.5, "-o", d / "m.json")
    # 1 mm knots (auto's choice is tested in test_auto_knot_spacing_is_scored_with_the_head)
    cal = ("calibrate", "--reference", log, "--kind", "field", "--model", d / "m.json", "--map-step-mm", 1)
    r = _run(*cal, "-o", d / "cal.json")
    return {
        "log": read_log(log),
        "model": load_model(d / "cal.json"),
        "doc": json.loads((d / "cal.json").read_text()),
        "stderr": r.output,
        "paths": (log, d / "m.json"),
    }


def test_head_parameters_are_recovered(calibrated):
    drawn = calibrated["log"].meta["simulation"]["drawn"]
    g, ax, ti = (np.asarray(drawn[k]) for k in ("gain", "axis_rad", "tilt_rad"))
    sm = calibrated["doc"]["residual_map"]["info"]["sensor_model"]
    tilt_err, gain_err, axis_err = [], [], []
    for si, sid in enumerate("ABC"):
        p, cx = sm[sid], 2 * si
        assert p["curl_weight"] > 0  # the curl held the maps: the common rotation is fitted
        gain_err.append(np.exp(-p["gain_ratio"]) - g[cx + 1] / g[cx])
        # each axis's own in-plane angle: the common rotation plus or minus half their angle
        for ai, sgn in ((0, 1), (1, -1)):
            axis_err.append(np.rad2deg(p["axis_rotation"] + sgn * p["axis_angle"] / 2 - ax[cx + ai]))
        tilt_err += [np.rad2deg(p["tilt_x"] - ti[cx]), np.rad2deg(p["tilt_y"] - ti[cx + 1])]
    assert np.max(np.abs(gain_err)) < 5e-4  # 0.05 %
    assert np.max(np.abs(axis_err)) < 0.05  # deg
    assert np.max(np.abs(tilt_err)) < 0.05


def test_model_json_carries_the_head_and_reads_as_the_head(calibrated):
    doc, model = calibrated["doc"], calibrated["model"]
    assert set(doc["axis_rad"]) == set(model.channels) and all(len(v) == 2 for v in doc["axis_rad"].values())
    assert set(doc["sensor_offset_mm"]) == {"A", "B", "C"}
    drawn = calibrated["log"].meta["simulation"]["drawn"]
    pos_err = np.asarray(model.sensor_offset_mm) - np.asarray(drawn["position_mm"])
    assert np.sqrt(np.mean(pos_err**2)) < 0.02  # of +-0.1 mm drawn
    # inside the maps the model reads the run as the head did, at every heading: the noise
    # (1 mV) and what the maps miss between the passes
    lg = calibrated["log"]
    poses = np.ascontiguousarray(lg.ref_pose())
    n, n_c = len(poses), len(model.channels)
    h, jac, out = np.empty((n, n_c)), np.empty((n, n_c, 3)), np.zeros((n, 3), np.int64)
    predict_many(poses, *model.arrays(), h, jac, out)
    for si in range(3):  # each sensor inside its own map: its two channels
        inside = out[:, si] == 0
        assert inside.mean() > 0.2  # the maps: the rectangle every sensor swept (~30 %)
        r = (h - lg.readings_v)[inside][:, 2 * si : 2 * si + 2]
        assert np.sqrt(np.mean(r**2)) < 1.3e-3
    assert "axes at" in calibrated["stderr"] and "tilts" in calibrated["stderr"]


def test_auto_knot_spacing_is_scored_with_the_head(calibrated, tmp_path):
    """``--map-step-mm auto`` (the default) on a turning run scores each spacing as its maps
    are used: with the head's parameters fitted beside them.  Scored on the maps alone (the
    head fitted only at the chosen step), the readings that depend on the heading through the
    head's axes, tilts and position counted as misfit at every spacing: this superposed run
    held out 7.8 mV at 1 mm on the maps alone against 4.8 with the head, and on the superposed
    zigzag of ``benchmarks/calibration.py`` the choice stopped at 1.4 mm, where 1 mm took a
    held-out circle from 1.65 / 2.08 to 1.16 / 1.28 times the bound (ekf)."""
    log, model = calibrated["paths"]
    _run("calibrate", "--reference", log, "--kind", "field", "--model", model, "-o", tmp_path / "auto.json")
    sc = json.loads((tmp_path / "auto.json").read_text())["residual_map"]["info"]["step_choice"]
    tried = {t["step_mm"]: t for t in sc["tried"]}
    # 1 mm scored as calibrate --map-step-mm 1 fits it, the head included
    info = calibrated["doc"]["residual_map"]["info"]
    assert tried[1.0]["holdout_rms_v"] == pytest.approx(info["holdout_score_v"], rel=1e-9)
    assert tried[1.0]["holdout_rows_rms_v"] == pytest.approx(info["holdout_rows_score_v"], rel=1e-9)
    score = np.hypot(info["holdout_score_v"], info["holdout_rows_score_v"]) / np.sqrt(2)
    assert tried[1.0]["score_v"] == pytest.approx(score, rel=1e-9)
    # coarse to fine while each step cut the score by 3 %; the least score kept
    steps, scores = [t["step_mm"] for t in sc["tried"]], [t["score_v"] for t in sc["tried"]]
    assert steps == sorted(steps, reverse=True)
    assert all(b < 0.97 * a for a, b in zip(scores[:-2], scores[1:-1], strict=True))
    assert sc["chosen_mm"] == steps[int(np.argmin(scores))]


def _sensor_points(poses, sensor_xy):
    """(n, S, 2) world points of the sensors at poses (n, 3)."""
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    return np.stack([poses[:, :2] + np.hstack([c * dx - s * dy, s * dx + c * dy]) for dx, dy in sensor_xy], 1)


def test_the_maps_error_grows_with_the_distance_to_the_samples(calibrated, tmp_path):
    """``calibrate`` says how far each sensor's point is from the run's samples
    (``sample_distance_mm``, at the quarters of each map cell) and how the maps' error grows
    with that distance (``error_slope_v_per_mm``, from its hold-outs); the solvers weigh each
    channel inside the maps by both (``outside_weights``).  Checked on a held-out zigzag
    halfway between the calibration's passes, turning +-3 deg, at its true poses, against
    distances measured here from the calibration run's own samples: the weights' distance is
    the one of the quarter cell the sensor is in, and the residual is what the weights assume,
    the 1 mV noise and the slope times the distance."""
    from scipy.spatial import cKDTree

    from magpipe.field.kernels import workspace
    from magpipe.solvers.common import N_SETTINGS, outside_weights

    model, doc = calibrated["model"], calibrated["doc"]
    slope = model.residual_map.error_slope_v_per_mm
    assert set(doc["residual_map"]["error_slope_v_per_mm"]) == set(model.channels)
    # mV per mm of distance; a channel whose maps held out as well between passes as next to
    # the samples has none (the curl penalty's maps: 0-1.4 mV/mm, against 1.7-6.7 without it)
    assert np.all(slope >= 0) and np.all(slope < 20e-3)
    live = slope > 0.2e-3
    assert live.sum() >= 3
    assert "maps' error with the distance to the samples" in calibrated["stderr"]
    _zigzag(tmp_path / "mid.csv", turn_deg=3.0, passes=24, y0_mm=10.5)
    log = tmp_path / "mid.parquet"
    pattern = "crossed" if "crossed" in str(calibrated["paths"][0]) else "superposed"
    _run(
        "simulate",
        "--trajectory",
        tmp_path / "mid.csv",
        "--pattern",
        pattern,
        *ARRAY,
        *HEAD,
        "--seed",
        9,
        "-o",
        log,
    )
    lg = read_log(log)
    poses = np.ascontiguousarray(lg.ref_pose())
    arr = model.arrays()
    n, n_c, n_s = len(poses), len(model.channels), arr.sensor_xy.shape[0]
    h, jac, out = np.empty((n, n_c)), np.empty((n, n_c, 3)), np.zeros((n, n_s), np.int64)
    predict_many(poses, *arr, h, jac, out)
    cal_pts = _sensor_points(np.ascontiguousarray(calibrated["log"].ref_pose()), arr.sensor_xy)
    trees = [cKDTree(cal_pts[:, si]) for si in range(n_s)]
    pts = _sensor_points(poses, arr.sensor_xy)
    d = np.stack([trees[si].query(pts[:, si])[0] for si in range(n_s)], 1)
    quarter = np.floor(2 * (pts - arr.map_origin) / arr.map_step + 0.0) / 2 + 0.25
    dq = np.stack(
        [trees[si].query(arr.map_origin[si] + quarter[:, si] * arr.map_step)[0] for si in range(n_s)], 1
    )
    # the weights at every 50th pose: noise plus the slope times the quarter's distance (growing
    # as its square beyond the hole distance)
    far = doc["residual_map"]["info"]["hole_distance_mm"]
    st = np.concatenate([np.zeros(N_SETTINGS), np.ones(n_c), slope**2, [far]])
    iv_in = 1.0 / np.asarray(model.noise_v) ** 2
    ws, iv = workspace(n_s, int(arr.hmax)), np.empty(n_c)
    hh, jj, oo = np.empty(n_c), np.empty((n_c, 3)), np.zeros(n_s, np.int64)
    checked = 0
    for i in range(0, n, 50):
        outside_weights(poses[i], True, st, arr, iv_in, iv, hh, jj, oo, ws)
        for c, si in enumerate(arr.ch_sensor):
            if oo[si] == 0 and live[c]:
                d_used = np.sqrt((1.0 / iv[c] - 1.0 / iv_in[c]) / slope[c] ** 2)
                g = dq[i, si] * max(1.0, dq[i, si] / far)
                assert d_used == pytest.approx(g, abs=0.12 * max(1.0, 2 * dq[i, si] / far))  # track: 0.2 mm
                checked += 1
    assert checked > 100
    # the residual's mean square inside the maps against what the weights assume there, the
    # noise plus (slope d)^2: measured 1.06-1.39 of it on both patterns, 1.68 (superposed A_y)
    # and 2.28 (crossed C_y) at most: the curl-held maps' error between passes is small (the
    # zigzag's rms 1.10-1.69 mV against 1 mV of noise) and only partly grows with the distance
    r = lg.readings_v - h
    for c, si in enumerate(arr.ch_sensor):
        ok = out[:, si] == 0
        assumed = np.mean(1e-6 + (slope[c] * d[ok, si]) ** 2)
        assert 0.8 < np.mean(r[ok, c] ** 2) / assumed < 2.5, model.channels[c]


def test_a_distance_grid_off_the_maps_grid_is_refused(calibrated, tmp_path):
    from magpipe.errors import FormatError

    doc = json.loads(json.dumps(calibrated["doc"]))
    grid = doc["residual_map"]["sensors"]["B"]["sample_distance_mm"]
    doc["residual_map"]["sensors"]["B"]["sample_distance_mm"] = grid[:-1]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match="sensor B's sample_distance_mm"):
        load_model(bad)


def test_schema_holds_the_sensor_model_fields(calibrated):
    from magpipe.errors import FormatError
    from magpipe.schema import load_schema, validate

    props = load_schema("model")["properties"]
    assert "axis_rad" in props and "sensor_offset_mm" in props
    doc = calibrated["doc"]
    validate(doc, "model", "cal.json")
    for key, bad in (("axis_rad", [0.0, 0.0, 0.0]), ("axis_rad", [2.0, 0.0]), ("sensor_offset_mm", [0.1])):
        broken = {**doc, key: {**doc[key], next(iter(doc[key])): bad}}
        with pytest.raises(FormatError, match=key):
            validate(broken, "model", "cal.json")
