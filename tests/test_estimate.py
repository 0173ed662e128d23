"""nls and glsdc against the truth of a simulation and the Cramer-Rao bound."""

import numpy as np
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.errors import ModelError
from magpipe.estimate import estimate_log
from magpipe.field.model import load_model
from magpipe.io.log import read_log
from magpipe.simulate import simulate
from magpipe.solvers.base import SolverSettings


def _errors(tr, lg):
    return np.column_stack(
        [
            tr["x_mm"] - lg.reference["x_mm"],
            tr["y_mm"] - lg.reference["y_mm"],
            tr["theta_rad"] - lg.reference["theta_rad"],
        ]
    )


@pytest.mark.parametrize("solver", ["nls", "glsdc"])
def test_rmse_at_the_bound_on_a_zigzag(solver, model_path, tmp_path):
    p = tmp_path / "zz.parquet"
    simulate("kawato3", p, trajectory="zigzag", duration_s=10, rate_hz=800, seed=21)
    lg = read_log(p)
    model = load_model(model_path)
    tr = estimate_log(lg, model, solver)
    err = _errors(tr, lg)[:, :2]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    bound = rms_bound(crlb_std(model, lg.reference["x_mm"], lg.reference["y_mm"]))
    assert tr["valid"].all()
    np.testing.assert_array_less(rmse, 1.10 * bound)
    np.testing.assert_array_less(0.85 * bound, rmse)  # an efficient estimator, not a smoother
    # the reported covariance is the bound at the estimate
    std = np.sqrt(np.mean(tr["std_x_mm"] ** 2))
    assert std == pytest.approx(bound[0], rel=0.05)
    # whole pitches were crossed (two pitches in x) and counted
    assert tr["periods_x"].max() >= 1
    np.testing.assert_array_equal(tr["periods_x"], np.floor(tr["x_mm"] / 50.8))
    far = np.abs(np.mod(lg.reference["x_mm"], 50.8) - 25.4) < 25.0  # away from a boundary
    np.testing.assert_array_equal(tr["periods_x"][far], np.floor(lg.reference["x_mm"][far] / 50.8))


def test_three_dof_tracks_rotation_of_16_degrees(model_path, tmp_path):
    p = tmp_path / "rot.parquet"
    simulate("kawato3", p, trajectory="rotation", duration_s=8, rate_hz=800, seed=22)
    lg = read_log(p)
    model = load_model(model_path)
    assert np.rad2deg(np.abs(lg.reference["theta_rad"]).max()) > 15.9
    tr = estimate_log(lg, model, "nls", SolverSettings(dof=3))
    err = _errors(tr, lg)
    bound = rms_bound(
        crlb_std(model, lg.reference["x_mm"], lg.reference["y_mm"], lg.reference["theta_rad"], dof=3)
    )
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert tr["valid"].all()
    np.testing.assert_array_less(rmse, 1.10 * bound)


def test_solvers_agree_with_each_other(model_path, circle_log):
    lg = read_log(circle_log)
    model = load_model(model_path)
    a = estimate_log(lg, model, "nls", SolverSettings(dof=3))
    b = estimate_log(lg, model, "glsdc", SolverSettings(dof=3))
    bound = crlb_std(model, a["x_mm"], a["y_mm"], a["theta_rad"], dof=3)
    d = np.abs(a["x_mm"] - b["x_mm"]) / bound[:, 0]
    # the same minimum: glsdc converges toward the nls solution, stopping where J falls by less
    # than tol_j (short of it after a long step, e.g. at a reversal)
    assert np.quantile(d, 0.99) < 0.2
    assert np.max(d) < 1.0


def test_global_acquisition_needs_no_initial_guess(model_path, tmp_path):
    p = tmp_path / "still.parquet"
    simulate("kawato3", p, trajectory="standstill", duration_s=0.5, rate_hz=800, seed=23)
    lg = read_log(p)
    # start guess a third of a pitch off: only the pitch is taken from it
    tr = estimate_log(lg, load_model(model_path), "nls", SolverSettings(start_x_mm=-15.0, start_y_mm=18.0))
    assert abs(tr["x_mm"][0] - lg.reference["x_mm"][0]) < 0.1
    assert abs(tr["y_mm"][0] - lg.reference["y_mm"][0]) < 0.1
    # a start one pitch over puts the run in that pitch
    tr2 = estimate_log(lg, load_model(model_path), "nls", SolverSettings(start_x_mm=50.8))
    assert tr2["x_mm"][0] - tr["x_mm"][0] == pytest.approx(50.8, abs=1e-3)
    assert tr2["periods_x"][0] == tr["periods_x"][0] + 1


