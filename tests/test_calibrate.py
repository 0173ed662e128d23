"""2D calibration tables: build, apply, and estimate with a table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import magpipe.lut_build as lut_build_mod
from magpipe.calibrate import apply_cal, build_lut, calibrate
from magpipe.caltable import F_OUTSIDE_TABLE, CalTable, load_caltable
from magpipe.crlb import crlb_std, rms_bound
from magpipe.errors import FormatError, InputError, ModelError
from magpipe.estimate import estimate, estimate_log
from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.io.table import read_columns, read_meta
from magpipe.io.trajectory import Trajectory
from magpipe.layout import load_layout
from magpipe.simulate import default_truth_model, simulate
from magpipe.solvers.base import SolverSettings
from magpipe.trajectories import trajectory_poses

RATE = 800.0


def _lissajous(t, rotate):
    x = 50.8 + 35 * np.sin(2 * np.pi * t / 7.3)
    y = 50.8 + 35 * np.sin(2 * np.pi * t / 5.1 + 0.7)
    th = np.deg2rad(4.0) * np.sin(2 * np.pi * t / 6) if rotate else np.zeros_like(t)
    return pd.DataFrame({"t_s": t, "x_mm": x, "y_mm": y, "theta_rad": th})


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """Calibration rasters and different runs over the same area, with and without rotation."""
    d = tmp_path_factory.mktemp("calibrate")
    lay = load_layout("kawato3")
    # 60 s rasters (170 mm/s): slow enough for nls to track every line without re-acquiring
    t = np.arange(0.0, 60.0, 1 / RATE)
    p = trajectory_poses("raster", t, 60.0, lay.pitch_mm, RATE)
    pd.DataFrame({"t_s": t, "x_mm": p[:, 0], "y_mm": p[:, 1]}).to_csv(d / "r0.csv", index=False)
    t = np.arange(0.0, 15.0, 1 / RATE)
    _lissajous(t, True).to_csv(d / "l3.csv", index=False)
    _lissajous(t, False).to_csv(d / "l0.csv", index=False)
    simulate(lay, d / "raster.parquet", trajectory="raster", duration_s=60.0, seed=1)
    simulate(lay, d / "r0.parquet", trajectory=str(d / "r0.csv"), seed=1)
    simulate(lay, d / "l3.parquet", trajectory=str(d / "l3.csv"), seed=2)
    simulate(lay, d / "l0.parquet", trajectory=str(d / "l0.csv"), seed=2)
    return {"dir": d, "layout": lay, "truth": default_truth_model(lay)}


def _rmse(tr, log, keys=("x_mm", "y_mm")):
    v = np.asarray(tr["valid"], bool)
    return np.array([np.sqrt(np.mean((log.reference[k] - tr[k])[v] ** 2)) for k in keys])


def _distort(tr):
    """A fake distorted estimate: a smooth, non-periodic error of a few hundred um."""
    c = dict(tr.columns)
    x, y = c["x_mm"], c["y_mm"]
    c["x_mm"] = x + 0.3 * np.sin(2 * np.pi * x / 100) + 0.1 * np.cos(2 * np.pi * y / 70)
    c["y_mm"] = y + 0.2 * np.sin(2 * np.pi * (x + y) / 120)
    return Trajectory(c, tr.meta)


def test_table_removes_an_injected_error_on_another_run(sims):
    """Done when: a smooth injected error is removed to within noise on a different run."""
    d = sims["dir"]
    cal, test = read_log(d / "raster.parquet"), read_log(d / "l3.parquet")
    model = fit_log(cal).model
    st = SolverSettings(dof=3)
    tr_cal = estimate_log(cal, model, "nls", st)
    x0, y0 = test.reference["x_mm"][0], test.reference["y_mm"][0]
    tr_test = estimate_log(test, model, "nls", SolverSettings(dof=3, start_x_mm=x0, start_y_mm=y0))
    table = build_lut(_distort(tr_cal), cal, cell_mm=2.0)
    assert table.quantities == ("x", "y", "theta")
    noise = _rmse(tr_test, test)
    before = _rmse(_distort(tr_test), test)
    out = table.apply(_distort(tr_test))
    after = _rmse(out, test)
    print(f"noise {1e3 * noise} um, injected {1e3 * before} um, corrected {1e3 * after} um")
    assert np.all(before > 5 * noise)
    assert np.all(after < 1.1 * noise)
    assert out["valid"].mean() > 0.99  # the run stays inside the table
    th = ("theta_rad",)
    assert _rmse(out, test, th)[0] < 1.25 * _rmse(tr_test, test, th)[0]
    assert out.meta["caltable"]["kind"] == "lut"


def test_estimate_with_caltable_end_to_end(sims, tmp_path):
    """Kawato-Kim's case: 2 DOF, a model without the 5th harmonic, a periodic table."""
    d = sims["dir"]
    cal = read_log(d / "r0.parquet")
    fit_log(cal, harmonics=(1,)).model.save(tmp_path / "m1.json")
    estimate(
        d / "r0.parquet", tmp_path / "m1.json", tmp_path / "r0_traj.parquet", "nls", SolverSettings(dof=2)
    )
    res = calibrate(
        tmp_path / "r0_traj.parquet",
        d / "r0.parquet",
        tmp_path / "cal.parquet",
        cell_mm=1.0,
        periodic=True,
        fill="nearest",
    )
    assert "folded into one pitch" in res.summary()
    test = read_log(d / "l0.parquet")
    x0, y0 = test.reference["x_mm"][0], test.reference["y_mm"][0]
    st = SolverSettings(dof=2, start_x_mm=x0, start_y_mm=y0)
    estimate(d / "l0.parquet", tmp_path / "m1.json", tmp_path / "a.parquet", "nls", st)
    r = estimate(
        d / "l0.parquet",
        tmp_path / "m1.json",
        tmp_path / "b.parquet",
        "nls",
        st,
        caltable=tmp_path / "cal.parquet",
    )
    assert r.valid == r.samples
    cols = ["x_mm", "y_mm", "valid", "flags"]
    a, _ = read_columns(tmp_path / "a.parquet", cols)
    b, meta = read_columns(tmp_path / "b.parquet", cols)
    assert meta["caltable"]["path"] == str(tmp_path / "cal.parquet")
    assert meta["caltable"]["built_from"]["trajectory"] == str(tmp_path / "r0_traj.parquet")
    poses = test.ref_pose()
    bound = rms_bound(crlb_std(sims["truth"], *poses.T, dof=2, noise_v=1e-3))
    before, after = _rmse(a, test), _rmse(b, test)
    print(f"bound {1e3 * bound} um, before {1e3 * before} um, after {1e3 * after} um")
    assert np.all(before > 6 * bound)
    assert np.all(after < 1.5 * bound)
    # the same table applied to the file afterwards gives the same trajectory
    apply_cal(tmp_path / "a.parquet", tmp_path / "cal.parquet", tmp_path / "c.parquet")
    c, meta_c = read_columns(tmp_path / "c.parquet", cols)
    assert np.allclose(c["x_mm"], b["x_mm"], atol=1e-12)
    assert meta_c["caltable"]["applied"]["corrected"] == len(c["x_mm"])


