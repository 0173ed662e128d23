import numpy as np
import pytest

from magpipe.field.basis import sensor_world_xy, world_field_v
from magpipe.field.model import FieldModel, make_terms
from magpipe.layout import load_layout
from magpipe.simulate import default_truth_model


def test_term_counts():
    assert len(make_terms("separable", (1, 5))) == 8
    # the realistic matrix's basis: odd harmonics to 9, full 2D series = 121 with the offset
    assert len(make_terms("full", (1, 3, 5, 7, 9))) + 1 == 121


@pytest.mark.parametrize("basis, hs", [("separable", (1, 5)), ("full", (1, 3, 5))])
def test_kernel_matches_numpy_basis_and_finite_differences(basis, hs, rng):
    lay = load_layout("kawato3")
    m = default_truth_model(lay, basis, hs, seed=3)
    m = FieldModel(**{**m.__dict__, "offset_v": rng.normal(0, 0.01, 6)})
    poses = np.column_stack(
        [rng.uniform(-100, 100, 20), rng.uniform(-100, 100, 20), rng.uniform(-0.3, 0.3, 20)]
    )
    h, jac = m.predict(*poses.T)
    # independent evaluation: world field in numpy, rotated into the body frame
    ref = np.empty_like(h)
    for si, s in enumerate(lay.sensors):
        p = sensor_world_xy(poses, s.x_mm, s.y_mm)
        f = world_field_v(m, si, p[:, 0], p[:, 1])
        c, sn = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        ref[:, 2 * si] = c * f[:, 0] + sn * f[:, 1]
        ref[:, 2 * si + 1] = -sn * f[:, 0] + c * f[:, 1]
    ref += m.offset_v
    np.testing.assert_allclose(h, ref, atol=1e-12)
    for d, eps in enumerate((1e-5, 1e-5, 1e-7)):
        p2 = poses.copy()
        p2[:, d] += eps
        p1 = poses.copy()
        p1[:, d] -= eps
        num = (m.predict(*p2.T)[0] - m.predict(*p1.T)[0]) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, d], num, rtol=1e-5, atol=1e-7)


def test_model_json_round_trip(tmp_path):
    m = default_truth_model(load_layout("linear4"), "full", (1, 3), seed=2)
    p = tmp_path / "m.json"
    m.save(p)
    from magpipe.field.model import load_model

    m2 = load_model(p)
    np.testing.assert_array_equal(m2.coef, m.coef)
    assert m2.basis == "full" and m2.harmonics == (1, 3)


def test_with_gap_follows_laplace_decay():
    m = default_truth_model(load_layout("kawato3"), "separable", (1, 5), seed=0)
    m2 = m.with_gap(m.gap_mm + 1.0)
    k = 2 * np.pi / m.pitch_mm
    t = m.terms
    i5 = np.flatnonzero(t[:, 0] == 5)[0]
    assert m2.coef[0, 0, i5] == pytest.approx(m.coef[0, 0, i5] * np.exp(-5 * k))


def test_kernel_cos_sin_from_cached_angles_is_exact_to_rounding():
    from magpipe.field.kernels import _cos_sin_near, workspace

    ws = workspace(3, 5)
    rng = np.random.default_rng(4)
    # random angles, the cells' edges (u - g = +-0.05) and far from zero (a metre of travel)
    edges = np.arange(-20, 21) * 0.1
    u = np.r_[rng.uniform(-130, 130, 2000), edges + 0.05, edges - 0.05]
    got = np.array([_cos_sin_near(x, ws, 1) for x in u])
    np.testing.assert_allclose(got[:, 0], np.cos(u), rtol=0, atol=4e-16)
    np.testing.assert_allclose(got[:, 1], np.sin(u), rtol=0, atol=4e-16)
    # the same angle gives the same bits whatever was evaluated before
    fresh = workspace(3, 5)
    assert _cos_sin_near(u[7], fresh, 1) == tuple(got[7])
