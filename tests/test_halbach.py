"""The physical Halbach matrix: physics, table against magpylib, cache, imperfections."""

from __future__ import annotations

import numpy as np
import pytest

from magpipe.errors import InputError
from magpipe.field.halbach import HalbachConfig, HalbachField

PITCH = 50.8
SMALL = HalbachConfig(n_pitches=4)
FLAWED = HalbachConfig(
    n_pitches=4, remanence_spread=0.02, direction_error_deg=1.0, position_error_mm=0.05, seed=7
)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("halbach-cache")


@pytest.fixture(scope="module")
def ideal(cache):
    return HalbachField(SMALL, grid_mm=0.5, cache_dir=cache)


@pytest.fixture(scope="module")
def flawed(cache):
    return HalbachField(FLAWED, grid_mm=0.5, cache_dir=cache)


def harmonics(b_t):
    """Complex Fourier coefficients c_n (T) of samples over one period: b = sum Re(c_n e^inkx)."""
    c = np.fft.rfft(b_t) / len(b_t) * 2
    c[0] /= 2
    return c


def test_periodic_with_the_pitch_inside_the_interior(ideal):
    lim = ideal.interior_mm
    x, y = np.meshgrid(np.linspace(-lim, lim - PITCH, 40), np.linspace(-lim, lim, 40))
    amp = np.abs(ideal.field_t(x, y)[..., 0]).max()
    for shifted, plain in (((x + PITCH, y), (x, y)), ((y, x + PITCH), (y, x))):
        assert np.abs(ideal.field_t(*shifted) - ideal.field_t(*plain)).max() < 0.01 * amp


def test_harmonics_fundamental_fifth_no_even(ideal):
    x = np.arange(128) * PITCH / 128
    bx = harmonics(ideal.field_t(x, PITCH / 4)[:, 0])
    bz = harmonics(ideal.field_t(x, PITCH / 4)[:, 2])
    a1 = abs(bx[1])
    assert 0.3 < a1 < 0.6  # a few hundred mT at 2 mm
    assert abs(bx[1].real) < 1e-3 * a1 and bx[1].imag < 0  # Bx ~ +a1 sin(kx)
    assert abs(bz[1].imag) < 1e-3 * a1 and bz[1].real > 0  # Bz ~ +a1 cos(kx)
    assert 0.05 < abs(bx[5]) / a1 < 0.15 and bx[5].imag > 0  # a fifth of opposite sign
    assert max(abs(bx[3]), abs(bx[7])) < 0.02 * abs(bx[5])  # ideal ratio sqrt 2: 3rd, 7th ~0
    assert abs(bx[9]) > 0.01 * a1
    for n in (0, 2, 4, 6, 8):
        assert abs(bx[n]) < 2e-3 * a1


def test_symmetry_and_phase_at_the_origin(ideal):
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-ideal.interior_mm, ideal.interior_mm, (2, 2000))
    bxy, byx = ideal.field_t(x, y), ideal.field_t(y, x)
    assert np.abs(bxy[:, 1] - byx[:, 0]).max() < 1e-5
    assert np.abs(bxy[:, 2] - byx[:, 2]).max() < 1e-5
    assert np.abs(ideal.field_t(-x, y)[:, 0] + bxy[:, 0]).max() < 1e-5  # Bx odd in x
    b0 = ideal.field_t(0.0, 0.0)
    assert b0.shape == (3,) and np.abs(b0[:2]).max() < 1e-5
    assert b0[2] > 0.9 * np.abs(ideal.field_t(x, y)[:, 2]).max()  # the N magnet's centre


def test_table_matches_magpylib(ideal, flawed):
    rng = np.random.default_rng(4)
    for field in (ideal, flawed):
        x, y = rng.uniform(-field.table_half_mm, field.table_half_mm, (2, 800))
        err = np.abs(field.field_t(x, y) - field.field_direct_t(x, y)).max()
        assert err < 5e-5  # 0.05 mT at grid 0.5 mm (about 1e-6 T at 0.25 mm)