# -- the table's arithmetic on a hand-made trajectory ---------------------------------


def _hand_made(n=4000, seed=0, dof=2, fingerprint="f" * 16):
    """A trajectory and its reference: estimates on [0, 10) x [0, 6) mm, known errors."""
    from magpipe.io.log import Log

    rng = np.random.default_rng(seed)
    lay = load_layout("kawato3")
    t = np.arange(n) / RATE
    xe, ye = rng.uniform(0, 10, n), rng.uniform(0, 6, n)
    the = rng.normal(0, 0.01, n)
    ex, ey, eth = 0.01 * xe + rng.normal(0, 1e-3, n), -0.02 + rng.normal(0, 1e-3, n), rng.normal(0, 1e-4, n)
    xr, yr, thr = xe + ex, ye + ey, the + eth
    cols = {
        "t_s": t,
        "x_mm": xe,
        "y_mm": ye,
        "theta_rad": the,
        "periods_x": np.zeros(n, np.int64),
        "periods_y": np.zeros(n, np.int64),
        "valid": np.ones(n, bool),
        "flags": np.zeros(n, np.int64),
    }
    meta = {
        "format": "magpipe.trajectory/1",
        "solver": "nls",
        "settings": {"dof": dof},
        "model": {"fingerprint": fingerprint},
        "layout": lay.to_dict(),
    }
    log = Log(t, np.zeros((n, len(lay.channels))), lay, {"x_mm": xr, "y_mm": yr, "theta_rad": thr})
    return Trajectory(cols, meta), log


def test_cell_statistics_match_a_direct_computation(monkeypatch):
    tr, log = _hand_made(dof=3)
    monkeypatch.setattr(lut_build_mod, "BATCH_ROWS", 333)  # several batches: merged statistics, joins
    tab = build_lut(tr, log, cell_mm=2.0, min_count=3)
    assert tab.shape == (5, 3)
    assert np.allclose(tab.origin_mm, [0.0, 0.0])
    df = pd.DataFrame(
        {
            "ix": np.floor(tr["x_mm"] / 2).astype(int),
            "iy": np.floor(tr["y_mm"] / 2).astype(int),
            "ex": log.reference["x_mm"] - tr["x_mm"],
            "eth": log.reference["theta_rad"] - tr["theta_rad"],
        }
    )
    g = df.groupby(["ix", "iy"])
    for (i, j), row in g.agg(["mean", "std", "count"]).iterrows():
        assert tab.count[i, j] == row[("ex", "count")]
        assert np.isclose(tab.err["x"][i, j], row[("ex", "mean")], rtol=0, atol=1e-12)
        assert np.isclose(tab.std["x"][i, j], row[("ex", "std")], rtol=1e-9)
        assert np.isclose(tab.err["theta"][i, j], row[("eth", "mean")], rtol=0, atol=1e-12)
    assert tab.meta["stats"]["samples"] == 4000


