"""The air gap: logs at other gaps, fits from several gaps, estimation at a third."""

import numpy as np
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.errors import InputError
from magpipe.estimate import estimate_log
from magpipe.field.model import FieldModel
from magpipe.fit import fit_log
from magpipe.io.log import Log, read_log, write_log
from magpipe.simulate import simulate

RATE = 800


def _log(path, gap, seed, trajectory="zigzag", duration=10):
    simulate("kawato3", path, trajectory=trajectory, duration_s=duration, rate_hz=RATE, seed=seed, gap_mm=gap)
    return read_log(path)


def _concat(logs):
    """One Log of several runs, each later run's clock moved past the one before."""
    t, offset = [], 0.0
    for lg in logs:
        t.append(lg.t_s - lg.t_s[0] + offset)
        offset = t[-1][-1] + 1.0 / RATE
    refs = {k: np.concatenate([lg.reference[k] for lg in logs]) for k in logs[0].reference}
    return Log(
        np.concatenate(t), np.concatenate([lg.readings_v for lg in logs]), logs[0].layout, refs, logs[0].meta
    )


def _rms_residual(model, lg):
    h, _ = model.predict(lg.reference["x_mm"], lg.reference["y_mm"], lg.reference["theta_rad"])
    return np.sqrt(np.mean((lg.readings_v - h) ** 2, axis=0))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("gap")
    return {g: _log(d / f"g{g}.parquet", g, seed) for g, seed in ((2.0, 31), (3.0, 32), (2.5, 33))}


@pytest.fixture(scope="module")
def two_gap_fit(logs):
    return fit_log(_concat([logs[2.0], logs[3.0]]), "separable", (1, 5))


def test_simulated_gap_moves_the_truth_and_is_in_the_reference(logs, tmp_path):
    lg = logs[2.5]
    np.testing.assert_array_equal(lg.reference["z_mm"], 2.5)
    truth = FieldModel.from_dict(lg.meta["simulation"]["truth_model"])
    assert truth.gap_mm == 2.5
    # backwards compatible: no gap, no z_mm column
    simulate("kawato3", tmp_path / "plain.parquet", trajectory="standstill", duration_s=0.1)
    assert "z_mm" not in read_log(tmp_path / "plain.parquet").reference
    with pytest.raises(InputError, match="gap_mm must be a positive number; got -1"):
        simulate("kawato3", tmp_path / "bad.parquet", gap_mm=-1)


def test_two_gap_fit_recovers_the_truth_at_the_reference_gap(logs, two_gap_fit):
    res = two_gap_fit
    assert res.model.gap_mm == 2.0
    truth = FieldModel.from_dict(logs[3.0].meta["simulation"]["truth_model"]).with_gap(2.0)
    fitted = res.coef_std > 0
    z = (res.model.coef - truth.coef)[fitted] / res.coef_std[fitted]
    assert np.abs(z).max() < 4.5
    assert 0.7 < np.sqrt(np.mean(z**2)) < 1.3
    np.testing.assert_allclose(list(res.residual_rms_v.values()), 1e-3, rtol=0.05)


def test_two_gap_fit_predicts_a_third_gap(logs, two_gap_fit):
    rms = _rms_residual(two_gap_fit.model.with_gap(2.5), logs[2.5])
    np.testing.assert_allclose(rms, 1e-3, rtol=0.05)
    # the model at its own gap does not: the field is ~10 % weaker at 2.5 mm
    assert _rms_residual(two_gap_fit.model, logs[2.5]).min() > 5e-3


def test_one_gap_fit_with_gap_predicts_another(logs):
    at_layout_gap = fit_log(logs[3.0]).model  # rows scaled to the layout's 2 mm
    at_own_gap = fit_log(logs[3.0], gap_mm=3.0).model
    assert (at_layout_gap.gap_mm, at_own_gap.gap_mm) == (2.0, 3.0)
    for m in (at_layout_gap, at_own_gap):
        np.testing.assert_allclose(_rms_residual(m.with_gap(2.5), logs[2.5]), 1e-3, rtol=0.05)
    np.testing.assert_allclose(at_layout_gap.with_gap(3.0).coef, at_own_gap.coef, rtol=1e-9, atol=1e-12)


def test_a_two_gap_log_file_fits_like_the_log_in_memory(logs, two_gap_fit, tmp_path):
    path = tmp_path / "two.parquet"
    write_log(path, _concat([logs[2.0], logs[3.0]]))
    np.testing.assert_allclose(fit_log(path).model.coef, two_gap_fit.model.coef, rtol=1e-9, atol=1e-12)


def test_estimation_at_a_third_gap_is_at_the_bound(logs, two_gap_fit):
    lg, model = logs[2.5], two_gap_fit.model
    tr = estimate_log(lg, model, "nls", gap_mm=2.5)
    assert tr["valid"].all()
    err = np.column_stack([tr["x_mm"] - lg.reference["x_mm"], tr["y_mm"] - lg.reference["y_mm"]])
    rmse = np.sqrt(np.mean(err**2, axis=0))
    bound = rms_bound(crlb_std(model.with_gap(2.5), lg.reference["x_mm"], lg.reference["y_mm"]))
    np.testing.assert_array_less(rmse, 1.10 * bound)
    np.testing.assert_array_less(0.85 * bound, rmse)
    # the weaker field at 2.5 mm raises the bound over the fitting gap's
    assert np.all(bound > rms_bound(crlb_std(model, lg.reference["x_mm"], lg.reference["y_mm"])))


def test_halbach_logs_carry_the_config_gap(tmp_path, monkeypatch):
    from magpipe.field.halbach import HalbachConfig

    monkeypatch.setenv("MAGPIPE_CACHE_DIR", str(tmp_path / "cache"))
    p = tmp_path / "h.parquet"
    simulate(
        "linear4",
        p,
        field="halbach",
        halbach=HalbachConfig(n_pitches=1, gap_mm=2.5),
        trajectory="standstill",
        duration_s=0.01,
        rate_hz=1000,
    )
    np.testing.assert_array_equal(read_log(p).reference["z_mm"], 2.5)
    with pytest.raises(InputError, match="gap_mm 3.0 differs from the Halbach config's gap_mm"):
        simulate(
            "linear4",
            p,
            field="halbach",
            halbach=HalbachConfig(n_pitches=1, gap_mm=2.5),
            gap_mm=3.0,
            trajectory="standstill",
            duration_s=0.01,
        )