def test_direct_matches_magpylib_objects():
    import magpylib as magpy

    field = HalbachField(HalbachConfig(n_pitches=1, direction_error_deg=2, seed=1), tabulate=False)
    e = field.config.magnet_mm * 1e-3
    mags = [
        magpy.magnet.Cuboid(dimension=(e, e, e), polarization=p, position=(x * 1e-3, y * 1e-3, -e / 2))
        for (x, y), p in zip(field.positions_mm, field.polarizations_t, strict=True)
    ]
    pts = np.array([[3.0, -7.0, 2.0], [20.0, 11.0, 5.0]])
    want = magpy.getB(mags, pts * 1e-3, sumup=True)
    assert np.allclose(field.field_direct_t(pts[:, 0], pts[:, 1], pts[:, 2]), want, rtol=1e-12, atol=1e-12)


def test_off_table_other_height_and_nan_use_direct(ideal):
    far = ideal.table_half_mm + 5.0
    x = np.array([0.0, far, 10.0, np.nan])
    z = np.array([ideal.config.gap_mm, ideal.config.gap_mm, 4.0, 2.0])
    got = ideal.field_t(x, 1.0, z)
    want = ideal.field_direct_t(x, 1.0, z)
    assert np.allclose(got[:3], want[:3], atol=5e-5) and np.isnan(got[3]).all()
    assert np.array_equal(got[1:3], want[1:3])  # computed directly, not extrapolated
    assert abs(got[2, 0]) < abs(ideal.field_t(10.0, 1.0)[0])  # weaker higher up


def test_cache_second_construction_loads(ideal, cache):
    assert ideal.cache_path is not None and ideal.cache_path.exists()
    again = HalbachField(SMALL, grid_mm=0.5, cache_dir=cache)
    assert again.tabulation_s == 0.0 and again.cache_path == ideal.cache_path
    x, y = np.random.default_rng(5).uniform(-100, 100, (2, 500))
    assert np.array_equal(again.field_t(x, y), ideal.field_t(x, y))
    other = HalbachField(SMALL, grid_mm=0.45, cache_dir=cache)
    assert other.cache_path != ideal.cache_path and other.tabulation_s > 0


def test_damaged_cache_file_is_recomputed(tmp_path):
    cfg = HalbachConfig(n_pitches=1)
    first = HalbachField(cfg, grid_mm=0.5, cache_dir=tmp_path)
    first.cache_path.write_bytes(b"not a zip file")
    again = HalbachField(cfg, grid_mm=0.5, cache_dir=tmp_path)
    assert again.tabulation_s > 0
    assert np.array_equal(again.field_t(1.0, 2.0), first.field_t(1.0, 2.0))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MAGPIPE_CACHE_DIR", str(tmp_path / "env-cache"))
    field = HalbachField(HalbachConfig(n_pitches=1), grid_mm=0.5)
    assert field.cache_path.parent == tmp_path / "env-cache"


def test_imperfections_follow_the_seed():
    def magnets(**kw):
        f = HalbachField(HalbachConfig(n_pitches=2, **kw), tabulate=False)
        return f.positions_mm, f.polarizations_t

    base_pos, base_pol = magnets()
    flaws = {"remanence_spread": 0.01, "direction_error_deg": 1.0, "position_error_mm": 0.05}
    pos1, pol1 = magnets(seed=1, **flaws)
    pos1b, pol1b = magnets(seed=1, **flaws)
    pos2, pol2 = magnets(seed=2, **flaws)
    assert np.array_equal(pos1, pos1b) and np.array_equal(pol1, pol1b)
    assert not np.allclose(pos1, pos2) and not np.allclose(pol1, pol2)
    pos0, pol0 = magnets(seed=9)  # zero spreads: the seed does not matter
    assert np.array_equal(pos0, base_pos) and np.array_equal(pol0, base_pol)
    # the sizes of the draws
    assert np.std(pos1 - base_pos) == pytest.approx(0.05, rel=0.2)
    norm0, norm1 = np.linalg.norm(base_pol, axis=1), np.linalg.norm(pol1, axis=1)
    assert np.std(norm1 / norm0 - 1) == pytest.approx(0.01, rel=0.2)
    cos = np.sum(pol1 * base_pol, axis=1) / (norm0 * norm1)
    tilt_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert np.sqrt(np.mean(tilt_deg**2)) == pytest.approx(np.sqrt(2), rel=0.25)  # 2 axes
    # the seed changes the field, by about the imperfections' size
    f1 = HalbachField(HalbachConfig(n_pitches=2, seed=1, **flaws), tabulate=False)
    f2 = HalbachField(HalbachConfig(n_pitches=2, seed=2, **flaws), tabulate=False)
    pts = np.linspace(-20, 20, 5)
    diff = np.abs(f1.field_direct_t(pts, pts) - f2.field_direct_t(pts, pts)).max()
    assert 1e-4 < diff < 0.05


