"""The physical Halbach magnet matrix: cuboid magnets summed with magpylib.

Geometry
--------
Cells of side ``pitch / 4`` hold one cube magnet of edge ``magnet_mm`` (or nothing).
Cell ``(i, j)``, ``-2n <= i, j <= 2n`` for ``n = n_pitches``, is centred at world
``(i, j) * pitch / 4``; the magnets' top faces lie in ``z = 0``, so world ``z`` is the
height above the magnets.  The ``4n + 1`` cells a side make ``n`` pitches plus one
closing cell, which keeps the array symmetric about the origin.

Two patterns (``HalbachConfig.pattern``), with ``c = (1, 0, -1, 0)`` and
``s = (0, -1, 0, 1)`` indexed by ``i mod 4`` and ``j mod 4``:

``superposed`` (default; Kawato & Kim 2006, sec. 2)
    The sum of an x-directed Halbach array ``(s_i, 0, c_i)`` and a y-directed one
    ``(0, s_j, c_j)``: a cell magnetized along ``(s_i, s_j, c_i + c_j)``.  Vertical
    cells are the strong magnets (``br_strong_t``), the others are weak magnets at 45
    deg (``br_weak_t``; 1.10 / 1.43 is close to the ideal 1 / sqrt 2), and the cells
    where the sum vanishes are empty.  With the ideal ratio ``Bx`` would depend on
    ``x`` only and ``By`` on ``y`` only, with harmonics 1, 5, 9, ...: Kawato's eq. (1).
    The real ratio adds small 3rd and 7th harmonics and terms in both ``x`` and ``y``.
``crossed`` (Trumper's concentrated-field matrix)
    Crossing rows and columns of Halbach arrays: strong magnets ``c_i c_j`` at even
    ``(i, j)`` in an N/S checkerboard, weak horizontal magnets ``(s_i c_j, c_i s_j, 0)``
    between them pointing to the N magnets, empty cells at odd ``(i, j)``.  The
    field is a product pattern, ``Bx ~ sin(kx) cos(ky)``, with all odd harmonics.

Both concentrate the field above the array (``+z``).  At the origin, the centre of a
strong N-up magnet: ``Bx = By = 0`` and ``Bz`` is near its largest (the 5th harmonic
puts a shallow dip at the centre).  ``Bx`` is odd in ``x``, ``~ +A sin(kx)`` with
``k = 2 pi / pitch`` (positive just right of the origin), ``Bz`` is even in ``x`` and
``y`` (``superposed``: ``~ A cos(kx) + A cos(ky)``), and for the ideal array
``By(x, y) = Bx(y, x)``.  At a 2 mm gap, ``superposed``: ``Bx ~ 0.42 sin(kx)
- 0.040 sin(5kx) + 0.008 sin(9kx)`` T, plus a ~2 mT 3rd harmonic and terms that also
depend on ``y`` (``sin(2kx) cos(ky)`` and the like, up to ~10 mT; ``Bx`` changes by
up to 24 mT peak to peak along ``y``).

Imperfections
-------------
Drawn from ``np.random.default_rng(seed)`` for every cell (empty ones included, so
the draws do not depend on which sigma is zero or which cells are empty): remanence
``* (1 + remanence_spread * N(0, 1))``, polarization rotated by a rotation vector of
``direction_error_deg * N(0, 1)`` per axis (a tilt of RMS ``sqrt(2)`` times that), centre
shifted by
``position_error_mm * N(0, 1)`` in x and y.  The cubes stay axis-aligned.

Tabulation
----------
``field_t`` interpolates a table of B at the gap height (cubic B-spline, numba) over
the array plus half a pitch.  The table is the exact sum of magpylib's cube field:
a linear convolution, by FFT, of one cube's field sampled on the grid with the
magnets' polarizations, magnets off the grid nodes placed by Fourier phase shifts
(exact because the field at the gap is band-limited on the grid; hence
``grid_mm <= gap_mm / 4``).  Tables are cached as ``.npz`` in ``cache_dir``,
``$MAGPIPE_CACHE_DIR`` or ``~/.cache/magpipe``.  Points off the table, or at another
height, are evaluated directly (correct, but about 10^3 points/s).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange

from ..atomic import atomic_path
from ..cachedir import cache_dir as cache_dir_of
from ..errors import InputError

__all__ = ["HalbachConfig", "HalbachField", "PATTERNS"]

PATTERNS = ("superposed", "crossed")
_VERSION = "halbach-table/1"
_PAD_NODES = 16  # table nodes beyond the usable area: the spline prefilter's edge effects
_TAPER_NODES = 32  # kernel taper past the needed offsets, nodes
_CHUNK_EVALS = 400_000  # magnet x point evaluations per magpylib call


@dataclass(frozen=True)
class HalbachConfig:
    """Geometry, materials and fabrication errors of a Halbach magnet matrix (see module)."""

    pitch_mm: float = 50.8
    magnet_mm: float = 12.7  # cube edge; a pitch holds 4x4 cells of pitch/4
    br_strong_t: float = 1.43  # vertically magnetized magnets (NdFeB50)
    br_weak_t: float = 1.10  # horizontally / 45-deg magnetized magnets (NdFeB30)
    n_pitches: int = 12  # n_pitches x n_pitches pitches (+1 closing cell), centred on (0, 0)
    gap_mm: float = 2.0  # sensor height above the magnets' top surface
    remanence_spread: float = 0.0  # relative 1-sigma spread per magnet (0.01 = 1%)
    direction_error_deg: float = 0.0  # 1-sigma magnetization direction error per magnet
    position_error_mm: float = 0.0  # 1-sigma position error per magnet (x, y)
    seed: int = 0  # seed of the fabrication imperfections
    empty_cells: tuple = ()  # (i, j) cells left empty (a missing magnet), -2n <= i, j <= 2n
    pattern: str = "superposed"  # or "crossed"

    def __post_init__(self):
        def bad(name, want):
            raise InputError(f"HalbachConfig.{name} must be {want}; got {getattr(self, name)!r}")

        for name in ("pitch_mm", "magnet_mm", "br_strong_t", "br_weak_t", "gap_mm"):
            if not (math.isfinite(_real(getattr(self, name))) and getattr(self, name) > 0):
                bad(name, "a positive number")
        for name in ("remanence_spread", "direction_error_deg", "position_error_mm"):
            if not (math.isfinite(_real(getattr(self, name))) and getattr(self, name) >= 0):
                bad(name, "a number >= 0")
        if self.magnet_mm > self.pitch_mm / 4 * (1 + 1e-12):
            bad("magnet_mm", f"at most pitch_mm / 4 = {self.pitch_mm / 4:g}")
        for name, low in (("n_pitches", 1), ("seed", 0)):
            v = _real(getattr(self, name))
            if not (v.is_integer() and v >= low):
                bad(name, f"an integer >= {low}")
        if self.pattern not in PATTERNS:
            bad("pattern", f"one of {', '.join(PATTERNS)}")
        lim = 2 * int(self.n_pitches)
        try:
            cells = tuple(sorted({(int(i), int(j)) for i, j in self.empty_cells}))
        except (TypeError, ValueError):
            bad("empty_cells", "a tuple of (i, j) integer pairs")
        if any(abs(i) > lim or abs(j) > lim for i, j in cells):
            bad("empty_cells", f"(i, j) pairs with -{lim} <= i, j <= {lim}")
        object.__setattr__(self, "n_pitches", int(self.n_pitches))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "empty_cells", cells)

    @property
    def cell_mm(self):
        """Cell side, mm: a quarter pitch."""
        return self.pitch_mm / 4

    @property
    def half_width_mm(self):
        """Half the array's side, mm (to the outer faces of the outer cells)."""
        return (4 * self.n_pitches + 1) * self.cell_mm / 2


