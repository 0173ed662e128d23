"""ekf and ukf against the truth of a simulation, the Cramer-Rao bound and nls."""

from dataclasses import replace

import numpy as np
import pytest

from magpipe.crlb import crlb_std, rms_bound
from magpipe.errors import InputError
from magpipe.estimate import estimate_log
from magpipe.field.model import load_model
from magpipe.fit import fit_log
from magpipe.io.log import Log, read_log
from magpipe.simulate import simulate
from magpipe.solvers import common as C
from magpipe.solvers.base import SolverSettings, get_solver
from magpipe.solvers.kalman import amplitude_arrays
from magpipe.solvers.linalg import chol_psd, repair_cov

FILTERS = ["ekf", "ukf"]
PITCH = 50.8


def _errors(tr, lg):
    return np.column_stack(
        [
            tr["x_mm"] - lg.reference["x_mm"],
            tr["y_mm"] - lg.reference["y_mm"],
            tr["theta_rad"] - lg.reference["theta_rad"],
        ]
    )


def _bound(model, lg, dof=2, channels_ok=None):
    ref = lg.reference
    return crlb_std(model, ref["x_mm"], ref["y_mm"], ref["theta_rad"], dof=dof, channels_ok=channels_ok)


def _no_nan_marked_valid(tr):
    v = tr["valid"]
    assert np.all(np.isfinite(tr["x_mm"][v])) and np.all(np.isfinite(tr["y_mm"][v]))
    assert np.all(np.isfinite(tr["theta_rad"][v]))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Seeded kawato3 logs (Fourier field, 1 mV noise) of the trajectories the tests use."""
    d = tmp_path_factory.mktemp("kalman")
    runs = {
        "standstill": (2.0, 41),
        "zigzag": (8.0, 42),
        "circle": (8.0, 43),
        "fast": (2.0, 44),
        "rotation": (8.0, 45),
    }
    out = {}
    for name, (dur, seed) in runs.items():
        p = d / f"{name}.parquet"
        simulate("kawato3", p, trajectory=name, duration_s=dur, rate_hz=800, seed=seed)
        out[name] = read_log(p)
    return out


@pytest.fixture(scope="module")
def model(model_path):
    return load_model(model_path)


@pytest.mark.parametrize("solver", FILTERS)
def test_standstill_beats_the_per_sample_bound(solver, model, logs):
    lg = logs["standstill"]
    bound = rms_bound(_bound(model, lg))
    tr = estimate_log(lg, model, solver)
    assert tr["valid"].all()
    rmse = np.sqrt(np.mean(_errors(tr, lg)[:, :2] ** 2, axis=0))
    np.testing.assert_array_less(rmse, bound)
    # a process noise that fits a platen at rest averages over many samples
    tr = estimate_log(lg, model, solver, SolverSettings(accel_std_mm_s2=10.0))
    rmse = np.sqrt(np.mean(_errors(tr, lg)[50:, :2] ** 2, axis=0))
    np.testing.assert_array_less(rmse, 0.5 * bound)
    # the filter's own std is honest about it
    std = np.sqrt(np.mean(tr["std_x_mm"][50:] ** 2))
    assert std == pytest.approx(rmse[0], rel=0.3)


@pytest.mark.parametrize("solver", FILTERS)
@pytest.mark.parametrize("trajectory, dof", [("zigzag", 2), ("circle", 3)])
def test_agrees_with_nls_and_the_reference(solver, trajectory, dof, model, logs):
    lg = logs[trajectory]
    st = SolverSettings(dof=dof)
    kf = estimate_log(lg, model, solver, st)
    ls = estimate_log(lg, model, "nls", st)
    assert kf["valid"].all()
    sig = _bound(model, lg, dof)
    for col, q in (("x_mm", 0), ("y_mm", 1)):
        d = np.abs(kf[col] - ls[col]) / sig[:, q]
        assert np.percentile(d, 99) < 4.0 and d.max() < 8.0
    rmse = np.sqrt(np.mean(_errors(kf, lg)[:, :dof] ** 2, axis=0))
    np.testing.assert_array_less(rmse, 1.05 * rms_bound(sig))
    # the zigzag turns round in one sample: a maneuver, followed without losing lock
    ev = kf.meta["stats"]["events"]
    assert ev["lost_lock"] == 0 and ev["invalid"] == 0


@pytest.mark.parametrize("solver", FILTERS)
@pytest.mark.parametrize("every", [1, 2])
def test_fast_motion_slips_no_period(solver, every, model, logs):
    lg = logs["fast"].slice(slice(None, None, every))
    x = lg.reference["x_mm"]
    # 0.4 pitch per sample at the top; every other sample, 0.8, where the plain rule
    # (the wrapped phase difference) would count one pitch short
    assert np.abs(np.diff(x)).max() > 0.39 * every * PITCH
    tr = estimate_log(lg, model, solver)
    assert tr["valid"].all()
    err = _errors(tr, lg)[:, :2]
    assert np.abs(err).max() < 1.0
    rmse = np.sqrt(np.mean(err**2, axis=0))
    np.testing.assert_array_less(rmse, 1.1 * rms_bound(_bound(model, lg)))
    assert tr["periods_x"][-1] > 150  # the run crosses hundreds of pitches
    far = np.abs(np.mod(x, PITCH) - PITCH / 2) < PITCH / 2 - 0.5  # away from a boundary
    np.testing.assert_array_equal(tr["periods_x"][far], np.floor(x[far] / PITCH))


@pytest.mark.parametrize("solver", FILTERS)
def test_three_dof_tracks_sixteen_degrees(solver, model, logs):
    lg = logs["rotation"]
    assert np.rad2deg(np.abs(lg.reference["theta_rad"]).max()) > 15.9
    tr = estimate_log(lg, model, solver, SolverSettings(dof=3))
    assert tr["valid"].all()
    sig = _bound(model, lg, dof=3)
    err = _errors(tr, lg)
    rmse = np.sqrt(np.mean(err**2, axis=0))
    np.testing.assert_array_less(rmse, 1.05 * rms_bound(sig))
    assert np.percentile(np.abs(err[:, 2]) / sig[:, 2], 99.9) < 4.0
    assert np.all(tr["std_theta_rad"] > 0)


@pytest.mark.parametrize("solver", FILTERS)
def test_missing_readings(solver, model, logs):
    lg = logs["zigzag"]
    t = lg.t_s
    one = (t >= 0.9) & (t < 1.4)  # inside a leg (10 of 0.8 s): constant velocity across
    black = (t >= 3.3) & (t < 3.8)
    v = lg.readings_v.copy()
    v[one, 2] = np.nan
    v[black] = np.nan
    lg2 = replace(lg, readings_v=v)
    tr = estimate_log(lg2, model, solver)
    _no_nan_marked_valid(tr)
    valid = tr["valid"]
    # one channel short: still measured, at the bound of the channels left
    assert valid[one].all()
    ok = np.isfinite(v)
    sig_one = rms_bound(_bound(model, lg, channels_ok=ok)[one])
    err = _errors(tr, lg)[:, :2]
    np.testing.assert_array_less(np.sqrt(np.mean(err[one] ** 2, axis=0)), 1.2 * sig_one)
    # nothing read: propagated, not valid, flagged
    assert not valid[black].any()
    assert np.all(tr["flags"][black] & C.F_PREDICTED)
    assert tr.meta["stats"]["events"]["predicted"] == black.sum()
    # back within the bound right after; the prediction kept the period count
    after = (t >= 3.8) & (t < 4.3)
    assert valid[after].all()
    assert tr["flags"][np.argmax(after)] & C.F_ACQUIRED  # too uncertain for a local update
    sig = _bound(model, lg)
    assert np.all(np.abs(err[after]) < 5 * sig[after])
    np.testing.assert_array_less(np.sqrt(np.mean(err[after] ** 2, axis=0)), 1.2 * rms_bound(sig[after]))


@pytest.mark.parametrize("solver", FILTERS)
def test_spikes_are_rejected_per_channel(solver, model, logs):
    lg = logs["zigzag"]
    rng = np.random.default_rng(7)
    v = lg.readings_v.copy()
    hit = rng.choice(len(lg), size=40, replace=False)
    ch = rng.integers(0, v.shape[1], size=40)
    v[hit, ch] += rng.choice([-0.05, 0.05], size=40)  # 50 sigma
    tr = estimate_log(replace(lg, readings_v=v), model, solver)
    assert tr["valid"].all()
    assert np.all(tr["flags"][hit] & C.F_REJECTED)
    assert sum(tr.meta["stats"]["rejected"].values()) == 40
    ok = np.ones(v.shape, dtype=bool)
    ok[hit, ch] = False  # the bound of the channels left
    err = _errors(tr, lg)[:, :2]
    assert np.all(np.abs(err) < 5 * _bound(model, lg, channels_ok=ok))


@pytest.mark.parametrize("solver", FILTERS)
def test_lost_lock_is_reacquired_around_the_prediction(solver, model, logs):
    lg = logs["zigzag"]
    t = lg.t_s
    v = lg.readings_v.copy()
    rng = np.random.default_rng(8)
    junk = (t >= 2.0) & (t < 2.1)
    v[junk] = rng.normal(0.0, 0.3, (junk.sum(), v.shape[1]))  # readings no pose explains
    v[(t >= 5.0) & (t < 5.002)] = 1e6
    v[t >= 6.0, 3] = np.inf
    tr = estimate_log(replace(lg, readings_v=v), model, solver, SolverSettings(dof=3))
    _no_nan_marked_valid(tr)
    ev = tr.meta["stats"]["events"]
    assert ev["lost_lock"] >= 1 and ev["reacquired"] >= 1
    assert tr["valid"][junk].mean() < 0.05
    after = t >= 2.2
    err = np.hypot(*_errors(tr, lg)[:, :2].T)
    assert tr["valid"][after].mean() > 0.99
    assert err[after & tr["valid"]].max() < 0.5  # the right pitch: no whole-pitch error


@pytest.mark.parametrize("solver", FILTERS)
def test_batches_and_variable_rates(solver, model, logs):
    lg = logs["circle"]
    st = SolverSettings(dof=3)
    whole = estimate_log(lg, model, solver, st)
    parts = estimate_log(lg, model, solver, st, batch_rows=777)
    for col in ("x_mm", "y_mm", "theta_rad", "std_x_mm", "nis"):
        np.testing.assert_array_equal(whole[col], parts[col])
    # irregular sampling: about half the samples, at random
    keep = np.random.default_rng(9).random(len(lg)) < 0.5
    sub = lg.slice(keep)
    tr = estimate_log(sub, model, solver, st)
    assert tr["valid"].all()
    rmse = np.sqrt(np.mean(_errors(tr, sub)[:, :2] ** 2, axis=0))
    np.testing.assert_array_less(rmse, 1.05 * rms_bound(_bound(model, sub, 3))[:2])


@pytest.fixture(scope="module")
def linear4(tmp_path_factory):
    """The patent's field Bz = A sin(X + a) + B sin(Y + b) on four Bz sensors, fitted."""
    d = tmp_path_factory.mktemp("amp")
    fit_p = d / "fit.parquet"
    simulate(
        "linear4", fit_p, trajectory="zigzag", duration_s=4.0, seed=51, basis="separable", harmonics=(1,)
    )
    model = fit_log(fit_p, "separable", (1,)).model
    p = d / "run.parquet"
    simulate("linear4", p, trajectory="zigzag", duration_s=8.0, seed=52, basis="separable", harmonics=(1,))
    lg = read_log(p)
    return model, replace(lg, readings_v=1.1 * lg.readings_v)  # a field 10% stronger


