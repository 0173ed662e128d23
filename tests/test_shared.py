"""The shared field model: one map of the array, per-channel gains/offsets, misalignments."""

from dataclasses import replace

import numpy as np
import pytest

from magpipe.errors import ModelError
from magpipe.field.model import load_model
from magpipe.field.shared_field import SharedField
from magpipe.fit import fit_log
from magpipe.io.log import Log, read_log
from magpipe.layout import Layout, Sensor, load_layout
from magpipe.shared import SharedFitResult, fit_shared, transfer
from magpipe.simulate import Imperfections, default_truth_model, simulate

IMP = Imperfections(noise_v=1e-3, offset_v=5e-3, gain=0.01, misalign_rad=np.deg2rad(1.0))


def _shared_truth(layout, gap=None):
    """The default truth with every sensor given sensor 0's world field: one array."""
    truth = default_truth_model(layout, "separable", (1, 5))
    return replace(truth, coef=np.broadcast_to(truth.coef[0], truth.coef.shape).copy())


def _sim(path, layout, seed, trajectory="raster", duration=20, imp=IMP, gap=None):
    layout = load_layout(layout)
    simulate(
        layout,
        path,
        trajectory=trajectory,
        duration_s=duration,
        rate_hz=800,
        seed=seed,
        imperfections=imp,
        truth_model=_shared_truth(layout),
        gap_mm=gap,
    )
    return read_log(path)


def _rms_residual(model, lg):
    h, _ = model.predict(lg.reference["x_mm"], lg.reference["y_mm"], lg.reference["theta_rad"])
    return np.sqrt(np.nanmean((lg.readings_v - h) ** 2, axis=0))


def _vals(d):
    return np.array([d[k] for k in d], float)


@pytest.fixture(scope="module")
def raster(tmp_path_factory):
    return _sim(tmp_path_factory.mktemp("shared") / "raster.parquet", "kawato3", seed=41)


@pytest.fixture(scope="module")
def fitted(raster):
    return fit_shared(raster, "separable", (1, 5))


def test_recovers_gains_offsets_and_misalignments(raster, fitted):
    info = fitted.model.fit_info["shared"]
    drawn = raster.meta["simulation"]["drawn"]
    # the rotation of the raster (+-5 deg) fixes the x/y gain ratio: only the exact gauges
    assert info["gauge"] == ["mean in-plane channel gain = 1", "mean misalignment = 0"]
    gain = np.array(drawn["gain"])
    z_gain = (_vals(info["gain"]) - gain / gain.mean()) / _vals(info["gain_std"])
    delta = np.array(drawn["misalign_rad"])
    z_delta = (_vals(info["misalign_rad"]) - (delta - delta.mean())) / _vals(info["misalign_std_rad"])
    z_off = (_vals(info["offset_v"]) - drawn["offset_v"]) / _vals(info["offset_std_v"])
    pos = np.array(list(info["position_mm"].values()))  # none simulated
    z_pos = pos / np.array(list(info["position_std_mm"].values()))
    for z in (z_gain, z_delta, z_off, z_pos.ravel()):
        assert np.abs(z).max() < 4.5
    # the errors are real and resolved: 1 % gains to ~2e-5, 1 deg misalignments to ~1e-3 deg
    assert np.ptp(gain) > 100 * _vals(info["gain_std"]).max()
    assert np.rad2deg(_vals(info["misalign_std_rad"]).max()) < 3e-3
    assert info["converged"]


def test_residuals_at_noise_level(fitted):
    exact = _vals(fitted.model.fit_info["shared"]["residual_rms_v"])
    np.testing.assert_allclose(exact, 1e-3, rtol=0.03)
    # the derived FieldModel adds the x/y gain differences' theta-dependence (<= 5 deg here)
    derived = _vals(fitted.residual_rms_v)
    assert np.all(derived >= exact - 1e-9)
    np.testing.assert_allclose(derived, 1e-3, rtol=0.10)
    np.testing.assert_allclose(fitted.model.noise_v, derived)


def test_far_fewer_parameters_than_the_per_sensor_fit(raster, fitted, tmp_path):
    info = fitted.model.fit_info["shared"]
    per_sensor = fit_log(raster, "separable", (1, 5))
    n_t = len(fitted.model.terms)
    # 3 sensors x (2 offsets + 2 components x 8 terms)
    assert info["n_params_per_sensor"] == 3 * (2 + 2 * n_t) == 54
    # map 2 x 8, 6 offsets, 6 gains, 3 misalignments, 3 x 2 positions, less 2 gauges
    assert info["n_params"] == 2 * n_t + 6 + 6 + 3 + 6 - 2 == 35
    # and as good as the per-sensor fit on a run it was not fitted to
    held_out = _sim(tmp_path / "circle.parquet", "kawato3", seed=47, trajectory="circle", duration=8)
    np.testing.assert_array_less(
        _rms_residual(fitted.model, held_out), 1.01 * _rms_residual(per_sensor.model, held_out)
    )