def _real(value):
    """``value`` as a float, NaN when it is not a number."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _magnets(cfg):
    """Return magnet centres (C, 2) mm and polarizations (C, 3) T of a config."""
    n = 2 * cfg.n_pitches
    idx = np.arange(-n, n + 1)
    ii, jj = (a.ravel() for a in np.meshgrid(idx, idx, indexing="ij"))
    c, s = np.array([1.0, 0, -1, 0]), np.array([0.0, -1, 0, 1])
    ci, cj, si, sj = c[ii % 4], c[jj % 4], s[ii % 4], s[jj % 4]
    if cfg.pattern == "superposed":
        v = np.stack([si, sj, ci + cj], axis=1)
    else:
        v = np.stack([si * cj, ci * sj, ci * cj], axis=1)
    norm = np.linalg.norm(v, axis=1)
    strong = (v[:, 0] == 0) & (v[:, 1] == 0)
    br = np.where(strong, cfg.br_strong_t, cfg.br_weak_t)
    rng = np.random.default_rng(cfg.seed)
    scale = 1.0 + cfg.remanence_spread * rng.standard_normal(len(ii))
    rotvec = math.radians(cfg.direction_error_deg) * rng.standard_normal((len(ii), 3))
    shift = cfg.position_error_mm * rng.standard_normal((len(ii), 2))
    pol = _rotate(v / np.where(norm > 0, norm, 1.0)[:, None] * (br * scale)[:, None], rotvec)
    pos = np.stack([ii, jj], axis=1) * cfg.cell_mm + shift
    keep = norm > 0
    if cfg.empty_cells:
        gone = {(i + n) * (2 * n + 1) + (j + n) for i, j in cfg.empty_cells}
        keep[list(gone)] = False
    return pos[keep], pol[keep]


def _rotate(vec, rotvec):
    """Rotate each row of ``vec`` (N, 3) by the rotation vector in ``rotvec`` (Rodrigues)."""
    angle = np.linalg.norm(rotvec, axis=1, keepdims=True)
    axis = np.divide(rotvec, angle, out=np.zeros_like(rotvec), where=angle > 0)
    cos, sin = np.cos(angle), np.sin(angle)
    dot = np.sum(axis * vec, axis=1, keepdims=True)
    return vec * cos + np.cross(axis, vec) * sin + axis * dot * (1 - cos)


def _direct_b_t(points_mm, pos_mm, pol_t, edge_mm):
    """Sum of magpylib cube fields (P, 3) T at points (P, 3) mm; magnets as in _magnets."""
    from magpylib.func import cuboid_field

    n_mag = len(pos_mm)
    out = np.zeros((len(points_mm), 3))
    if n_mag == 0:
        return out
    centres_m = np.column_stack([pos_mm, np.full(n_mag, -edge_mm / 2)]) * 1e-3
    step = max(1, _CHUNK_EVALS // n_mag)
    for p0 in range(0, len(points_mm), step):
        obs = points_mm[p0 : p0 + step] * 1e-3
        b = cuboid_field(
            "B",
            np.repeat(obs, n_mag, axis=0),
            np.full(3, edge_mm * 1e-3),
            np.tile(pol_t, (len(obs), 1)),
            np.tile(centres_m, (len(obs), 1)),
            squeeze=False,
        )
        out[p0 : p0 + step] = b.reshape(len(obs), n_mag, 3).sum(axis=1)
    return out


# parity (in x, in y) of each field component for polarization along x, y, z: 1 = odd
_PARITY = {0: ((0, 0), (1, 1), (1, 0)), 1: ((1, 1), (0, 0), (0, 1)), 2: ((1, 0), (0, 1), (0, 0))}


def _phases(freq, u, n):
    """exp(-2 pi i freq u / n) (F, U) complex64, the phase reduced mod 2 pi in float64."""
    turns = np.outer(freq, u) % n
    ang = (turns * (-2 * np.pi / n)).astype(np.float32)
    out = np.empty(ang.shape, dtype=np.complex64)
    np.cos(ang, out=out.real)
    np.sin(ang, out=out.imag)
    return out


def _tabulate(pos_mm, pol_t, edge_mm, z_mm, x0_mm, h_mm, m):
    """B (m, m, 3) T at nodes ``x0 + h * (a, b)``: the cube field convolved with the magnets."""
    from scipy import fft

    u = (pos_mm - x0_mm) / h_mm  # magnet centres in node units
    reach = int(np.ceil(max(np.max(u), m - 1 - np.min(u)))) + 2
    n = fft.next_fast_len(2 * (reach + _TAPER_NODES) + 1, real=True)
    # one cube's field on the quadrant of offsets 0..n//2, then mirrored by parity
    q = np.arange(n // 2 + 1) * h_mm
    gx, gy = np.meshgrid(q, q, indexing="ij")
    obs = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_mm)])
    r = np.clip((np.arange(len(q)) - reach) / _TAPER_NODES, 0, 1)
    taper = np.cos(np.pi / 2 * r) ** 2  # beyond the needed offsets: no jump at the wrap,
    taper = (taper[:, None] * taper[None, :])[:, :, None]  # so Fourier shifts stay exact
    quad = {}
    for j, axis in ((0, (1.0, 0, 0)), (2, (0, 0, 1.0))):
        k = _direct_b_t(obs, np.zeros((1, 2)), np.array([axis]), edge_mm)
        quad[j] = (k.reshape(len(q), len(q), 3) * taper).astype(np.float32)
    del obs, gx, gy, k
    p = np.arange(n)
    qi = np.where(p < n - n // 2, p, p - n)
    mirror, neg = np.abs(qi), qi < 0

    kx = fft.fftfreq(n) * n
    ky = fft.rfftfreq(n) * n
    ex, ey = _phases(kx, u[:, 0], n), _phases(ky, u[:, 1], n).T
    acc = np.zeros((3, n, len(ky)), dtype=np.complex64)
    for j in range(3):
        src = (ex * pol_t[:, j].astype(np.float32)) @ ey  # the polarization's spectrum
        for i in range(3):
            if j == 1:  # y-polarized = x-polarized with the axes swapped
                comp = quad[0][:, :, (1, 0, 2)[i]].T
            else:
                comp = quad[j][:, :, i]
            kern = comp[np.ix_(mirror, mirror)]
            odd_x, odd_y = _PARITY[j][i]
            if odd_x:
                kern[neg, :] *= -1
            if odd_y:
                kern[:, neg] *= -1
            spec = fft.rfft2(kern, workers=-1)
            spec *= src
            acc[i] += spec
        del src, spec, kern
    table = np.empty((m, m, 3), dtype=np.float32)
    for i in range(3):
        table[:, :, i] = fft.irfft2(acc[i], s=(n, n), workers=-1)[:m, :m]
    return table


@njit(cache=True, parallel=True)
def _spline_eval(coef, x0, inv_h, lo, hi, xs, ys, out):
    """Cubic B-spline of coef (M, M, 3) at (xs, ys); NaN and a True flag off [lo, hi]."""
    flag = np.zeros(xs.size, dtype=np.bool_)
    for n in prange(xs.size):
        x, y = xs[n], ys[n]
        if not (x >= lo and x <= hi and y >= lo and y <= hi):
            out[n, 0] = out[n, 1] = out[n, 2] = np.nan
            flag[n] = True
            continue
        fx, fy = (x - x0) * inv_h, (y - x0) * inv_h
        ix, iy = int(np.floor(fx)), int(np.floor(fy))
        tx, ty = fx - ix, fy - iy
        wx = (
            (1 - tx) ** 3 / 6,
            (3 * tx**3 - 6 * tx**2 + 4) / 6,
            (-3 * tx**3 + 3 * tx**2 + 3 * tx + 1) / 6,
            tx**3 / 6,
        )
        wy = (
            (1 - ty) ** 3 / 6,
            (3 * ty**3 - 6 * ty**2 + 4) / 6,
            (-3 * ty**3 + 3 * ty**2 + 3 * ty + 1) / 6,
            ty**3 / 6,
        )
        b0 = b1 = b2 = 0.0
        for a in range(4):
            for b in range(4):
                w = wx[a] * wy[b]
                b0 += w * coef[ix - 1 + a, iy - 1 + b, 0]
                b1 += w * coef[ix - 1 + a, iy - 1 + b, 1]
                b2 += w * coef[ix - 1 + a, iy - 1 + b, 2]
        out[n, 0], out[n, 1], out[n, 2] = b0, b1, b2
    return flag


class HalbachField:
    """The field of a Halbach magnet matrix, tabulated at the gap height for speed.

    Parameters
    ----------
    config : HalbachConfig
    tabulate : bool
        Tabulate at ``config.gap_mm`` and interpolate (else every call is direct).
    grid_mm : float
        Table spacing, mm; rounded down to a whole number of nodes per cell.  At most
        ``gap_mm / 4``.  0.25 mm at a 2 mm gap interpolates to ~1e-6 T.
    cache_dir : str or Path, optional
        Folder of the table cache (default ``$MAGPIPE_CACHE_DIR`` or ``~/.cache/magpipe``).

    Attributes
    ----------
    positions_mm, polarizations_t : ndarray (C, 2) mm, (C, 3) T
        Centres (x, y) and polarizations of the magnets, imperfections included.
    grid_mm : float or None
        The table's node spacing, mm.
    table_half_mm : float or None
        Half-width of the square ``|x|, |y| <= table_half_mm`` that ``field_t`` interpolates.
    cache_path : Path or None
        The table's cache file (None when not tabulated or the cache is not writable).
    tabulation_s : float
        Seconds spent tabulating in this construction (0.0 if loaded from the cache).
    """

    def __init__(self, config, *, tabulate=True, grid_mm=0.25, cache_dir=None):
        if not isinstance(config, HalbachConfig):
            raise InputError(f"config must be a HalbachConfig; got {type(config).__name__}")
        self.config = config
        self.positions_mm, self.polarizations_t = _magnets(config)
        self.grid_mm = self.table_half_mm = self.cache_path = None
        self.tabulation_s = 0.0
        self._coef = None
        if not tabulate:
            return
        top = config.gap_mm / 4  # finer than the gap: the table's shifts stay exact
        if not (math.isfinite(_real(grid_mm)) and 0 < grid_mm <= top):
            raise InputError(f"grid_mm must be in (0, gap_mm / 4 = {top:g}]; got {grid_mm!r}")
        h = config.cell_mm / math.ceil(config.cell_mm / grid_mm - 1e-9)
        self.table_half_mm = config.half_width_mm + config.pitch_mm / 2
        half_nodes = math.ceil(self.table_half_mm / h - 1e-9) + _PAD_NODES
        self.grid_mm, self._x0, m = h, -half_nodes * h, 2 * half_nodes + 1
        table = self._cached_table(h, m, cache_dir)
        from scipy.ndimage import spline_filter1d

        coef = spline_filter1d(table, order=3, axis=0, mode="mirror")
        self._coef = np.ascontiguousarray(spline_filter1d(coef, order=3, axis=1, mode="mirror"))

    def _cached_table(self, h, m, cache_dir):
        """The table (m, m, 3) T: loaded from the cache, or computed and saved."""
        spec = {"version": _VERSION, "config": asdict(self.config), "grid_mm": h, "nodes": m}
        key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]
        folder = cache_dir_of(cache_dir)
        path = folder / f"halbach-{key}.npz"
        with contextlib.suppress(Exception):  # a missing or damaged file is recomputed
            with np.load(path) as f:
                if str(f["key"]) == key and f["b_t"].shape == (m, m, 3):
                    self.cache_path = path
                    return f["b_t"]
        t0 = time.perf_counter()
        table = _tabulate(
            self.positions_mm,
            self.polarizations_t,
            self.config.magnet_mm,
            self.config.gap_mm,
            self._x0,
            h,
            m,
        )
        self.tabulation_s = time.perf_counter() - t0
        with contextlib.suppress(OSError, InputError):  # an unwritable cache only costs time
            folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, b_t=table, key=key, spec=json.dumps(spec))
            self.cache_path = path
        return table

    @property
    def interior_mm(self):
        """Half-width, mm, of the central square where edge effects are small (one pitch in)."""
        return self.config.half_width_mm - self.config.pitch_mm

    def _points(self, x_mm, y_mm, z_mm):
        z = self.config.gap_mm if z_mm is None else z_mm
        try:
            x, y, z = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x_mm, y_mm, z)))
        except ValueError as exc:
            raise InputError(f"x_mm, y_mm and z_mm must broadcast together: {exc}") from None
        return x.shape, x.ravel(), y.ravel(), z.ravel()

    def _direct(self, x, y, z):
        out = np.full((x.size, 3), np.nan)
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        if np.any(ok & (z <= 0)):
            raise InputError(f"z_mm must be above the magnets (> 0); got {z[ok].min():g}")
        out[ok] = _direct_b_t(
            np.column_stack([x[ok], y[ok], z[ok]]),
            self.positions_mm,
            self.polarizations_t,
            self.config.magnet_mm,
        )
        return out

    def field_direct_t(self, x_mm, y_mm, z_mm=None):
        """Return B (..., 3) T at world points by magpylib, summing every magnet.

        Parameters
        ----------
        x_mm, y_mm : array_like, mm
            World positions; they broadcast with each other and with ``z_mm``.
        z_mm : array_like, optional
            Height above the magnets' top faces, mm (> 0); default ``config.gap_mm``.

        Returns
        -------
        ndarray (..., 3)
            ``(Bx, By, Bz)`` in T; NaN where an input is not finite.
        """
        shape, x, y, z = self._points(x_mm, y_mm, z_mm)
        return self._direct(x, y, z).reshape(*shape, 3)

    def field_t(self, x_mm, y_mm, z_mm=None):
        """Return B (..., 3) T at world points, from the table where it covers them.

        Same arguments and result as :meth:`field_direct_t`.  Points on the table
        (``|x|, |y| <= table_half_mm`` at ``z_mm == config.gap_mm``) are interpolated,
        all others are evaluated directly (slow); nothing is extrapolated.
        """
        shape, x, y, z = self._points(x_mm, y_mm, z_mm)
        if self._coef is None:
            return self._direct(x, y, z).reshape(*shape, 3)
        out = np.empty((x.size, 3))
        args = (self._coef, self._x0, 1.0 / self.grid_mm, -self.table_half_mm, self.table_half_mm)
        at_gap = None if z_mm is None else z == self.config.gap_mm
        if at_gap is None or at_gap.all():
            rest = _spline_eval(*args, x, y, out)
        else:
            on = np.flatnonzero(at_gap)
            part = np.empty((on.size, 3))
            off = _spline_eval(*args, x[on], y[on], part)
            out[on] = part
            rest = ~at_gap
            rest[on[off]] = True
        if rest.any():
            out[rest] = self._direct(x[rest], y[rest], z[rest])
        return out.reshape(*shape, 3)
