"""Field-map calibration: residual B-spline maps per sensor on top of the Fourier model."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.errors import InputError, ModelError
from magpipe.estimate import estimate_log
from magpipe.field.basis import sensor_world_xy
from magpipe.field.bspline import bspline3_weights, residual_field_v
from magpipe.field.kernels import predict_many
from magpipe.field.model import FieldModel, ResidualMap, load_model, model_fingerprint
from magpipe.fieldmap import calibrate_field, fit_field_map
from magpipe.fit import fit_log
from magpipe.io.log import Log, read_log
from magpipe.layout import load_layout
from magpipe.simulate import default_truth_model, simulate
from magpipe.solvers.base import SolverSettings
from magpipe.solvers.common import F_OUTSIDE_MAP

NOISE_V = 1e-3


def _distortion(layout, seed=7, step_mm=8.0, amp_v=0.015):
    """A smooth, non-periodic world-fixed field error (the same magnets under every sensor).

    A random cubic B-spline of 8 mm knots over +-320 mm: about 7 mV rms, 20 mV peaks.
    """
    rng = np.random.default_rng(seed)
    g = rng.standard_normal((3, 80, 80)) * amp_v
    n_s = len(layout.sensors)
    return ResidualMap(step_mm, np.tile([-320.0, -320.0], (n_s, 1)), np.stack([g] * n_s), {})


def _with_field(log, field_model):
    """The log with the readings of ``field_model`` at the reference poses added."""
    h, _ = field_model.predict(*log.ref_pose().T)
    return Log(log.t_s, log.readings_v + h, log.layout, log.reference, log.meta)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A raster calibration run and a different run (a loop with rotation) over a distorted field."""
    d = tmp_path_factory.mktemp("fieldmap")
    lay = load_layout("kawato3")
    truth = default_truth_model(lay)
    extra = replace(
        truth,
        coef=np.zeros_like(truth.coef),
        offset_v=np.zeros(len(lay.channels)),
        residual_map=_distortion(lay),
    )
    simulate(lay, d / "raster.parquet", trajectory="raster", duration_s=40.0, seed=1)
    t = np.arange(0.0, 12.0, 1 / 800)
    loop = pd.DataFrame(
        {
            "t_s": t,
            "x_mm": 50.8 + 18 * np.cos(2 * np.pi * t / 6),
            "y_mm": 50.8 + 18 * np.sin(2 * np.pi * t / 4),
            "theta_rad": np.deg2rad(3.0) * np.sin(2 * np.pi * t / 5),
        }
    )
    loop.to_csv(d / "loop.csv", index=False)
    simulate(lay, d / "loop.parquet", trajectory=str(d / "loop.csv"), seed=2)
    cal = _with_field(read_log(d / "raster.parquet"), extra)
    test = _with_field(read_log(d / "loop.parquet"), extra)
    model = fit_log(cal).model
    return {
        "dir": d,
        "layout": lay,
        "truth": truth,
        "extra": extra,
        "cal": cal,
        "test": test,
        "model": model,
        "mapped": fit_field_map(cal, model),
    }


def test_bspline_weights_partition_unity():
    u = np.linspace(0, 1, 11, endpoint=False)
    w = bspline3_weights(u)
    assert np.allclose(w.sum(1), 1.0)
    assert np.all(w >= 0)


def test_numpy_map_matches_the_kernel():
    """residual_field_v (numpy) is the kernel's map: same values, same outside rule."""
    lay = load_layout("kawato3")
    m = default_truth_model(lay)
    rng = np.random.default_rng(3)
    centres = np.array([[s.x_mm, s.y_mm] for s in lay.sensors])
    rm = ResidualMap(2.5, centres + rng.uniform(-5, 5, (3, 2)), rng.standard_normal((3, 3, 12, 9)) * 0.01, {})
    only_map = replace(m, coef=np.zeros_like(m.coef), offset_v=np.zeros(6), residual_map=rm)
    poses = np.stack(
        [rng.uniform(-5, 30, 3000), rng.uniform(-5, 30, 3000), rng.uniform(-0.1, 0.1, 3000)], axis=1
    )
    h, _ = only_map.predict(*poses.T)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    for si, sen in enumerate(lay.sensors):
        pw = sensor_world_xy(poses, sen.x_mm, sen.y_mm)
        f, inside = residual_field_v(rm, si, pw[:, 0], pw[:, 1])
        assert 0.1 < inside.mean() < 0.9
        assert np.allclose(c * f[:, 0] + s * f[:, 1], h[:, 2 * si], atol=1e-14)
        assert np.allclose(-s * f[:, 0] + c * f[:, 1], h[:, 2 * si + 1], atol=1e-14)
        assert np.all(f[~inside] == 0)


