"""The maps' curl penalty: its operator against the spline's own evaluation, and the plain
model's curl it cancels against a field whose curl is known in closed form."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from magpipe.field.bspline import residual_field_v
from magpipe.field.model import ResidualMap, make_terms
from magpipe.fieldmap_lsq import curl_rows

STEP, ORIGIN, SHAPE = 1.5, np.array([3.0, -2.0]), (10, 12)


def _map_field(grid, px, py):
    """The spline map (Gx, Gy, 2) evaluated at world points: (n, 2) V."""
    coef = np.zeros((1, 3, *SHAPE))
    coef[0, 0], coef[0, 1] = grid[:, :, 0], grid[:, :, 1]
    return residual_field_v(ResidualMap(STEP, ORIGIN[None], coef, {}), 0, px, py)[0][:, :2]


def test_curl_rows_are_the_maps_curl_by_finite_differences():
    rng = np.random.default_rng(4)
    grid = rng.normal(0, 1e-3, (*SHAPE, 2))
    c, px, py = curl_rows(ORIGIN, STEP, SHAPE)
    assert c.shape == ((SHAPE[0] - 3) * (SHAPE[1] - 3) * 4, SHAPE[0] * SHAPE[1] * 2)
    # the points: inside every cell whose 4 x 4 knots are on the grid
    assert px.min() > ORIGIN[0] and px.max() < ORIGIN[0] + (SHAPE[0] - 3) * STEP
    assert py.min() > ORIGIN[1] and py.max() < ORIGIN[1] + (SHAPE[1] - 3) * STEP
    h = 1e-5
    dmy_dx = (_map_field(grid, px + h, py)[:, 1] - _map_field(grid, px - h, py)[:, 1]) / (2 * h)
    dmx_dy = (_map_field(grid, px, py + h)[:, 0] - _map_field(grid, px, py - h)[:, 0]) / (2 * h)
    want = dmy_dx - dmx_dy
    got = c @ grid.reshape(-1)  # interleaved: knot (ix, iy) component ci at (ix Gy + iy) 2 + ci
    np.testing.assert_allclose(got, want, atol=1e-9 * np.abs(want).max() + 1e-12, rtol=1e-5)
    # a map of one component's x ramp has no curl from the other's y
    ramp = np.zeros((*SHAPE, 2))
    ramp[:, :, 0] = np.arange(SHAPE[0])[:, None] * 1e-3  # Mx grows with x only
    assert np.abs(c @ ramp.reshape(-1)).max() < 1e-12


def test_plain_models_curl_is_a_turned_fields_divergence():
    """A head turned by psi reads, as its world field, R(psi)^T B: the curl of that is
    sin(psi) times the divergence of B (B a gradient: curl-free), which ``_curl_terms`` hands
    the maps to cancel; ``fieldmap_head`` then puts psi on the axes."""
    from magpipe.field.model import FieldModel
    from magpipe.fieldmap_head import _curl_terms, _plain_curl
    from magpipe.layout import load_layout

    lay = load_layout("kawato3")
    k = 2 * np.pi / 50.8
    terms = make_terms("separable", (1,))
    ix = {tuple(t): i for i, t in enumerate(terms.tolist())}
    # phi = a cos(kX) + b sin(kY): Bx = a k sin(kX), By = -b k cos(kY)
    a, b, psi = 0.05, 0.03, np.deg2rad(0.7)
    bx = np.zeros(len(terms))
    by = np.zeros(len(terms))
    bx[ix[(1, 1, 0, 0)]] = a * k
    by[ix[(0, 0, 1, 0)]] = -b * k
    coef = np.zeros((len(lay.sensors), 3, len(terms)))
    # the turned field R(-psi) B as the plain model's x and y components
    coef[0, 0] = np.cos(psi) * bx + np.sin(psi) * by
    coef[0, 1] = -np.sin(psi) * bx + np.cos(psi) * by
    n_c = len(lay.channels)
    base = FieldModel(lay, "separable", (1,), coef, np.zeros(n_c), np.full(n_c, 1e-3))
    cz = np.zeros(len(terms))
    c, px, py = curl_rows(ORIGIN, STEP, SHAPE)
    f = _plain_curl(base, 0, cz, px, py)
    div = a * k * k * np.cos(k * px) + b * k * k * np.sin(k * py)
    # curl of (cos Bx + sin By, -sin Bx + cos By) = -sin(psi) (dBx/dx + dBy/dy)
    np.testing.assert_allclose(f, -np.sin(psi) * div, atol=1e-6 * np.abs(div).max())
    assert np.abs(div).max() > 1e-3  # V/mm: a divergence to turn
    ctc, ctf = _curl_terms(base, 0, cz, ORIGIN, STEP, SHAPE)
    np.testing.assert_allclose(ctf, c.T @ f)
    np.testing.assert_allclose(ctc.toarray(), (c.T @ c).toarray())
    # and the unturned field has none
    coef0 = np.zeros_like(coef)
    coef0[0, 0], coef0[0, 1] = bx, by
    base0 = replace(base, coef=coef0)
    assert np.abs(_plain_curl(base0, 0, cz, px, py)).max() < 1e-6 * np.abs(div).max()