def test_table_file_round_trip_and_columns(tmp_path):
    tr, log = _hand_made()
    tab = build_lut(tr, log, cell_mm=2.0)
    tab.save(tmp_path / "cal.parquet")
    meta = read_meta(tmp_path / "cal.parquet")
    assert meta["format"] == "magpipe.caltable/1"
    assert meta["grid"] == {
        **meta["grid"],
        "origin_mm": [0.0, 0.0],
        "step_mm": [2.0, 2.0],
        "shape": [5, 3],
        "periodic": False,
    }
    assert meta["built_from"]["model_fingerprint"] == "f" * 16
    assert meta["outside"] == "invalid" and meta["fill"] == "none"
    cols, _ = read_columns(
        tmp_path / "cal.parquet",
        ["ix", "iy", "x_mm", "y_mm", "err_x_um", "err_y_um", "count", "std_x_um", "std_y_um", "filled"],
    )
    assert np.allclose(cols["x_mm"], 1.0 + 2.0 * cols["ix"])
    back = load_caltable(tmp_path / "cal.parquet")
    assert np.array_equal(back.count, tab.count)
    for q in ("x", "y"):
        assert np.allclose(back.err[q], tab.err[q], rtol=1e-12, equal_nan=True)
    assert back.quantities == ("x", "y")  # a 2-DOF run: no theta table
    # the mean error ~ 0.01 x - (-0.02): about 10 um per mm, 20 um in y
    assert np.allclose(cols["err_y_um"], -20.0, atol=2.0)


def test_fill_rules():
    tr, log = _hand_made(n=400)
    keep = ~((tr["x_mm"] >= 4) & (tr["x_mm"] < 6) & (tr["y_mm"] >= 2) & (tr["y_mm"] < 4))
    tr = Trajectory({k: v[keep] for k, v in tr.columns.items()}, tr.meta)
    log = log.slice(keep)
    none = build_lut(tr, log, cell_mm=2.0, min_count=3)
    assert none.count[2, 1] < 3 and np.isnan(none.err["x"][2, 1]) and not none.filled.any()
    near = build_lut(tr, log, cell_mm=2.0, min_count=3, fill="nearest")
    assert near.filled[2, 1] and near.filled.sum() == 1
    neighbours = [near.err["x"][i, j] for i, j in ((1, 1), (3, 1), (2, 0), (2, 2))]
    assert near.err["x"][2, 1] in neighbours
    # with fill none, a sample whose interpolation touches the empty cell is outside
    c = none.apply_columns(
        {
            "x_mm": np.array([5.0, 9.0]),
            "y_mm": np.array([3.0, 5.0]),
            "valid": np.array([True, True]),
            "flags": np.zeros(2, np.int64),
        }
    )
    assert c["valid"].tolist() == [False, True]
    assert (c["flags"] & F_OUTSIDE_TABLE).tolist() == [F_OUTSIDE_TABLE, 0]


def _flat_table(outside="invalid"):
    err = {"x": np.full((2, 2), 0.01), "y": np.array([[0.0, 0.0], [0.02, 0.02]])}
    return CalTable(
        origin_mm=np.array([0.0, 0.0]),
        step_mm=np.array([1.0, 1.0]),
        periodic=False,
        pitch_mm=50.8,
        err=err,
        std={q: np.zeros((2, 2)) for q in err},
        count=np.full((2, 2), 9),
        filled=np.zeros((2, 2), bool),
        meta={},
        outside=outside,
    )