def test_transfer_predicts_a_moved_layout(tmp_path, fitted):
    moved = Layout(
        pitch_mm=50.8,
        name="moved",
        sensors=(
            Sensor("A", 40.0, -80.0, ("x", "y")),
            Sensor("B", -97.1, -136.7, ("x", "y")),
            Sensor("C", 100.0, 60.0, ("x", "y")),
        ),
    )
    lg = _sim(tmp_path / "moved.parquet", moved, seed=42, trajectory="circle", duration=8)
    model = transfer(fitted.model, moved)
    assert model.layout == moved
    # the same sensors (gains, offsets, misalignments) at new places, to noise level
    np.testing.assert_allclose(_rms_residual(model, lg), 1e-3, rtol=0.10)
    # it is the sensors' calibration that carries over: without it, mV off
    bare = transfer(
        fitted.model,
        moved,
        gain=dict.fromkeys(moved.channels, 1.0),
        offset_v=dict.fromkeys(moved.channels, 0.0),
    )
    assert np.sqrt(np.mean(_rms_residual(bare, lg) ** 2)) > 3e-3


def test_a_new_sensor_reads_the_map_with_unit_gain(fitted):
    four = Layout(
        pitch_mm=50.8,
        name="four",
        sensors=(*load_layout("kawato3").sensors, Sensor("D", -30.0, 70.0, ("x", "y"))),
    )
    model = transfer(fitted.model, four)
    info = model.fit_info["shared"]
    assert (info["gain"]["D_x"], info["offset_v"]["D_y"], info["misalign_rad"]["D"]) == (1, 0, 0)
    truth = _shared_truth(four)  # gain 1, no offset, no misalignment
    rng = np.random.default_rng(5)
    x, y, th = rng.uniform(0, 100, 500), rng.uniform(0, 100, 500), rng.uniform(-0.1, 0.1, 500)
    d = model.predict(x, y, th)[0][:, 6:] - truth.predict(x, y, th)[0][:, 6:]
    # off only by the gauge: the mean gain and mean misalignment of the fitted sensors
    assert np.sqrt(np.mean(d**2)) < 0.02 * 0.4
    gained = transfer(fitted.model, four, gain={"D_x": 1.1}, offset_v={"D_x": 0.01})
    np.testing.assert_allclose(
        gained.predict(x, y)[0][:, 6],  # exact at theta = 0
        1.1 * model.predict(x, y)[0][:, 6] + 0.01,
    )
    z_sensor = Layout(pitch_mm=50.8, sensors=(Sensor("E", 0.0, 0.0, ("z",)),))
    with pytest.raises(ModelError, match="sensor E reads z but the shared field map has no z"):
        transfer(fitted.model, z_sensor)


def test_fit_log_hook_and_json_round_trip(raster, fitted, tmp_path):
    res = fit_log(raster, "separable", (1, 5), shared=True)
    assert isinstance(res, SharedFitResult)
    np.testing.assert_allclose(res.model.coef, fitted.model.coef, rtol=1e-12)
    assert "shared field map: 35 parameters (a per-sensor fit has 54)" in res.summary()
    path = tmp_path / "shared.json"
    res.model.save(path)
    loaded = load_model(path)
    sf = SharedField.from_model(loaded)
    np.testing.assert_allclose(sf.coef_v, fitted.shared.coef_v)
    np.testing.assert_allclose(transfer(loaded, loaded.layout).coef, fitted.model.coef, rtol=1e-9, atol=1e-15)
    per_sensor = fit_log(raster, "separable", (1, 5)).model
    with pytest.raises(ModelError, match="the model is not a shared fit"):
        transfer(per_sensor, per_sensor.layout)


def test_z_sensors_and_position_errors(tmp_path):
    imp = replace(IMP, position_mm=0.05)
    lg = _sim(tmp_path / "lin.parquet", "linear4", seed=43, imp=imp, duration=10)
    drawn = lg.meta["simulation"]["drawn"]
    res = fit_shared(lg)
    info = res.model.fit_info["shared"]
    assert info["misalign_rad"] == {}  # z readings do not see an in-plane misalignment
    gain = np.array(drawn["gain"])
    z_gain = (_vals(info["gain"]) - gain / gain.mean()) / _vals(info["gain_std"])
    z_pos = (np.array(list(info["position_mm"].values())) - drawn["position_mm"]) / np.array(
        list(info["position_std_mm"].values())
    )
    assert np.abs(z_gain).max() < 4.5 and np.abs(z_pos).max() < 4.5
    np.testing.assert_allclose(_vals(info["residual_rms_v"]), 1e-3, rtol=0.05)
    # without positions the map cannot place the sensors: mV of residual
    rough = fit_shared(lg, positions=False).model.fit_info["shared"]["residual_rms_v"]
    assert _vals(rough).max() > 1.5e-3


def test_shared_fit_from_two_gaps_predicts_a_third(tmp_path):
    lay = load_layout("kawato3")
    a, b, c = (
        _sim(tmp_path / f"{g}.parquet", lay, seed=s, trajectory="zigzag", duration=8, gap=g)
        for g, s in ((2.0, 44), (3.0, 45), (2.5, 46))
    )
    both = Log(
        np.concatenate([a.t_s, b.t_s + a.t_s[-1] + 1]),
        np.vstack([a.readings_v, b.readings_v]),
        lay,
        {k: np.concatenate([a.reference[k], b.reference[k]]) for k in a.reference},
    )
    res = fit_shared(both)
    assert res.model.gap_mm == 2.0
    np.testing.assert_allclose(_rms_residual(res.model.with_gap(2.5), c), 1e-3, rtol=0.05)


def test_refuses_a_reference_that_does_not_cover_the_array(tmp_path):
    lg = _sim(tmp_path / "still.parquet", "kawato3", seed=49, trajectory="standstill", duration=1)
    with pytest.raises(ModelError, match="cannot determine the shared field map"):
        fit_shared(lg)