@pytest.mark.parametrize("solver", FILTERS)
def test_amplitude_states_learn_a_stronger_field(solver, linear4):
    model, lg = linear4
    tr = estimate_log(lg, model, solver, SolverSettings(estimate_amplitude=True))
    _no_nan_marked_valid(tr)
    assert tr["valid"][1:].all()
    late = slice(len(lg) // 2, None)
    for col in ("amp_a", "amp_b"):
        assert np.mean(tr[col][late]) == pytest.approx(1.1, abs=0.005)
    err = np.hypot(*_errors(tr, lg)[late, :2].T)
    bound = np.hypot(*rms_bound(_bound(model, lg)[late]))
    assert np.sqrt(np.mean(err**2)) < 1.3 * bound
    # without them the model misfits the readings: most samples fail the checks
    plain = estimate_log(lg, model, solver)
    assert plain["valid"].mean() < 0.5


def test_amplitude_split_adds_up_to_the_model(linear4, model):
    for m in (linear4[0], model):
        arrays = m.arrays()
        mx, my = amplitude_arrays(arrays)
        np.testing.assert_array_equal(mx.coef + my.coef, arrays.coef)
        assert np.all(mx.offset == 0) and np.all(my.offset == 0)


def test_check_takes_estimate_amplitude(model):
    st = SolverSettings(estimate_amplitude=True)
    for name in FILTERS:
        get_solver(name).check(model, st)
    with pytest.raises(InputError, match="estimate-amplitude"):
        get_solver("nls").check(model, st)
    with pytest.raises(InputError, match="ukf_alpha must be positive"):
        get_solver("ukf").check(model, SolverSettings(ukf_alpha=0.0))


@pytest.mark.parametrize("solver", FILTERS)
@pytest.mark.parametrize(
    "settings",
    [
        SolverSettings(accel_std_mm_s2=1e-6),  # a covariance that collapses
        SolverSettings(accel_std_mm_s2=1e7),  # one that hardly constrains
        SolverSettings(ukf_alpha=1e-3, ukf_kappa=-3.9),  # a centre weight of -1e6 (ukf)
    ],
)
def test_extreme_settings_never_break_a_run(solver, settings, model, logs):
    lg = logs["circle"]
    tr = estimate_log(lg, model, solver, replace(settings, dof=3))
    _no_nan_marked_valid(tr)
    assert tr["valid"].mean() > 0.9
    assert np.all(np.isfinite(tr["std_x_mm"]))


def test_cholesky_never_fails():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 5))
    spd = a @ a.T
    l = np.zeros((5, 5))
    assert chol_psd(spd, 5, l) == 0
    np.testing.assert_allclose(l @ l.T, spd, rtol=1e-12, atol=1e-12)
    bad = spd.copy()
    bad[0, 0] = -1.0  # indefinite
    assert chol_psd(bad, 5, l) in (1, 2)
    assert np.all(np.isfinite(l)) and np.all(np.diag(l) > 0)
    p = np.outer(a[0], a[0])  # rank one, roundoff makes it indefinite
    repair_cov(p, 5, l)
    assert np.all(np.linalg.eigvalsh(p) > -1e-12 * np.trace(p))
    nan = np.full((3, 3), np.nan)
    assert chol_psd(nan, 3, l) == 2 and np.all(np.isfinite(l[:3, :3]))