def test_holes_are_outside_in_the_kernel_and_its_twin():
    """Cells marked as holes: the kernel flags a sensor there (outside), as residual_field_v
    says; the map's values are the same as without holes."""
    lay = load_layout("kawato3")
    m = default_truth_model(lay)
    rng = np.random.default_rng(4)
    centres = np.array([[s.x_mm, s.y_mm] for s in lay.sensors])
    coef = rng.standard_normal((3, 3, 14, 12)) * 0.01
    holes = np.zeros((3, 14, 12), bool)
    holes[:, 3:11, 3:9] = rng.random((3, 8, 6)) < 0.3  # inside the fitted grid (pad 0)
    rm = ResidualMap(2.5, centres - 15.0, coef, {}, holes)
    only_map = replace(m, coef=np.zeros_like(m.coef), offset_v=np.zeros(6), residual_map=rm)
    plain_map = replace(only_map, residual_map=replace(rm, holes=None))
    poses = np.stack([rng.uniform(-5, 5, 4000), rng.uniform(-5, 5, 4000), rng.uniform(-0.05, 0.05, 4000)], 1)
    n_c = len(lay.channels)
    h, jac, out = np.zeros((4000, n_c)), np.zeros((4000, n_c, 3)), np.zeros((4000, 3), np.int64)
    predict_many(poses, *only_map.arrays(), h, jac, out)
    assert np.array_equal(h, plain_map.predict(*poses.T)[0])
    for si, sen in enumerate(lay.sensors):
        pw = sensor_world_xy(poses, sen.x_mm, sen.y_mm)
        _, inside = residual_field_v(rm, si, pw[:, 0], pw[:, 1])
        _, inside_plain = residual_field_v(plain_map.residual_map, si, pw[:, 0], pw[:, 1])
        assert np.array_equal(out[:, si] != 0, ~inside)
        assert 0.05 < (inside_plain & ~inside).mean() < 0.5  # some poses fall in holes


def test_field_map_brings_another_run_within_the_bound(runs):
    """Done when: raster calibration, a different run with rotation, <= 1.5x the CRLB RMS."""
    test, truth = runs["test"], runs["truth"]
    poses = test.ref_pose()
    bound = rms_bound(crlb_std(truth, *poses.T, dof=3, noise_v=NOISE_V))[:2]
    st = SolverSettings(dof=3, start_x_mm=poses[0, 0], start_y_mm=poses[0, 1])
    rmse = {}
    for name, model in (("fourier", runs["model"]), ("mapped", runs["mapped"].model)):
        tr = estimate_log(test, model, "nls", st)
        v = tr["valid"]
        assert v.mean() > 0.99
        err = np.stack([test.reference["x_mm"] - tr["x_mm"], test.reference["y_mm"] - tr["y_mm"]])
        rmse[name] = np.sqrt(np.mean(err[:, v] ** 2, axis=1))
        if name == "mapped":  # the run stays inside every sensor's map: nothing flagged
            assert not np.any(tr["flags"] & F_OUTSIDE_MAP)
    print(f"bound {1e3 * bound} um, before {1e3 * rmse['fourier']} um, after {1e3 * rmse['mapped']} um")
    assert np.all(rmse["mapped"] <= 1.5 * bound)
    assert np.all(rmse["fourier"] >= 3.0 * bound)


def test_map_info_and_noise(runs):
    res = runs["mapped"]
    info, model = res.info, res.model
    assert model.residual_map.info is info
    # auto: 2 mm, then 1.4 mm (within 0.1 % of each other on this smooth field), the least
    # held-out score kept
    scores = {t["step_mm"]: t["score_v"] for t in info["step_choice"]["tried"]}
    assert list(scores) == [2.0, 1.4] and info["step_mm"] == min(scores, key=scores.get)
    for ch in model.channels:
        assert info["residual_rms_before_v"][ch] > 4 * NOISE_V  # the distortion left by the fit
        assert 0.9 * NOISE_V < info["residual_rms_after_v"][ch] < 1.1 * NOISE_V
        assert 0.9 * NOISE_V < info["holdout_rows_rms_v"][ch] < 1.1 * NOISE_V
        # whole stretches of track held out: the map between the raster's lines
        assert 0.9 * NOISE_V < info["holdout_rms_v"][ch] < 1.5 * NOISE_V
    # the solvers' noise is the residual of every 5th sample held out, never below the fitted one
    expect = [max(info["residual_rms_after_v"][c], info["holdout_rows_rms_v"][c]) for c in model.channels]
    assert np.allclose(model.noise_v, expect)
    for sid, m in info["mapped_mm"].items():  # the maps lie inside what each sensor swept
        sw = info["swept_mm"][sid]
        assert sw["x"][0] - 2.0 <= m["x"][0] < m["x"][1] <= sw["x"][1] + 2.0
        assert sw["y"][0] - 2.0 <= m["y"][0] < m["y"][1] <= sw["y"][1] + 2.0
        assert info["outside_samples"][sid] + info["samples_in_map"][sid] == len(runs["cal"])
    assert info["base_model"]["fingerprint"] == model_fingerprint(runs["model"])
    assert "field map" in res.summary()


