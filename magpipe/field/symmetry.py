"""The translations (and heading turns) under which a field model's readings repeat.

A periodic field repeats every pitch in x and y; some repeat more often.  A field of odd
harmonics only (Trumper's crossed matrix, ``Bz ~ cos kx cos ky``) is exactly invariant
under ``(x, y) -> (x + p/2, y + p/2)``: in a product term ``cos(h k x) cos(m k y)`` the shift
gives ``(-1)^(h+m) = +1``.  No sensor layout tells such twins apart from the readings
alone; the start hint and the motion must, and the solvers need to know the lattice to
count on it.

:func:`find_symmetry` searches a model for such translations by the readings themselves
(not by its coefficients' parity, so it holds for any basis and any layout): a shift ``s``
is a symmetry where the noise-weighted distance of the readings at ``P + s`` from those at
``P`` stays within ``sigmas`` at nearly every pose ``P``.  The shifts found, with the pitch
lattice, generate a 2D lattice; its reduced basis is what the solvers fold acquisitions
with, and its Voronoi cell is the region a start hint must lie in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Symmetry", "find_symmetry", "pitch_symmetry"]

_TURNS = (0.5 * np.pi, np.pi, 1.5 * np.pi)


@dataclass(frozen=True)
class Symmetry:
    """The lattice of translations under which a model's readings repeat.

    Attributes
    ----------
    basis_mm : ((ax, ay), (bx, by)), a reduced basis of the lattice, mm (``a`` the shortest)
    pitch_mm : the array's pitch
    turns : heading turns (rad) under which the readings repeat (with a translation)
    broken_by_maps : the model's field maps tell the twins apart (inside the mapped area)
    """

    basis_mm: tuple
    pitch_mm: float
    turns: tuple = ()
    broken_by_maps: bool = False

    @property
    def lookalike_mm(self):
        """Distance to the nearest look-alike pose (the lattice's shortest vector), mm."""
        return float(np.hypot(*self.basis_mm[0]))

    @property
    def is_pitch(self):
        """True when the readings repeat only every pitch (the plain square lattice)."""
        return abs(self.lookalike_mm - self.pitch_mm) < 1e-6 * self.pitch_mm and _area(self) > 0.99 * (
            self.pitch_mm**2
        )

    def fold(self, dx_mm, dy_mm):
        """The lattice vector nearest (dx, dy): (sx, sy) mm (arrays broadcast)."""
        (ax, ay), (bx, by) = self.basis_mm
        det = ax * by - ay * bx
        dx, dy = np.asarray(dx_mm, float), np.asarray(dy_mm, float)
        i0 = np.floor((by * dx - bx * dy) / det)
        j0 = np.floor((-ay * dx + ax * dy) / det)
        best = np.full(np.broadcast(dx, dy).shape, np.inf)
        sx = np.zeros_like(best)
        sy = np.zeros_like(best)
        for di in (0, 1):  # the nearest lattice point is a corner of the cell or a neighbour
            for dj in (-1, 0, 1, 2):
                for ei in (-1, 0):
                    i, j = i0 + di + ei, j0 + dj
                    px, py = i * ax + j * bx, i * ay + j * by
                    d = (dx - px) ** 2 + (dy - py) ** 2
                    closer = d < best
                    best = np.where(closer, d, best)
                    sx = np.where(closer, px, sx)
                    sy = np.where(closer, py, sy)
        return sx, sy

    def hint_rule(self):
        """Where a start hint must lie for the right twin to be chosen, in words."""
        (ax, ay), (bx, by) = self.basis_mm
        la, lb = np.hypot(ax, ay), np.hypot(bx, by)
        if self.is_pitch:
            return f"|dx| < {self.pitch_mm / 2:.4g} mm and |dy| < {self.pitch_mm / 2:.4g} mm"
        diamond = abs(la - lb) < 1e-6 * la and abs(ax * bx + ay * by) < 1e-6 * la * lb
        if diamond and abs(abs(ax) - abs(ay)) < 1e-6 * la:
            return f"|dx| + |dy| < {abs(ax):.4g} mm"
        return f"within {la / 2:.4g} mm"

    def describe(self):
        """One line for the user: the repeat and what it means for the start hint."""
        if self.is_pitch:
            text = (
                f"readings repeat every pitch ({self.pitch_mm:.4g} mm) in x and y: a start hint "
                f"must lie within {self.hint_rule()} of the true start"
            )
        else:
            (ax, ay), (bx, by) = self.basis_mm
            text = (
                f"readings repeat every ({ax:.4g}, {ay:.4g}) mm and ({bx:.4g}, {by:.4g}) mm "
                f"(look-alikes {self.lookalike_mm:.4g} mm apart, not only every pitch): a start "
                f"hint must lie within {self.hint_rule()} of the true start"
            )
        if self.broken_by_maps:
            text += "; inside the field maps the magnets' own errors tell the twins apart"
        if self.turns:
            text += "; they also repeat under heading turns of " + ", ".join(
                f"{np.rad2deg(t):.0f} deg" for t in self.turns
            )
        return text

    def to_dict(self):
        return {
            "lattice_mm": [list(map(float, v)) for v in self.basis_mm],
            "lookalike_mm": self.lookalike_mm,
            "turns_rad": [float(t) for t in self.turns],
            "broken_by_maps": bool(self.broken_by_maps),
            "hint": self.hint_rule(),
        }

    @classmethod
    def from_dict(cls, doc, pitch_mm):
        (ax, ay), (bx, by) = doc["lattice_mm"]
        return cls(
            ((float(ax), float(ay)), (float(bx), float(by))),
            float(pitch_mm),
            tuple(float(t) for t in doc.get("turns_rad", ())),
            bool(doc.get("broken_by_maps", False)),
        )


def _area(sym):
    (ax, ay), (bx, by) = sym.basis_mm
    return abs(ax * by - ay * bx)


def pitch_symmetry(pitch_mm):
    """The plain lattice: readings repeat every pitch in x and y."""
    return Symmetry(((float(pitch_mm), 0.0), (0.0, float(pitch_mm))), float(pitch_mm))


def _distances(model, poses, shift, turn=0.0):
    """Noise-weighted readings distance (N,) between poses and poses moved by ``shift``."""
    sw = 1.0 / np.asarray(model.noise_v, float)
    h0, _ = model.predict(poses[:, 0], poses[:, 1], poses[:, 2])
    h1, _ = model.predict(poses[:, 0] + shift[0], poses[:, 1] + shift[1], poses[:, 2] + turn)
    return np.sqrt(np.sum(((h1 - h0) * sw) ** 2, axis=1))


def _search(model, poses, pitch, turn, grid, sigmas, h0, sw):
    """Starts (K, 2): shifts within one pitch cell, local minima of the readings' distance."""
    g = pitch * np.arange(grid) / grid
    sx, sy = np.meshgrid(g, g, indexing="ij")
    shifts = np.stack([sx.ravel(), sy.ravel()], axis=1)
    n = len(poses)
    q = np.repeat(poses, len(shifts), axis=0)
    q[:, 0] += np.tile(shifts[:, 0], n)
    q[:, 1] += np.tile(shifts[:, 1], n)
    q[:, 2] += turn
    h1, _ = model.predict(q[:, 0], q[:, 1], q[:, 2])
    d2 = np.sum(((h1.reshape(n, len(shifts), -1) - h0[:, None, :]) * sw) ** 2, axis=2)
    s = np.median(d2, axis=0).reshape(grid, grid)
    if turn == 0.0:
        s[0, 0] = np.inf  # the identity
    sp = np.pad(s, 1, mode="wrap")  # shifts are periodic in the pitch
    c = sp[1:-1, 1:-1]
    ok = (c <= sp[:-2, 1:-1]) & (c <= sp[2:, 1:-1]) & (c <= sp[1:-1, :-2]) & (c <= sp[1:-1, 2:])
    # worth refining where the readings are already within a few times the threshold (a
    # symmetry's basin is a parabola about it, at most half a grid step away)
    ok &= np.isfinite(c) & (c < (25 * sigmas) ** 2)
    ii, jj = np.nonzero(ok)
    return np.stack([g[ii], g[jj]], axis=1)


def _refine(model, poses, start, turn, h0, sw, iters=12):
    """Gauss-Newton on the shift: the one whose readings best repeat those at ``poses``."""
    s = np.array(start, float)
    n = len(poses)
    for _ in range(iters):
        h1, jac = model.predict(poses[:, 0] + s[0], poses[:, 1] + s[1], poses[:, 2] + turn)
        r = ((h1 - h0) * sw).ravel()
        j = (jac[:, :, :2] * sw[None, :, None]).reshape(-1, 2)
        a = j.T @ j + 1e-12 * np.eye(2)
        step = -np.linalg.solve(a, j.T @ r)
        s += step
        if np.hypot(*step) < 1e-7:
            break
    h1, _ = model.predict(poses[:, 0] + s[0], poses[:, 1] + s[1], poses[:, 2] + turn)
    return s, np.sqrt(np.sum(((h1 - h0) * sw) ** 2, axis=1)).reshape(n)


def _snap(s, pitch, tol=0.02):
    """The shift as a fraction k/N of the pitch: the translations that repeat a pitch-periodic
    field form a finite group modulo the pitch, so N s lies on the pitch lattice for a small
    N; the refinement's optimum is off it by what the model's asymmetric terms pull.  None
    where no such fraction is near."""
    for n in (1, 2, 3, 4, 6, 8, 12):
        q = np.round(s * n / pitch) * pitch / n
        if np.all(np.abs(q - s) < tol * pitch):
            return q
    return None  # a near repeat at no fraction of the pitch: not a symmetry of the array


def _reduce(vectors, pitch):
    """A reduced basis (shortest first) of the lattice the shifts and the pitch generate."""
    gens = [np.array(v, float) for v in vectors] + [np.array([pitch, 0.0]), np.array([0.0, pitch])]
    # candidate vectors: small integer combinations of the generators
    cands = set()
    for g in gens:
        for k in range(-3, 4):
            for a in range(-2, 3):
                for b in range(-2, 3):
                    v = k * g + np.array([a * pitch, b * pitch])
                    cands.add((round(v[0], 6), round(v[1], 6)))
    cands = sorted((c for c in cands if np.hypot(*c) > 1e-6 * pitch), key=lambda c: (np.hypot(*c), c))
    a = np.array(cands[0])
    for c in cands[1:]:
        b = np.array(c)
        det = a[0] * b[1] - a[1] * b[0]
        if abs(det) < 1e-6 * pitch**2:
            continue
        inv = np.array([[b[1], -b[0]], [-a[1], a[0]]]) / det
        if all(np.allclose(inv @ g, np.round(inv @ g), atol=1e-4) for g in gens):
            # a canonical sign: a along +x (or +y), b with a positive determinant
            if a[0] < -1e-9 or (abs(a[0]) <= 1e-9 and a[1] < 0):
                a = -a
            if a[0] * b[1] - a[1] * b[0] < 0:
                b = -b
            return (tuple(a.tolist()), tuple(b.tolist()))
    return ((float(pitch), 0.0), (0.0, float(pitch)))


def find_symmetry(model, *, sigmas=3.0, n_poses=48, grid=32, theta_range_rad=0.0, seed=0):
    """Return the :class:`Symmetry` of a model's readings (translations, heading turns).

    Parameters
    ----------
    model : FieldModel.  Its periodic part is searched (a model with field maps: without
        them, which is what holds outside the maps; whether the maps tell twins apart is
        checked at poses inside the maps and returned as ``broken_by_maps``).
    sigmas : a shift repeats the readings when their noise-weighted distance stays within
        this at 95 % of the poses (the model's noise: its fit residual, so "within the noise"
        means "as alike as the model can say").
    n_poses, grid : poses sampled over a pitch (seeded); the shift grid per pitch axis
    theta_range_rad : the poses' headings are drawn within +-this
    """
    from dataclasses import replace

    pitch = model.pitch_mm
    plain = model
    if model.residual_map is not None:
        # outside its maps a calibrated model is the plain one, at the plain one's noise
        before = model.residual_map.info.get("residual_rms_before_v", {})
        noise = [max(float(before.get(c, n)), n) for c, n in zip(model.channels, model.noise_v, strict=True)]
        plain = replace(model, residual_map=None, noise_v=np.array(noise))
    rng = np.random.default_rng(seed)
    lay = model.layout
    poses = np.column_stack(
        [
            lay.zero_x_mm + rng.uniform(0, pitch, n_poses),
            lay.zero_y_mm + rng.uniform(0, pitch, n_poses),
            rng.uniform(-theta_range_rad, theta_range_rad, n_poses),
        ]
    )
    sw = 1.0 / np.asarray(plain.noise_v, float)
    h0, _ = plain.predict(poses[:, 0], poses[:, 1], poses[:, 2])
    found, turns = [], []
    for turn in (0.0, *_TURNS):
        for st in _search(plain, poses, pitch, turn, grid, sigmas, h0, sw):
            s, d = _refine(plain, poses, st, turn, h0, sw)
            if np.quantile(d, 0.95) >= sigmas:
                continue
            s = _snap((s + pitch / 2) % pitch - pitch / 2, pitch)  # the representative nearest 0
            if s is None:
                continue
            # the lattice point itself must repeat the readings (not only the refined optimum)
            if np.quantile(_distances(plain, poses, s, turn), 0.95) >= sigmas:
                continue
            if turn == 0.0:
                if np.hypot(*s) > 1e-3 * pitch and not any(
                    np.hypot(*((s - f + pitch / 2) % pitch - pitch / 2)) < 1e-3 * pitch for f in found
                ):
                    found.append(s)
            elif turn not in turns:
                turns.append(turn)
    basis = _reduce(found, pitch)
    sym = Symmetry(basis, float(pitch), tuple(turns))
    if model.residual_map is not None and not sym.is_pitch:
        sym = replace(sym, broken_by_maps=_maps_break(model, sym, sigmas, rng))
    return sym


def _maps_break(model, sym, sigmas, rng, n=48):
    """True where the model with its maps tells lattice twins apart inside the maps."""
    rm = model.residual_map
    s_xy = np.array([[s.x_mm, s.y_mm] for s in model.layout.sensors])
    # platen poses (heading 0) whose every sensor lies in its own map (world frame), both at
    # p and at its twin p + a
    lo = (rm.origin_mm + 2 * rm.step_mm - s_xy).max(axis=0)
    hi = (rm.origin_mm + (np.array(rm.coef.shape[2:]) - 3) * rm.step_mm - s_xy).min(axis=0)
    a = np.array(sym.basis_mm[0])
    lo_p = lo + np.maximum(-a, 0)
    hi_p = hi - np.maximum(a, 0)
    if np.any(hi_p <= lo_p):
        return False
    poses = np.column_stack([rng.uniform(lo_p[0], hi_p[0], n), rng.uniform(lo_p[1], hi_p[1], n), np.zeros(n)])
    return bool(np.median(_distances(model, poses, a)) > sigmas)