@pytest.mark.parametrize("basis, harmonics", [("separable", (1, 5)), ("full", (1, 3))])
def test_a_low_rate_ukf_uses_each_sample_as_the_ekf_does(basis, harmonics, tmp_path):
    """At 300 Hz with the default process noise the prediction is ~0.3 mm wide, a hundred
    times the fix: sigma points spread over it see the field's curvature as noise (a 2.4 um
    fix came out at 9 um where a channel sat at its field's extremum).  Standing still at
    poses over a pitch, on readings made from the model itself (superposed: the separable
    basis; a product field: the full one): the ukf's error and its own std as the ekf's and
    the per-sample bound."""
    p = tmp_path / "fit.parquet"
    simulate(
        "kawato3",
        p,
        trajectory="raster",
        duration_s=20,
        rate_hz=500,
        seed=7,
        basis=basis,
        harmonics=harmonics,
    )
    model = fit_log(p, basis, harmonics).model
    model = replace(model, noise_v=np.full(len(model.channels), 1e-3))  # the readings' noise
    rng = np.random.default_rng(3)
    n = 150
    t = np.arange(n) / 300.0
    lay = read_log(p).layout
    rms = {"ekf": [], "ukf": []}
    std = {"ekf": [], "ukf": []}
    bounds = []
    for gx in np.linspace(0.0, PITCH, 5, endpoint=False):
        for gy in np.linspace(0.0, PITCH, 5, endpoint=False):
            x0, y0 = 3.1 + gx, 1.7 + gy
            x, y = np.full(n, x0), np.full(n, y0)
            h, _ = model.predict(x, y, 0.0 * x)
            ref = {"t_s": t, "x_mm": x, "y_mm": y, "theta_rad": 0.0 * x}
            lg = Log(t, h + rng.normal(0.0, 1e-3, h.shape), lay, ref, {})
            bounds.append(crlb_std(model, x[:1], y[:1], 0.0, 2)[0])
            for s in rms:
                tr = estimate_log(lg, model, s, SolverSettings(start_x_mm=x0, start_y_mm=y0))
                assert tr["valid"].all()
                e = _errors(tr, lg)[20:, :2]
                rms[s].append(np.sqrt(np.mean(e**2, axis=0)))
                std[s].append([np.mean(tr["std_x_mm"][20:]), np.mean(tr["std_y_mm"][20:])])
    r_ekf, r_ukf = np.array(rms["ekf"]), np.array(rms["ukf"])
    s_ukf, b = np.array(std["ukf"]), np.array(bounds)
    np.testing.assert_array_less(s_ukf, 1.1 * b)  # its std at the bound at every pose
    np.testing.assert_array_less(r_ukf, 1.35 * b)  # 130 samples: the rms within ~25 % of sigma
    assert np.sqrt(np.mean(r_ukf**2)) < 1.1 * np.sqrt(np.mean(r_ekf**2))
