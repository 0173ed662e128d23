"""The physical sensor model fitted with the field maps, against a simulation's truth.

The truth is a potential field (Bx, By, Bz from one scalar potential, written down here in
closed form), read by a head with +-2 % gains, +-20 mV offsets and axes up to 1 deg off in
and out of plane (the simulator's draws).  A calibration run that turns by +-5 deg
determines each two-axis sensor's gain ratio, the angle between its axes and both tilts, and
(the maps held curl-free) the axes' common rotation;
one that does not turn must say so.
"""

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from magpipe.field.kernels import predict_many
from magpipe.field.model import FieldModel, make_terms
from magpipe.field.sensor_axes import channel_vectors, laplace_z
from magpipe.fieldmap import fit_field_map
from magpipe.fit import fit_log
from magpipe.io.log import read_log
from magpipe.layout import load_layout
from magpipe.simulate import Imperfections, simulate

HARMONICS = (1, 3, 5)
K = 2 * np.pi / 50.8


def _potential_truth(lay):
    """A separable potential field: phi = sum_h a_h cos(h k X) + b_h sin(h k X) + (same in Y),
    B = -grad phi in the plane and Bz = h k phi_h (each term decays as exp(-h k z))."""
    terms = make_terms("separable", HARMONICS)
    rng = np.random.default_rng(5)
    coef = np.zeros((len(lay.sensors), 3, len(terms)))
    for si in range(len(lay.sensors)):
        for h, amp in zip(HARMONICS, (2.5, 0.3, 0.1), strict=True):  # V, a Halbach matrix at 2.5 mm
            hk = h * K
            a, b, c, d = rng.normal(0, amp / hk, 4)  # phi's cos/sin coefficients in X and Y
            ix = {tuple(t): i for i, t in enumerate(terms.tolist())}
            coef[si, 0, ix[(h, 1, 0, 0)]] = a * hk  # -d/dX a cos = a hk sin
            coef[si, 0, ix[(h, 0, 0, 0)]] = -b * hk  # -d/dX b sin = -b hk cos
            coef[si, 1, ix[(0, 0, h, 1)]] = c * hk
            coef[si, 1, ix[(0, 0, h, 0)]] = -d * hk
            coef[si, 2, ix[(h, 0, 0, 0)]] = hk * a
            coef[si, 2, ix[(h, 1, 0, 0)]] = hk * b
            coef[si, 2, ix[(0, 0, h, 0)]] = hk * c
            coef[si, 2, ix[(0, 0, h, 1)]] = hk * d
    n_c = len(lay.channels)
    return FieldModel(lay, "separable", HARMONICS, coef, np.zeros(n_c), np.full(n_c, 1e-3))


