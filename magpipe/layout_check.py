"""layout-check: judge a sensor layout before building it, from a fitted model of the array.

Over one pitch (a grid of x, y; and theta over a range for dof 3) it gives the
Cramer-Rao bound of that layout with the model's noise (RMS, worst value, worst spot)
and searches for ambiguity: pose pairs farther apart than pitch/20 whose noise-free
readings differ by less than ``sigmas`` in the noise-weighted norm
``sqrt(sum_c ((h_c(p) - h_c(q)) / sigma_c)^2)``, which no solver can tell apart.

The layout may differ from the model's (to design a new layout over the same array):
a model's Fourier coefficients describe each sensor's *world* field, a function of
where the sensor is over the array, so a sensor that keeps its id but moves is
evaluated by its own coefficients at its new position.  A sensor the model has no
coefficients for borrows another sensor's (``field_from``).  Residual maps are dropped
(they hold only where the sensor swept while fitting); a different ``gap_mm`` in the
layout moves the field with the model's Laplace decay.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputError, ModelError

__all__ = ["layout_check", "LayoutCheckResult", "model_for_layout"]

_UNIT = {"x": "um", "y": "um", "theta": "urad"}
_SCALE = {"x": 1e3, "y": 1e3, "theta": 1e6}


@dataclass
class LayoutCheckResult:
    """The bound over a pitch and the ambiguity search of one layout."""

    layout: str
    dof: int
    bound: dict
    worst_pose: dict
    ambiguity: dict
    grid: dict
    notes: list = field(default_factory=list)
    plots: list = field(default_factory=list)
    maps: dict = field(default_factory=dict, repr=False)  # arrays behind the plot
    uniqueness: dict | None = None  # over the model's field maps (magpipe.absolute), if any

    def to_dict(self):
        from .absolute import uniqueness_json

        return {
            "layout": self.layout,
            "dof": self.dof,
            "grid": self.grid,
            "bound": self.bound,
            "worst_pose": self.worst_pose,
            "ambiguity": self.ambiguity,
            "uniqueness": uniqueness_json(self.uniqueness),
            "notes": self.notes,
        }

    def summary(self):
        g = self.grid
        lines = [
            f"layout {self.layout}: dof {self.dof}, {g['nx']} x {g['ny']} poses over one "
            f"pitch ({g['pitch_mm']:g} mm)"
            + (f" x {g['n_theta']} theta in +-{g['theta_range_deg']:g} deg" if self.dof == 3 else "")
            + f", noise {g['noise_mean_v'] * 1e3:.3g} mV mean"
        ]
        parts = [
            f"{ax} rms {b['rms']:.4g} {b['unit']}, worst {b['worst']:.4g} {b['unit']}"
            for ax, b in self.bound.items()
            if ax in _UNIT
        ]
        lines.append("Cramer-Rao bound: " + "; ".join(parts))
        if self.bound["singular_poses"]:
            lines.append(
                f"the readings do not fix the pose at {self.bound['singular_poses']} "
                f"grid poses (singular information)"
            )
        w = self.worst_pose
        lines.append(
            f"worst spot: {_pose(w)}: "
            + ", ".join(
                f"{ax} {w[ax + '_bound']:.4g} {_UNIT[ax]}" for ax in ("x", "y", "theta") if ax + "_bound" in w
            )
        )
        a = self.ambiguity
        if "symmetry" in a:
            from .field.symmetry import Symmetry

            lines.append("symmetry: " + Symmetry.from_dict(a["symmetry"], g["pitch_mm"]).describe())
        pair = a["nearest_pair"]
        near = (
            ""
            if pair is None
            else f"{_pose(pair['a'])} and {_pose(pair['b'])}, {pair['separation_mm']:.3g} mm "
            f"apart, readings {pair['distance_sigma']:.3g} sigma apart"
        )
        if a["ambiguous_poses"]:
            lines.append(
                f"AMBIGUOUS: {a['ambiguous_poses']} of {a['poses_checked']} poses have "
                f"a look-alike farther than {a['exclusion_mm']:.3g} mm (besides the symmetry) within "
                f"{a['threshold_sigma']:g} sigma; worst pair {near}"
            )
        else:
            lines.append(
                f"ambiguity: none within {a['threshold_sigma']:g} sigma"
                + (f"; nearest look-alike pair {near}" if pair else "")
            )
        if self.uniqueness is not None:
            from .absolute import describe_uniqueness

            lines.append(describe_uniqueness(self.uniqueness))
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _pose(p):
    s = f"({p['x_mm']:.2f}, {p['y_mm']:.2f}) mm"
    return s + (f" theta {np.rad2deg(p['theta_rad']):.2f} deg" if p.get("theta_rad") else "")


def model_for_layout(model, layout, field_from=None):
    """Return (the model re-targeted to ``layout``, notes): each sensor's field at its new place.

    Raises ModelError when the pitch differs, or a sensor has neither coefficients in the
    model nor a ``field_from`` sensor to borrow them from, or reads a field component the
    model did not fit for it.
    """
    from .field.model import world_components

    notes = []
    ml = model.layout
    if abs(ml.pitch_mm - layout.pitch_mm) > 1e-9:
        raise ModelError(
            f"the layout's pitch is {layout.pitch_mm} mm; the model was fitted over a {ml.pitch_mm} mm array"
        )
    index = {s.id: i for i, s in enumerate(ml.sensors)}
    if field_from is not None and field_from not in index:
        raise ModelError(f"--field-from {field_from}: the model has sensors {', '.join(index)}")
    noise_of = dict(zip(ml.channels, model.noise_v, strict=True))
    off_of = dict(zip(ml.channels, model.offset_v, strict=True))
    coef, noise, offset = [], [], []
    for s in layout.sensors:
        src = s.id if s.id in index else field_from
        if src is None:
            raise ModelError(
                f"sensor {s.id} has no field coefficients in the model (it has "
                f"{', '.join(index)}): keep the model's sensor ids and move "
                f"them, or give --field-from SENSOR"
            )
        if src != s.id:
            notes.append(f"sensor {s.id} uses the field of model sensor {src}")
        ms = ml.sensors[index[src]]
        need = set(world_components(s.axes))
        have = set(world_components(ms.axes))
        if not need <= have:
            raise ModelError(
                f"sensor {s.id} reads {'/'.join(s.axes)} but the model fitted "
                f"only the {'/'.join(ms.axes)} field of sensor {src}"
            )
        coef.append(model.coef[index[src]])
        src_noise = [noise_of[f"{src}_{a}"] for a in ms.axes]
        for a in s.axes:
            noise.append(noise_of.get(f"{src}_{a}", float(np.mean(src_noise))))
            offset.append(off_of.get(f"{src}_{a}", 0.0) if src == s.id else 0.0)
        moved = abs(ms.x_mm - s.x_mm) > 1e-9 or abs(ms.y_mm - s.y_mm) > 1e-9
        if moved and src == s.id:
            notes.append(
                f"sensor {s.id} moved from ({ms.x_mm:g}, {ms.y_mm:g}) to "
                f"({s.x_mm:g}, {s.y_mm:g}) mm: its world field evaluated there"
            )
    if model.residual_map is not None:
        notes.append(
            "the model's residual maps are left out (they hold where the sensors swept while fitting)"
        )
    out = replace(
        model,
        layout=layout,
        coef=np.stack(coef),
        noise_v=np.array(noise, float),
        offset_v=np.array(offset, float),
        residual_map=None,
    )
    if abs(layout.gap_mm - model.gap_mm) > 1e-9:
        notes.append(
            f"field moved from the model's gap {model.gap_mm:g} mm to the layout's {layout.gap_mm:g} mm"
        )
        out = out.with_gap(layout.gap_mm)
    return out, notes


def _lever_mm(layout):
    r = np.array([np.hypot(s.x_mm, s.y_mm) for s in layout.sensors])
    return float(np.sqrt(np.mean(r**2))) if r.size else 1.0


def _pose_dist(a, b, sym, lever):
    """Distance of poses (.., 3) modulo the readings' symmetry lattice (every pitch, or more
    often): xy in mm, theta as lever * dtheta."""
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    sx, sy = sym.fold(dx, dy)
    return np.sqrt((dx - sx) ** 2 + (dy - sy) ** 2 + (lever * (b[..., 2] - a[..., 2])) ** 2)


def _local_minima(d2, shape):
    """Mask of local minima of (M, Q) values over a candidate grid ``shape`` (nx, ny, nt)."""
    v = d2.reshape((d2.shape[0], *shape))
    vp = np.pad(v, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="wrap")  # x, y are periodic
    c = vp[:, 1:-1, 1:-1]
    ok = (c <= vp[:, :-2, 1:-1]) & (c <= vp[:, 2:, 1:-1]) & (c <= vp[:, 1:-1, :-2]) & (c <= vp[:, 1:-1, 2:])
    if shape[2] > 1:  # theta is not: its edges compare with their one neighbour
        ok[..., 1:] &= v[..., 1:] <= v[..., :-1]
        ok[..., :-1] &= v[..., :-1] <= v[..., 1:]
    return ok.reshape(d2.shape)


def _refine(model, target, start, sw, dof, pitch, theta_lim, iters=25):
    """Gauss-Newton: poses (K, 3) from ``start`` whose readings best match ``target`` (K, C)."""
    q = start.copy()
    for _ in range(iters):
        h, jac = model.predict(q[:, 0], q[:, 1], q[:, 2])
        r = (h - target) * sw
        j = jac[:, :, :dof] * sw[:, None]
        a = np.einsum("kci,kcj->kij", j, j)
        a += np.eye(dof) * (1e-9 * np.trace(a, axis1=1, axis2=2)[:, None, None] + 1e-12)
        g = np.einsum("kci,kc->ki", j, r)
        step = -np.linalg.solve(a, g[..., None])[..., 0]
        n = np.hypot(step[:, 0], step[:, 1])
        scale = np.minimum(1.0, (pitch / 8) / np.maximum(n, 1e-300))
        q[:, :dof] += step * scale[:, None]
        if dof == 3:
            q[:, 2] = np.clip(q[:, 2], -theta_lim, theta_lim)
    h, _ = model.predict(q[:, 0], q[:, 1], q[:, 2])
    return q, np.sum(((h - target) * sw) ** 2, axis=1)


def _ambiguity(model, poses, dof, pitch, lever, theta_lim, n_cand, n_theta_c, sigmas, sym, keep=4, chunk=256):
    """For each pose: its nearest look-alike (pose, distance in sigma) beyond pitch/20, not
    counting the translations of the readings' symmetry ``sym`` (which no layout breaks).

    Candidates: the local minima of the readings' distance over a candidate grid (other
    basins), refined by Gauss-Newton, and the sphere of radius pitch/20 around the pose
    (the edge of its own basin, where a flat valley shows).
    """
    lay = model.layout
    sw = 1.0 / np.asarray(model.noise_v, float)
    gx = lay.zero_x_mm + pitch * np.arange(n_cand) / n_cand
    gy = lay.zero_y_mm + pitch * np.arange(n_cand) / n_cand
    gt = np.linspace(-theta_lim, theta_lim, n_theta_c) if dof == 3 else np.zeros(1)
    shape = (n_cand, n_cand, len(gt))
    cand = np.stack(np.meshgrid(gx, gy, gt, indexing="ij"), axis=-1).reshape(-1, 3)
    hq = model.predict(cand[:, 0], cand[:, 1], cand[:, 2])[0] * sw
    hp = model.predict(poses[:, 0], poses[:, 1], poses[:, 2])[0] * sw
    # float32 is enough to find the grid's minima (the refinement is float64)
    hq32, hp32 = hq.astype(np.float32), hp.astype(np.float32)
    excl = pitch / 20
    best_d = np.full(len(poses), np.inf)
    best_q = np.full((len(poses), 3), np.nan)
    nq2 = np.sum(hq32**2, axis=1)
    for i in range(0, len(poses), chunk):
        p = poses[i : i + chunk]
        a = hp[i : i + chunk]
        a32 = hp32[i : i + chunk]
        d2 = np.sum(a32**2, axis=1)[:, None] + nq2[None, :] - 2 * a32 @ hq32.T
        # local minima of the readings' distance, away from p: the starts of the refinement
        r, c = np.nonzero(_local_minima(d2, shape))
        far = _pose_dist(p[r], cand[c], sym, lever) > excl
        r, c = r[far], c[far]
        order = np.lexsort((d2[r, c], r))
        r, c = r[order], c[order]
        rank = np.arange(len(r)) - np.searchsorted(r, r)
        sel = rank < keep
        k = keep
        starts = np.repeat(p, k, axis=0)  # rows without k minima refine p itself: discarded
        ok = np.zeros(len(p) * k, bool)
        slot = r[sel] * k + rank[sel]
        starts[slot] = cand[c[sel]]
        ok[slot] = True
        target = np.repeat(a / sw, k, axis=0)
        q, d2r = _refine(model, target, starts, sw, dof, pitch, theta_lim)
        sep = _pose_dist(np.repeat(p, k, axis=0), q, sym, lever)
        d2r = np.where(ok & (sep > excl) & np.isfinite(d2r), d2r, np.inf).reshape(-1, k)
        j = np.argmin(d2r, axis=1)
        rows = np.arange(len(p))
        best_d[i : i + chunk] = np.sqrt(d2r[rows, j])
        best_q[i : i + chunk] = q.reshape(-1, k, 3)[rows, j]
    # p's own basin: its nearest pose beyond pitch/20 lies on that sphere around p
    dirs = _directions(dof)
    ring = poses[:, None, :] + excl * dirs[None, :, :] * np.array([1.0, 1.0, 1.0 / lever])
    if dof == 3:
        ring[..., 2] = np.clip(ring[..., 2], -theta_lim, theta_lim)
    ring = ring.reshape(-1, 3)
    hr = model.predict(ring[:, 0], ring[:, 1], ring[:, 2])[0] * sw
    d_ring = np.sqrt(np.sum((hr.reshape(len(poses), len(dirs), -1) - hp[:, None, :]) ** 2, axis=2))
    j = np.argmin(d_ring, axis=1)
    rows = np.arange(len(poses))
    closer = d_ring[rows, j] < best_d
    best_d = np.where(closer, d_ring[rows, j], best_d)
    best_q[closer] = ring.reshape(len(poses), len(dirs), 3)[rows, j][closer]
    return best_d, best_q


def _directions(dof, n=48):
    """Unit directions in (x, y, lever * theta): a circle for dof 2, a sphere for dof 3."""
    if dof == 2:
        a = 2 * np.pi * np.arange(n // 2) / (n // 2)
        return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    i = np.arange(n) + 0.5  # Fibonacci sphere
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z**2)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def layout_check(
    layout,
    model,
    *,
    dof=2,
    grid=24,
    theta_range_deg=16.0,
    n_theta=5,
    sigmas=3.0,
    field_from=None,
    plots=None,
    uniqueness_per_pitch=6,
):
    """Cramer-Rao bound and ambiguity of ``layout`` over one pitch; a :class:`LayoutCheckResult`.

    Parameters
    ----------
    layout : Layout, layout JSON or built-in name
    model : FieldModel or model JSON (its world field per sensor and its noise)
    dof : 2 (theta held at 0) or 3 (theta over +-``theta_range_deg`` in ``n_theta`` steps)
    grid : grid points per pitch axis (the ambiguity search starts from the local minima
        over a candidate grid twice as fine for dof 2, as fine for dof 3, then refines)
    sigmas : readings closer than this (noise-weighted norm) are ambiguous
    field_from : model sensor whose field sensors unknown to the model borrow
    plots : folder for ``bound_map.png`` (created if missing), or None
    uniqueness_per_pitch : where the model has field maps and the layout is the model's own,
        the poses a pitch across at which the margin to the nearest look-alike over the
        mapped area is found (:func:`magpipe.absolute.uniqueness`: how unique each pose is
        for ``estimate --absolute``)
    """
    from .crlb import crlb_std
    from .field.model import load_model
    from .layout import load_layout

    if dof not in (2, 3):
        raise InputError(f"dof must be 2 or 3; got {dof}")
    if grid < 4 or grid > 200:
        raise InputError(f"grid must be 4..200 points per axis; got {grid}")
    if not sigmas > 0:
        raise InputError(f"sigmas must be positive; got {sigmas}")
    if dof == 3 and not (0 <= theta_range_deg < 90 and n_theta >= 1):
        raise InputError(f"theta range must be 0..90 deg; got {theta_range_deg}")
    lay = load_layout(layout)
    full = load_model(model)
    m, notes = model_for_layout(full, lay, field_from)
    pitch = lay.pitch_mm
    th_lim = float(np.deg2rad(theta_range_deg)) if dof == 3 else 0.0
    n_th = (n_theta if n_theta % 2 else n_theta + 1) if dof == 3 and th_lim > 0 else 1
    gx = lay.zero_x_mm + pitch * np.arange(grid) / grid
    gy = lay.zero_y_mm + pitch * np.arange(grid) / grid
    gt = np.linspace(-th_lim, th_lim, n_th) if n_th > 1 else np.zeros(1)
    poses = np.stack(np.meshgrid(gx, gy, gt, indexing="ij"), axis=-1).reshape(-1, 3)
    std = crlb_std(m, poses[:, 0], poses[:, 1], poses[:, 2], dof)
    axes = ("x", "y", "theta")[:dof]
    fin = np.all(np.isfinite(std), axis=1)
    bound = {"singular_poses": int((~fin).sum())}
    for k, ax in enumerate(axes):
        s = std[fin, k] * _SCALE[ax]
        bound[ax] = {
            "unit": _UNIT[ax],
            "rms": float(np.sqrt(np.mean(s**2))) if s.size else None,
            "worst": float(np.max(std[:, k]) * _SCALE[ax]),
        }
    pos = np.where(fin, np.hypot(std[:, 0], std[:, 1]), np.inf)
    w = int(np.argmax(pos))
    worst = {"x_mm": float(poses[w, 0]), "y_mm": float(poses[w, 1]), "theta_rad": float(poses[w, 2])}
    worst.update({f"{ax}_bound": float(std[w, k] * _SCALE[ax]) for k, ax in enumerate(axes)})

    lever = _lever_mm(lay)
    from .field.symmetry import find_symmetry

    sym = find_symmetry(m, sigmas=sigmas, theta_range_rad=th_lim)
    d, q = _ambiguity(
        m,
        poses,
        dof,
        pitch,
        lever,
        th_lim,
        2 * grid if dof == 2 else grid,
        max(2 * n_th - 1, 1) if dof == 3 else 1,
        sigmas,
        sym,
    )
    amb = d < sigmas
    nearest = None
    if np.isfinite(d).any():
        i = int(np.argmin(d))
        nearest = {
            "a": _pdict(poses[i]),
            "b": _pdict(q[i]),
            "distance_sigma": float(d[i]),
            "separation_mm": float(_pose_dist(poses[i], q[i], sym, lever)),
        }
    ambiguity = {
        "poses_checked": int(len(poses)),
        "ambiguous_poses": int(amb.sum()),
        "threshold_sigma": float(sigmas),
        "exclusion_mm": pitch / 20,
        "theta_lever_mm": lever,
        "nearest_pair": nearest,
        "symmetry": sym.to_dict(),
    }
    gridinfo = {
        "nx": grid,
        "ny": grid,
        "n_theta": n_th,
        "pitch_mm": pitch,
        "theta_range_deg": float(theta_range_deg) if dof == 3 else 0.0,
        "noise_mean_v": float(np.mean(m.noise_v)),
    }
    res = LayoutCheckResult(
        lay.name,
        dof,
        bound,
        worst,
        ambiguity,
        gridinfo,
        notes,
        maps={
            "x_mm": gx,
            "y_mm": gy,
            "theta_rad": gt,
            "std": std.reshape(grid, grid, n_th, dof),
            "distance_sigma": d.reshape(grid, grid, n_th),
            "poses": poses,
            "partner": q,
            "ambiguous": amb,
        },
    )
    if full.residual_map is not None:
        if _same_sensors(full.layout, lay):
            from .absolute import uniqueness

            res.uniqueness = uniqueness(full, dof, theta_range_rad=th_lim, per_pitch=uniqueness_per_pitch)
            if res.uniqueness is None:
                notes.append("no pose puts every sensor inside its field map: no uniqueness to judge")
        else:
            notes.append("the model's field maps hold for its own layout: no uniqueness over them")
    if plots is not None:
        from .plots import write_bound_map

        res.plots = [write_bound_map(plots, res)]
    return res


def _same_sensors(a, b):
    """True where two layouts put the same sensors at the same places on the same array."""
    key = [(s.id, round(s.x_mm, 9), round(s.y_mm, 9), tuple(s.axes)) for s in a.sensors]
    return (
        key == [(s.id, round(s.x_mm, 9), round(s.y_mm, 9), tuple(s.axes)) for s in b.sensors]
        and abs(a.pitch_mm - b.pitch_mm) < 1e-9
    )


def _pdict(p):
    return {"x_mm": float(p[0]), "y_mm": float(p[1]), "theta_rad": float(p[2])}