def test_map_is_not_extrapolated(runs):
    """Beyond its mapped area a sensor gets the plain Fourier field (and the outside flag)."""
    base, mapped = runs["model"], runs["mapped"].model
    # the fitted head (gains, axes, offsets) holds everywhere
    base = replace(
        base,
        gain=mapped.gain,
        axis_rad=mapped.axis_rad,
        offset_v=mapped.offset_v,
        sensor_offset_mm=mapped.sensor_offset_mm,
    )
    far = np.array([[400.0, -300.0, 0.0], [50.0, 50.0, 0.0]])
    h0, _ = base.predict(*far.T)
    h1, _ = mapped.predict(*far.T)
    assert np.allclose(h0[0], h1[0])  # every sensor is off its map here
    assert not np.allclose(h0[1], h1[1])  # and on it here


def test_model_with_map_round_trips(runs, tmp_path):
    model = runs["mapped"].model
    model.save(tmp_path / "m.json")
    back = load_model(tmp_path / "m.json")
    assert isinstance(back, FieldModel)
    rm, rb = model.residual_map, back.residual_map
    assert rb.step_mm == rm.step_mm
    assert np.array_equal(rb.origin_mm, rm.origin_mm)
    assert np.array_equal(rb.coef, rm.coef)
    assert rb.info == rm.info
    assert (rb.holes is None) == (rm.holes is None)
    if rm.holes is not None:
        assert np.array_equal(rb.holes, rm.holes)
    assert model_fingerprint(back) == model_fingerprint(model)
    poses = runs["test"].ref_pose()[::500]
    assert np.array_equal(back.predict(*poses.T)[0], model.predict(*poses.T)[0])


def test_calibrate_field_writes_model(runs, tmp_path):
    from magpipe.io.log import write_log

    write_log(tmp_path / "cal.parquet", runs["cal"].slice(slice(0, None, 2)))
    runs["model"].save(tmp_path / "m.json")
    res = calibrate_field(
        tmp_path / "cal.parquet", tmp_path / "m.json", tmp_path / "m2.json", step_mm=4.0, smooth=0.1
    )
    assert res.output == str(tmp_path / "m2.json")
    back = load_model(tmp_path / "m2.json")
    assert back.residual_map.step_mm == 4.0
    assert back.residual_map.info["smooth"] == {"A": 0.1, "B": 0.1, "C": 0.1}


def test_existing_map_is_replaced(runs):
    mapped = runs["mapped"].model
    again = fit_field_map(runs["cal"].slice(slice(0, None, 4)), mapped, step_mm=5.0, smooth=0.1)
    assert again.info["base_model"]["fingerprint"] == model_fingerprint(
        replace(mapped, residual_map=None, gain=None)
    )
    # the residual is taken against the Fourier part: the distortion is there again
    assert min(again.info["residual_rms_before_v"].values()) > 4 * NOISE_V


def test_auto_smoothing_goes_past_the_candidates(runs):
    """With nothing to map (a Fourier field the model fits), the smoothest map wins."""
    plain = read_log(runs["dir"] / "raster.parquet").slice(slice(0, None, 4))
    res = fit_field_map(plain, fit_log(plain).model, step_mm=8.0)
    for sid, tried in res.info["smooth_candidates"].items():
        assert [t["smooth"] for t in tried][:4] == [1e-3, 1e-2, 1e-1, 1.0]
        assert res.info["smooth"][sid] > 1.0
        assert len(tried) > 4


def test_field_map_errors(runs, tmp_path):
    cal, model = runs["cal"], runs["model"]
    no_ref = Log(cal.t_s, cal.readings_v, cal.layout, {}, cal.meta)
    with pytest.raises(InputError, match="needs reference columns x_mm and y_mm"):
        fit_field_map(no_ref, model)
    with pytest.raises(InputError, match="map step must be a positive number of mm or auto; got -1"):
        fit_field_map(cal, model, step_mm=-1)
    with pytest.raises(InputError, match="smooth must be a positive number or auto; got 0.0"):
        fit_field_map(cal, model, smooth=0)
    other = load_layout("linear4")
    with pytest.raises(ModelError, match="was fitted for layout"):
        fit_field_map(cal, default_truth_model(other))
    with pytest.raises(ModelError, match="too sparse for a field map"):
        fit_field_map(cal.slice(slice(0, 50)), model, step_mm=0.05, min_count=3)
    with pytest.raises(InputError, match="output would overwrite the input"):
        model.save(tmp_path / "m.json")
        calibrate_field(tmp_path / "m.json", tmp_path / "m.json", tmp_path / "m.json")