def test_bilinear_inside_and_the_outside_policy():
    x = np.array([0.5, 1.0, 1.5, 1.9, 2.5, -1.0, np.nan])
    y = np.array([0.5, 0.5, 0.5, 1.9, 1.0, 1.0, 1.0])
    cols = {"x_mm": x, "y_mm": y, "valid": np.ones(7, bool), "flags": np.full(7, 2, np.int64)}
    inv = _flat_table("invalid").apply_columns(cols)
    # y error: 0 at centre x=0.5, 0.02 at x=1.5, linear between, constant beyond the centres
    assert np.allclose(inv["y_mm"][:4] - y[:4], [0.0, 0.01, 0.02, 0.02])
    assert np.allclose(inv["x_mm"][:4] - x[:4], 0.01)
    assert inv["valid"].tolist() == [True] * 4 + [False, False, True]  # NaN: left as it was
    assert (inv["flags"] == [2, 2, 2, 2, 2 | F_OUTSIDE_TABLE, 2 | F_OUTSIDE_TABLE, 2]).all()
    assert np.array_equal(inv["x_mm"][4:6], x[4:6])  # never extrapolated
    clamp = _flat_table("clamp").apply_columns(cols)
    assert clamp["valid"].tolist() == [True] * 7
    assert np.allclose(clamp["y_mm"][4:6] - y[4:6], [0.02, 0.0])  # the nearest edge's value
    assert (clamp["flags"][4:6] & F_OUTSIDE_TABLE).all()
    assert cols["x_mm"] is x and np.isnan(x[-1])  # the input is not modified


def test_periodic_table_folds_positions():
    tr, log = _hand_made()
    tab = build_lut(tr, log, cell_mm=1.0, periodic=True, fill="nearest")
    assert tab.shape == (51, 51) and np.isclose(tab.step_mm[0], 50.8 / 51)
    near, _ = tab.correction(np.array([3.3, 3.3 + 50.8, 3.3 - 2 * 50.8]), np.full(3, 2.2))
    assert np.allclose(near[0], near[1]) and np.allclose(near[0], near[2])
    # periods are recounted from the corrected position
    cols = {
        "x_mm": np.array([50.8 - 1e-3]),
        "y_mm": np.array([1.0]),
        "periods_x": np.array([0]),
        "periods_y": np.array([0]),
        "valid": np.array([True]),
        "flags": np.array([0]),
    }
    big = CalTable(
        origin_mm=np.zeros(2),
        step_mm=np.full(2, 50.8 / 4),
        periodic=True,
        pitch_mm=50.8,
        err={"x": np.full((4, 4), 0.01), "y": np.zeros((4, 4))},
        std={"x": np.zeros((4, 4)), "y": np.zeros((4, 4))},
        count=np.full((4, 4), 9),
        filled=np.zeros((4, 4), bool),
    )
    out = big.apply_columns(cols)
    assert out["periods_x"][0] == 1 and out["valid"][0]


def test_compatibility_checks(sims):
    tr, log = _hand_made(dof=2)
    tab = build_lut(tr, log, cell_mm=2.0)
    model = sims["truth"]
    with pytest.raises(ModelError, match="the table was built for model f{16}"):
        tab.check_compatible(model, "cal.parquet")
    other = dict(tr.meta, layout=load_layout("linear4").to_dict())
    with pytest.raises(ModelError, match="the table was built for layout kawato3"):
        tab.check_trajectory(other, "t.parquet", "cal.parquet")
    three = dict(tr.meta, settings={"dof": 3})
    with pytest.raises(ModelError, match="built from a 2-DOF estimate"):
        tab.check_trajectory(three, "t.parquet", "cal.parquet")
    done = dict(tr.meta, caltable={"path": "old.parquet"})
    with pytest.raises(ModelError, match="already corrected by old.parquet"):
        tab.check_trajectory(done, "t.parquet", "cal.parquet")
    tab.force = True
    tab.check_compatible(model, "cal.parquet")
    tab.check_trajectory(other, "t.parquet", "cal.parquet")


def test_build_errors():
    tr, log = _hand_made()
    with pytest.raises(InputError, match="cell size must be a positive number of mm; got 0"):
        build_lut(tr, log, cell_mm=0)
    with pytest.raises(InputError, match="fill must be one of none, nearest; got 'x'"):
        build_lut(tr, log, fill="x")
    with pytest.raises(InputError, match="no cell holds 10000 valid samples"):
        build_lut(tr, log, min_count=10000)
    shifted = log.slice(slice(None))
    shifted.t_s = shifted.t_s + 0.5 / RATE
    with pytest.raises(InputError, match=r"row 1, column t_s: no reference sample at t_s = 0\.0"):
        build_lut(tr, shifted)
    from magpipe.io.log import Log

    no_ref = Log(log.t_s, log.readings_v, log.layout, {}, {})
    with pytest.raises(InputError, match="the reference log has no column x_mm"):
        build_lut(tr, no_ref)
    bare = Trajectory(tr.columns, {"format": "magpipe.trajectory/1"})
    with pytest.raises(FormatError, match="trajectory metadata has no layout or model"):
        build_lut(bare, log)
    with pytest.raises(InputError, match="a calibration table needs the trajectory"):
        calibrate(None, log, None)
    with pytest.raises(InputError, match="field calibration needs the model"):
        calibrate(None, log, None, kind="field")
