"""The pipeline on the bundled physical-Halbach logs (sample_data/, made by regenerate.sh).

The field is not the Fourier model: these check that fit, estimate and field-map
calibration hold up on a field they did not assume, against the simulator's truth.
"""

from pathlib import Path

import numpy as np
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.estimate import estimate_log
from magpipe.fieldmap import fit_field_map
from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.solvers.base import SolverSettings
from magpipe.solvers.common import F_OUTSIDE_MAP

SD = Path(__file__).resolve().parents[1] / "sample_data"
HARMONICS = (1, 2, 3, 4, 5, 7, 9)


def _rms_residual(model, lg):
    h, _ = model.predict(*lg.ref_pose().T)
    return np.sqrt(np.nanmean((lg.readings_v - h) ** 2))


@pytest.fixture(scope="module")
def halbach():
    raster, circle = read_log(SD / "raster.parquet"), read_log(SD / "circle.parquet")
    models = {hs: fit_log(raster, "full", hs).model for hs in ((1,), (1, 5), (1, 3, 5, 7, 9), HARMONICS)}
    return raster, circle, models


def test_fit_residuals_fall_with_harmonics_and_hold_out(halbach):
    raster, circle, models = halbach
    fit_rms = [_rms_residual(m, raster) for m in models.values()]
    held_rms = [_rms_residual(m, circle) for m in models.values()]
    assert all(a > b for a, b in zip(fit_rms, fit_rms[1:], strict=False))  # falls as terms are added
    assert fit_rms[0] > 0.2 and fit_rms[-1] < 0.045  # 240 mV -> ~36 mV: the magnets' own errors remain
    # on a run the fit never saw, the same ordering and no more than ~1.3x the fit residual
    assert all(a > b for a, b in zip(held_rms, held_rms[1:], strict=False))
    assert held_rms[-1] < 1.3 * fit_rms[-1]


def test_field_maps_bring_a_held_out_rotating_run_to_tens_of_microns(halbach):
    raster, circle, models = halbach
    base = models[HARMONICS]
    mapped = fit_field_map(raster, base, step_mm=1.0).model
    settings = SolverSettings(dof=3)
    before = estimate_log(circle, base, "nls", settings)
    after = estimate_log(circle, mapped, "nls", settings)

    def rmse_and_bound(tr, model, sel):
        """RMSE x, y (um) over the samples ``sel`` and the Cramer-Rao bound there of the
        sensors' own 1 mV noise (sample_data/regenerate.sh), not the model's assumed noise."""
        ref = [circle.reference[c][sel] for c in ("x_mm", "y_mm", "theta_rad")]
        err = np.column_stack([tr["x_mm"][sel] - ref[0], tr["y_mm"][sel] - ref[1]])
        noise = np.full(len(model.channels), 1e-3)
        bound = 1e3 * rms_bound(crlb_std(model, *ref, dof=3, noise_v=noise))[:2]
        return 1e3 * np.sqrt(np.mean(err**2, axis=0)), bound

    # the plain Fourier model: 272 / 526 um (the README's table), 52 / 73x the bound; its
    # error is the field's own (the magnets' errors), far above what the noise allows
    raw, raw_bound = rmse_and_bound(before, base, before["valid"])
    np.testing.assert_array_less([40, 55], raw / raw_bound)
    np.testing.assert_array_less(raw / raw_bound, [66, 92])
    # with the maps, over every valid sample: 9.5 / 11.6 um, 1.67 / 1.41x the bound (the
    # approach from the origin and the maps' holes are outside: the plain model's error there)
    assert after["valid"].mean() > 0.99
    cal, cal_bound = rmse_and_bound(after, mapped, after["valid"])
    np.testing.assert_array_less(cal / cal_bound, 1.8)
    # inside the mapped area (93.7 % of the samples): 1.33 / 1.19x the bound
    inside = after["valid"] & ((after["flags"] & F_OUTSIDE_MAP) == 0)
    assert inside.mean() > 0.9
    rmse_in, bound_in = rmse_and_bound(after, mapped, inside)
    np.testing.assert_array_less(rmse_in, 1.5 * bound_in)
    # no NaN pose marked valid, and the samples outside the maps are flagged and counted
    assert np.all(np.isfinite(after["x_mm"][after["valid"]]))
    assert after.meta["stats"]["events"]["outside_map"] > 0


@pytest.mark.parametrize("solver", ["nls", "ekf"])
def test_leaving_the_array_edge_and_coming_back(halbach, tmp_path, solver):
    import pandas as pd

    from magpipe.field.halbach import HalbachConfig
    from magpipe.simulate import Imperfections, simulate

    raster, _, models = halbach
    # the sample data's array (12 pitches, half-width ~311 mm) and platen; out past the edge
    # along x until every sensor is beyond it, then back over the calibrated area
    t = np.arange(6000) / 600.0
    x = 50.8 + 440.0 * np.sin(np.pi * t / t[-1]) ** 2
    traj = tmp_path / "out.csv"
    pd.DataFrame({"t_s": t, "x_mm": x, "y_mm": 50.8 + 0 * t, "theta_rad": 0 * t}).to_csv(traj, index=False)
    sim = raster.meta["simulation"]
    cfg = HalbachConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in sim["halbach"].items()})
    imp = Imperfections(**sim["imperfections"])
    log = tmp_path / "out.parquet"
    simulate("kawato3", log, trajectory=str(traj), field="halbach", halbach=cfg, imperfections=imp, seed=9)
    lg = read_log(log)
    # the run starts one pitch from the zero in x and y: say so (the start chooses the pitch)
    tr = estimate_log(lg, models[HARMONICS], solver, SolverSettings(start_x_mm=50.8, start_y_mm=50.8))
    valid = tr["valid"]
    assert np.median(np.abs(tr["x_mm"][:300] - x[:300])) < 1.0
    err = np.hypot(tr["x_mm"] - x, tr["y_mm"] - lg.reference["y_mm"])
    assert np.all(np.isfinite(tr["x_mm"][valid]))
    gone = x > 440  # every sensor 30 mm or more beyond the array's edge
    assert gone.sum() > 200
    assert valid[gone].mean() < 0.05  # nothing to measure there, and nothing claimed
    back = (t > 9.0) & (x < 100)  # over the array again, where the model was fitted
    assert back.sum() > 100
    assert valid[back].mean() > 0.9
    assert np.median(err[back & valid]) < 1.0  # tracking and the period count recovered