def test_model_for_another_layout_is_refused(model_path, tmp_path):
    p = tmp_path / "lin.parquet"
    simulate("linear4", p, trajectory="standstill", duration_s=0.1, seed=1)
    with pytest.raises(ModelError, match="fitted for layout kawato3"):
        estimate_log(read_log(p), load_model(model_path), "nls")


@pytest.mark.parametrize("solver", ["nls", "glsdc"])
@pytest.mark.parametrize("dof", [2, 3])
def test_linear_shortcut_gives_the_iterated_estimate(solver, dof, model_path, tmp_path):
    # the shortcut finishes small steps on the linearized model: same poses within tol_mm
    p = tmp_path / "rot.parquet"
    simulate(
        "kawato3", p, trajectory="rotation" if dof == 3 else "zigzag", duration_s=2, rate_hz=800, seed=23
    )
    lg = read_log(p)
    model = load_model(model_path)
    fast = estimate_log(lg, model, solver, SolverSettings(dof=dof))
    slow = estimate_log(lg, model, solver, SolverSettings(dof=dof, linear_shortcut=False))
    assert fast["valid"].all() and slow["valid"].all()
    tol = SolverSettings().tol_mm
    d = np.abs(np.column_stack([fast["x_mm"] - slow["x_mm"], fast["y_mm"] - slow["y_mm"]]))
    d_th = np.abs(fast["theta_rad"] - slow["theta_rad"]) * 100.0
    if solver == "nls":
        assert d.max() <= tol and d_th.max() <= tol
    else:
        # GLSDC stops where J falls by less than tol_j: where that falls between the linear
        # and the evaluated cost, the two stop an iteration apart (more at a reversal, where
        # the loop runs long), a step of ~alpha 0.8^n the remaining distance
        same = fast["iterations"] == slow["iterations"]
        assert same.mean() > 0.95
        assert np.mean(np.abs(fast["iterations"] - slow["iterations"]) <= 1) > 0.99
        # (the difference carries on a few samples: GLSDC leans on its warm start); against
        # the noise-limited precision sigma: 99% within 0.15 sigma, all within sigma (at a
        # reversal, where J's fall is slow and the stopping rule loose, it is the rule's slack)
        sigma = np.median(slow["std_x_mm"])
        assert np.quantile(d, 0.99) < 0.15 * sigma and np.quantile(d_th, 0.99) < 0.15 * sigma
        assert d.max() < sigma
    np.testing.assert_allclose(
        fast["residual_rms_v"], slow["residual_rms_v"], rtol=0, atol=0.05 * max(model.noise_v)
    )
    assert np.any(fast["residual_rms_v"] != slow["residual_rms_v"])  # the shortcut was taken


def test_glsdc_closed_form_counts_the_iterations_of_the_loop():
    from magpipe.solvers.ls_steps import glsdc_linear_iterations

    rng = np.random.default_rng(5)
    for _ in range(200):
        # a linear least-squares problem: J(x) = |A x - b|^2, GLSDC from x = 0
        a = rng.standard_normal((6, 2))
        b = rng.standard_normal(6) * rng.uniform(0.1, 10)
        alpha = rng.uniform(0.05, 1.0)
        s = np.linalg.lstsq(a, b, rcond=None)[0]
        x = np.zeros(2)
        cost = np.sum(b**2)
        n = 0
        while n < 200:
            n += 1
            x1 = x + alpha * s * (1 - alpha) ** (n - 1)  # the GLSDC step from x (H fixed)
            c1 = np.sum((a @ x1 - b) ** 2)
            done = cost - c1 < 1e-2
            x, cost = x1, c1
            if done:
                break
        q = np.sum(b**2) - np.sum((a @ s - b) ** 2)
        n_lin, frac = glsdc_linear_iterations(q, alpha, 1e-2, 200)
        assert n_lin == n
        np.testing.assert_allclose(frac * s, x, atol=1e-12)
