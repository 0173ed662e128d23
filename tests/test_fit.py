import numpy as np
import pytest

from magpipe.errors import ModelError
from magpipe.field.model import FieldModel
from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.simulate import simulate


def test_fit_recovers_true_coefficients_within_standard_errors(zigzag_log):
    res = fit_log(zigzag_log, "separable", (1, 5))
    truth = FieldModel.from_dict(read_log(zigzag_log).meta["simulation"]["truth_model"])
    fitted = res.coef_std > 0
    z = (res.model.coef - truth.coef)[fitted] / res.coef_std[fitted]
    assert np.abs(z).max() < 4.5
    assert 0.7 < np.sqrt(np.mean(z**2)) < 1.3  # the standard errors are honest
    np.testing.assert_allclose(res.model.offset_v, 0, atol=4.5 * res.offset_std.max())


def test_fit_residual_matches_simulated_noise(zigzag_log):
    res = fit_log(zigzag_log, "separable", (1, 5))
    rms = np.array(list(res.model.fit_info["residual_rms_v"].values()))
    np.testing.assert_allclose(rms, 1e-3, rtol=0.10)
    assert res.condition_number < 10


def test_auto_picks_the_true_harmonics_by_held_out_residual(zigzag_log):
    res = fit_log(zigzag_log, "auto", "auto")
    assert (res.model.basis, res.model.harmonics) == ("separable", (1, 5))
    by = {(c["basis"], tuple(c["harmonics"])): c for c in res.candidates}
    assert by[("separable", (1,))]["holdout_rms_v"] > 5 * by[("separable", (1, 5))]["holdout_rms_v"]


def test_full_basis_is_needed_for_a_product_field(tmp_path):
    log = tmp_path / "full.parquet"
    simulate(
        "kawato3",
        log,
        trajectory="raster",
        duration_s=30,
        rate_hz=400,
        seed=4,
        basis="full",
        harmonics=(1, 3),
    )
    sep = fit_log(log, "separable", (1, 3))
    full = fit_log(log, "full", (1, 3))
    r_sep = np.mean(list(sep.residual_rms_v.values()))
    r_full = np.mean(list(full.residual_rms_v.values()))
    assert r_full == pytest.approx(1e-3, rel=0.1)
    assert r_sep > 10 * r_full


def test_fit_refuses_a_reference_shorter_than_a_pitch(tmp_path):
    log = tmp_path / "still.parquet"
    simulate("kawato3", log, trajectory="standstill", duration_s=2, rate_hz=200, seed=1)
    with pytest.raises(ModelError, match="cannot determine the coefficients of sensor A"):
        fit_log(log, "separable", (1, 5))


def test_fit_refuses_a_constant_channel(tmp_path, zigzag_log):
    from magpipe.io.log import write_log

    lg = read_log(zigzag_log)
    lg.readings_v[:, 3] = 0.25
    bad = tmp_path / "stuck.parquet"
    write_log(bad, lg)
    with pytest.raises(ModelError, match=r"column B_y: channel B_y is constant"):
        fit_log(bad)


def test_simulate_defaults_determine_every_model_fit_offers(tmp_path):
    # simulate's default zigzag (20 s, 24 legs pitch/12 apart) against the full basis to
    # harmonic 9, through the CLI; a 6 s zigzag (8 legs, the old default's spacing) leaves
    # the 9th harmonic open, and fit says so
    from click.testing import CliRunner

    from magpipe.cli import main
    from magpipe.field.model import load_model

    log, model = tmp_path / "d.parquet", tmp_path / "m.json"
    run = CliRunner().invoke
    assert run(main, ["simulate", "-o", str(log)]).exit_code == 0
    res = run(main, ["fit", str(log), "--terms", "full", "--harmonics", "1,3,5,7,9", "-o", str(model)])
    assert res.exit_code == 0, res.output
    noise = np.array(list(load_model(model).fit_info["residual_rms_v"].values()))
    np.testing.assert_allclose(noise, 1e-3, rtol=0.05)  # the simulated 1 mV, nothing left over
    short = tmp_path / "short.parquet"
    assert run(main, ["simulate", "--duration", "6", "-o", str(short)]).exit_code == 0
    res = run(main, ["fit", str(short), "--terms", "full", "--harmonics", "1,3,5,7,9", "-o", str(model)])
    assert res.exit_code == 1 and "lines further apart" in res.output
