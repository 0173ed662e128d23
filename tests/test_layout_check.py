"""layout-check: the bound over a pitch, moved sensors, and ambiguity found where it must be."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from magpipe.cli import main
from magpipe.errors import ModelError
from magpipe.layout import Layout, load_layout
from magpipe.layout_check import layout_check, model_for_layout
from magpipe.simulate import default_truth_model

PITCH = 50.8


@pytest.fixture(scope="module")
def kawato(tmp_path_factory):
    d = tmp_path_factory.mktemp("layout_check")
    lay = load_layout("kawato3")
    model = default_truth_model(lay)  # 1 mV noise on every channel
    model.save(d / "model.json")
    return d, lay, model


def _layout_doc(lay, moves=None, name="moved"):
    doc = lay.to_dict()
    doc["name"] = name
    for s in doc["sensors"]:
        if moves and s["id"] in moves:
            s["x_mm"], s["y_mm"] = moves[s["id"]]
    return doc


def _bound(model, poses, dof):
    _, jac = model.predict(poses[:, 0], poses[:, 1], poses[:, 2])
    j = jac[:, :, :dof]
    info = np.einsum("c,nci,ncj->nij", 1.0 / model.noise_v**2, j, j)
    return np.sqrt(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2))


def test_bound_over_a_pitch_matches_numpy(kawato):
    _, lay, model = kawato
    res = layout_check(lay, model, dof=2, grid=12)
    g = np.arange(12) / 12 * PITCH
    poses = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), axis=-1).reshape(-1, 3)
    std = _bound(model, poses, 2) * 1e3
    assert res.bound["x"]["rms"] == pytest.approx(np.sqrt(np.mean(std[:, 0] ** 2)), rel=1e-9)
    assert res.bound["y"]["worst"] == pytest.approx(std[:, 1].max(), rel=1e-9)
    # the worst spot carries the largest position bound (the field's symmetry can tie spots)
    pos = np.hypot(std[:, 0], std[:, 1])
    w = res.worst_pose
    at = np.flatnonzero(np.isclose(poses[:, 0], w["x_mm"]) & np.isclose(poses[:, 1], w["y_mm"]))
    assert at.size == 1 and pos[at[0]] == pytest.approx(pos.max(), rel=1e-9)
    assert w["x_bound"] == pytest.approx(std[at[0], 0], rel=1e-9)
    assert res.bound["singular_poses"] == 0
    # three two-axis sensors, 1 mV: tens of um, and no look-alike pose within the pitch
    assert 5 < res.bound["x"]["rms"] < 100
    assert res.ambiguity["ambiguous_poses"] == 0
    assert res.ambiguity["nearest_pair"]["distance_sigma"] > 3
    assert "Cramer-Rao bound" in res.summary() and "ambiguity: none" in res.summary()
    json.dumps(res.to_dict())


def test_dof3_bound_has_theta(kawato):
    _, lay, model = kawato
    res = layout_check(lay, model, dof=3, grid=8, theta_range_deg=10.0, n_theta=3)
    g = np.arange(8) / 8 * PITCH
    th = np.deg2rad([-10.0, 0.0, 10.0])
    poses = np.stack(np.meshgrid(g, g, th, indexing="ij"), axis=-1).reshape(-1, 3)
    std = _bound(model, poses, 3)
    assert res.bound["theta"]["rms"] == pytest.approx(np.sqrt(np.mean(std[:, 2] ** 2)) * 1e6, rel=1e-9)
    assert res.bound["theta"]["unit"] == "urad"
    assert res.grid["n_theta"] == 3


def test_moved_sensor_uses_its_own_world_field(kawato):
    _, lay, model = kawato
    moved = Layout.from_dict(_layout_doc(lay, {"C": (120.0, 30.0)}))
    m2, notes = model_for_layout(model, moved)
    assert any("sensor C moved" in n for n in notes)
    # C's channels at pose p in the new layout = C's field where the old C would be at p + shift
    p = np.array([[3.0, 7.0, 0.0], [20.0, -4.0, 0.0]])
    shift = np.array([120.0 - 129.8, 30.0 - 11.7])
    h_new, _ = m2.predict(p[:, 0], p[:, 1], p[:, 2])
    h_old, _ = model.predict(p[:, 0] + shift[0], p[:, 1] + shift[1], p[:, 2])
    c = [model.channels.index("C_x"), model.channels.index("C_y")]
    assert np.allclose(h_new[:, c], h_old[:, c], atol=1e-12)
    a = [model.channels.index("A_x"), model.channels.index("A_y")]
    h_same, _ = model.predict(p[:, 0], p[:, 1], p[:, 2])
    assert np.allclose(h_new[:, a], h_same[:, a], atol=1e-12)
    assert layout_check(moved, model, grid=8).bound["x"]["rms"] != pytest.approx(
        layout_check(lay, model, grid=8).bound["x"]["rms"], rel=1e-6
    )


def test_unknown_sensor_needs_field_from(kawato):
    _, lay, model = kawato
    doc = _layout_doc(lay)
    doc["sensors"].append({"id": "D", "x_mm": 0.0, "y_mm": 40.0, "axes": ["x", "y"]})
    new = Layout.from_dict(doc)
    with pytest.raises(ModelError, match="sensor D has no field coefficients"):
        model_for_layout(model, new)
    m2, notes = model_for_layout(model, new, field_from="A")
    assert m2.channels == new.channels and any("uses the field of model sensor A" in n for n in notes)
    four = layout_check(new, model, grid=8, field_from="A")
    three = layout_check(lay, model, grid=8)
    assert four.bound["x"]["rms"] < three.bound["x"]["rms"]  # more channels, tighter bound
    doc["pitch_mm"] = 40.0
    with pytest.raises(ModelError, match="pitch"):
        model_for_layout(model, Layout.from_dict(doc), field_from="A")


def test_ambiguity_found_for_a_symmetric_layout():
    # four z sensors a whole pitch apart read the same phase; Fz is even in X and Y, so
    # (x, y) and (-x, y) give the same readings: ambiguous almost everywhere
    lay = load_layout("linear4")
    model = default_truth_model(lay)
    doc = lay.to_dict()
    for s, (x, y) in zip(doc["sensors"], [(0, 0), (PITCH, 0), (0, PITCH), (PITCH, PITCH)], strict=True):
        s["x_mm"], s["y_mm"] = float(x), float(y)
    res = layout_check(Layout.from_dict(doc), model, grid=12)
    a = res.ambiguity
    assert a["ambiguous_poses"] > a["poses_checked"] // 2
    assert a["nearest_pair"]["distance_sigma"] < 0.1
    assert a["nearest_pair"]["separation_mm"] > PITCH / 20
    assert "AMBIGUOUS" in res.summary()


def test_cli_layout_check(kawato, tmp_path):
    d, lay, _ = kawato
    (tmp_path / "lay.json").write_text(json.dumps(_layout_doc(lay, {"B": (-90.0, -130.0)})))
    res = CliRunner().invoke(
        main,
        [
            "layout-check",
            str(tmp_path / "lay.json"),
            "--model",
            str(d / "model.json"),
            "--grid",
            "8",
            "--plots",
            str(tmp_path / "plots"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "Cramer-Rao bound: x rms" in res.output and "worst spot" in res.output
    png = (tmp_path / "plots" / "bound_map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    doc = _layout_doc(lay)
    doc["sensors"][0]["id"] = "Z"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(
        main, ["layout-check", str(tmp_path / "bad.json"), "--model", str(d / "model.json")]
    )
    assert res.exit_code == 1
    assert "Error: sensor Z has no field coefficients in the model" in res.output
