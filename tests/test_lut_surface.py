"""The 2D table's spline surface (``calibrate --surface spline``) against a known error field."""

import numpy as np

from magpipe.lut_surface import SplineSurface


def _zigzag_samples(n_lines=30, per_line=600, seed=0):
    """Samples along passes 1 mm apart (a calibration zigzag), x over 30 mm, a little noise."""
    rng = np.random.default_rng(seed)
    x = np.tile(np.linspace(0.0, 29.99, per_line), n_lines)
    y = np.repeat(np.arange(n_lines) + 0.3, per_line) + x / 30.0  # each pass climbs 1 mm
    truth = np.column_stack(
        [np.sin(2 * np.pi * x / 5) * np.cos(2 * np.pi * y / 5), np.cos(2 * np.pi * y / 6)]
    )
    return x, y, 0.03 * truth + rng.normal(0, 0.001, truth.shape)  # 30 um, 1 um noise (mm)


def test_spline_surface_holds_the_error_between_the_passes():
    x, y, e = _zigzag_samples()
    surf = SplineSurface((0.0, 0.0), 1.0, (30, 31), 2)
    for i in range(0, len(x), 4000):  # in batches, as build_lut feeds it
        surf.add(x[i : i + 4000], y[i : i + 4000], e[i : i + 4000])
    vals, chosen = surf.values()
    cx, cy = np.meshgrid(np.arange(30) + 0.5, np.arange(31) + 0.5, indexing="ij")
    truth = 0.03 * np.stack(
        [np.sin(2 * np.pi * cx / 5) * np.cos(2 * np.pi * cy / 5), np.cos(2 * np.pi * cy / 6)], axis=-1
    )
    inner = (slice(1, -2), slice(2, -2))  # the passes span y 0.3 .. 30.3 mm
    err_um = 1e3 * np.abs(vals[inner] - truth[inner])
    assert np.sqrt(np.mean(err_um**2)) < 1.0  # of 30 um, on cells no pass crosses at its centre
    assert err_um.max() < 4.0
    # the cells' own means would hold each pass's value at the centre: off by the error's
    # change over the distance between them (here up to ~ 12 um)
    assert set(chosen) == {0, 1} and all(0 < v < 1 for v in chosen.values())


def test_spline_surface_rejects_nothing_on_the_edges():
    """Points on the table's far edges fall in its last cells (no row off the grid)."""
    surf = SplineSurface((0.0, 0.0), 1.0, (4, 4), 1)
    pts = np.array([0.0, 4.0, 2.0, 3.9999])
    surf.add(pts, pts[::-1], np.ones((4, 1)))
    assert surf.nes[0].count == [3, 1]
    rows = surf._rows(pts, pts[::-1]).toarray()
    np.testing.assert_allclose(rows.sum(axis=1), 1.0)  # the B-spline weights of a point on the grid