HEAD = Imperfections(
    noise_v=1e-3, offset_v=0.02, gain=0.02, axis_rad=np.deg2rad(1.0), tilt_rad=np.deg2rad(1.0), uniform=True
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sensor_model")
    lay = load_layout("kawato3")
    truth = _potential_truth(lay)
    kw = dict(imperfections=HEAD, truth_model=truth, sensor_seed=3, rate_hz=300.0, duration_s=60.0)
    simulate(lay, d / "turning.parquet", trajectory="raster", seed=1, **kw)
    t = np.arange(0.0, 60.0, 1 / 300)
    u = t / 60 * 120  # 120 serpentine lines over two pitches, no rotation
    line, frac = np.floor(u), u - np.floor(u)
    x = 101.6 * np.where(line % 2 == 0, frac, 1 - frac)
    pd.DataFrame({"t_s": t, "x_mm": x, "y_mm": 101.6 * (line + frac) / 120}).to_csv(
        d / "flat.csv", index=False
    )
    simulate(lay, d / "flat.parquet", trajectory=str(d / "flat.csv"), seed=2, **{**kw, "duration_s": 1.0})
    turning, flat = read_log(d / "turning.parquet"), read_log(d / "flat.parquet")
    base = fit_log(turning, "separable", HARMONICS).model
    return {"truth": truth, "turning": turning, "flat": flat, "base": base, "lay": lay}


def test_laplace_z_is_the_closed_form(runs):
    truth = runs["truth"]
    for si in range(len(truth.layout.sensors)):
        z = laplace_z(truth.terms, truth.coef[si, 0], truth.coef[si, 1], K)
        np.testing.assert_allclose(z, truth.coef[si, 2], atol=1e-12)


def test_channel_vectors_match_the_simulator(runs):
    """The kernels' channel matrix reads a field as the simulator's head does."""
    lay = runs["lay"]
    drawn = runs["turning"].meta["simulation"]["drawn"]
    axis = np.column_stack([drawn["axis_rad"], drawn["tilt_rad"]])
    g = channel_vectors(lay, drawn["gain"], axis)
    model = replace(
        runs["truth"], gain=np.array(drawn["gain"]), axis_rad=axis, offset_v=np.array(drawn["offset_v"])
    )
    lg = runs["turning"].slice(slice(0, 3000))
    h, _ = model.predict(*lg.ref_pose().T)
    assert np.sqrt(np.mean((h - lg.readings_v) ** 2)) < 1.2e-3  # the noise alone
    assert np.allclose(np.linalg.norm(g, axis=1), drawn["gain"])


def test_turning_run_recovers_gains_and_axes(runs):
    res = fit_field_map(runs["turning"], runs["base"], step_mm=4.0)
    drawn = runs["turning"].meta["simulation"]["drawn"]
    g, ax, ti = (np.asarray(drawn[k]) for k in ("gain", "axis_rad", "tilt_rad"))
    sm = res.info["sensor_model"]
    # measured: gains within 0.015 %, each axis's angle within 0.009 deg, tilts 0.006 deg
    for si, sid in enumerate("ABC"):
        p, cx = sm[sid], 2 * si
        assert abs(np.exp(-p["gain_ratio"]) - g[cx + 1] / g[cx]) < 5e-4  # 0.05 %
        assert abs(np.rad2deg(p["axis_angle"] - (ax[cx] - ax[cx + 1]))) < 0.05
        # each axis's own angle: the common rotation the maps' curl determines, +- half the angle
        assert p["curl_weight"] > 0
        assert abs(np.rad2deg(p["axis_rotation"] + p["axis_angle"] / 2 - ax[cx])) < 0.05
        assert abs(np.rad2deg(p["axis_rotation"] - p["axis_angle"] / 2 - ax[cx + 1])) < 0.05
        assert abs(np.rad2deg(p["tilt_x"] - ti[cx])) < 0.05
        assert abs(np.rad2deg(p["tilt_y"] - ti[cx + 1])) < 0.05
    assert res.info["identifiability"]["A"]["fitted"]
    # the model carries them: inside its maps its readings hold on the run at every heading
    lg = runs["turning"]
    poses = np.ascontiguousarray(lg.ref_pose())
    n, n_c = len(poses), len(res.model.channels)
    h, jac, out = np.empty((n, n_c)), np.empty((n, n_c, 3)), np.zeros((n, 3), np.int64)
    predict_many(poses, *res.model.arrays(), h, jac, out)
    inside = out.sum(axis=1) == 0
    assert inside.mean() > 0.7
    assert np.sqrt(np.mean((h - lg.readings_v)[inside] ** 2)) < 1.1e-3


def test_without_the_curl_the_common_rotation_is_left_to_the_maps(runs):
    """At curl weight 0 a map free of the curl holds the axes' common rotation (a turned axis
    reads a turned field), so it is not fitted, and the summary says so; the angle between the
    axes is still determined by the turning."""
    from magpipe.fieldmap import FieldCalResult

    res = fit_field_map(runs["turning"], runs["base"], step_mm=4.0, curl_weights=(0.0,))
    drawn = runs["turning"].meta["simulation"]["drawn"]
    ax = np.asarray(drawn["axis_rad"])
    for si, sid in enumerate("ABC"):
        p = res.info["sensor_model"][sid]
        assert p["curl_weight"] == 0 and p["axis_rotation"] == 0
        assert abs(np.rad2deg(p["axis_angle"] - (ax[2 * si] - ax[2 * si + 1]))) < 0.05
    assert abs(np.rad2deg(ax[0] + ax[1]) / 2) > 0.05  # the drawn rotation is not nothing
    assert "held by the maps: curl weight 0" in FieldCalResult(res.model, res.info).summary()


def test_flat_run_says_what_it_cannot_determine(runs):
    res = fit_field_map(runs["flat"], runs["base"], step_mm=4.0)
    assert "sensor_model" not in res.info
    ident = res.info["identifiability"]
    for sid in "ABC":
        assert "x/y gain ratio" in ident[sid]["not_determined"]
        assert "tilts out of plane" in ident[sid]["not_determined"]
        assert "+-5 deg" in ident[sid]["advice"]
    text = res.summary()
    assert "not determined" in text and "turns by +-5 deg" in text
    assert res.model.axis_rad is None