def test_materials_and_pattern_counts():
    pos, pol = (lambda f: (f.positions_mm, f.polarizations_t))(
        HalbachField(HalbachConfig(n_pitches=2), tabulate=False)
    )
    assert len(pos) == 81 - 12  # 9 x 9 cells, empty where the two arrays cancel
    norm = np.linalg.norm(pol, axis=1)
    vertical = np.abs(pol[:, 2]) == norm
    assert np.allclose(norm[vertical], 1.43) and np.allclose(norm[~vertical], 1.10)
    tilt = np.degrees(np.arctan2(np.abs(pol[~vertical, 2]), np.hypot(*pol[~vertical, :2].T)))
    horizontal_dir = np.degrees(np.arctan2(*np.abs(pol[~vertical, :2]).T))
    assert np.all(np.isclose(tilt, 45) | np.isclose(horizontal_dir, 45))  # weak at 45 deg
    centre = pol[np.flatnonzero((pos == 0).all(axis=1))[0]]
    assert np.allclose(centre, [0, 0, 1.43])  # N up at the origin


def test_empty_cell_removes_one_magnet():
    full = HalbachField(HalbachConfig(n_pitches=1), tabulate=False)
    holed = HalbachField(HalbachConfig(n_pitches=1, empty_cells=((0, 0),)), tabulate=False)
    assert len(holed.positions_mm) == len(full.positions_mm) - 1
    assert full.field_direct_t(0, 0)[2] - holed.field_direct_t(0, 0)[2] > 0.2


def test_crossed_pattern_is_a_product():
    field = HalbachField(HalbachConfig(n_pitches=2, pattern="crossed"), tabulate=False)
    x = np.linspace(-10, 10, 5)
    assert np.abs(field.field_direct_t(x, PITCH / 4)[:, 0]).max() < 1e-3  # cos(ky) = 0
    assert field.field_direct_t(PITCH / 8, 0.0)[0] > 0.2
    b, bt = field.field_direct_t(x, x + 3), field.field_direct_t(x + 3, x)
    assert np.allclose(b[:, 1], bt[:, 0], atol=1e-9)


@pytest.mark.parametrize(
    ("kw", "text"),
    [
        ({"pitch_mm": -1}, "pitch_mm must be a positive number; got -1"),
        ({"magnet_mm": 20}, "magnet_mm must be at most pitch_mm / 4 = 12.7; got 20"),
        ({"n_pitches": 2.5}, "n_pitches must be an integer >= 1; got 2.5"),
        ({"gap_mm": "two"}, "gap_mm must be a positive number; got 'two'"),
        ({"remanence_spread": -0.1}, "remanence_spread must be a number >= 0"),
        ({"n_pitches": 2, "empty_cells": ((5, 0),)}, "empty_cells must be (i, j) pairs with -4 <="),
        ({"empty_cells": (("a", 0),)}, "empty_cells must be a tuple of (i, j) integer pairs"),
        ({"pattern": "checker"}, "pattern must be one of superposed, crossed"),
    ],
)
def test_bad_config_says_what_was_expected(kw, text):
    with pytest.raises(InputError, match=text.replace("(", r"\(").replace(")", r"\)")):
        HalbachConfig(**kw)


def test_bad_arguments(ideal):
    with pytest.raises(InputError, match=r"grid_mm must be in \(0, gap_mm / 4 = 0.5\]"):
        HalbachField(SMALL, grid_mm=1.0)
    with pytest.raises(InputError, match="must broadcast together"):
        ideal.field_t(np.zeros(3), np.zeros(4))
    with pytest.raises(InputError, match="above the magnets"):
        ideal.field_t(0.0, 0.0, -1.0)
