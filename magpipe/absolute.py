"""Absolute position from the magnets' fingerprint: a global search over the mapped area.

A periodic magnet matrix reads alike every pitch (every (p/2, p/2) on a crossed matrix), so
a plain model cannot tell where on the array the platen is: a start hint picks the cell.
Real magnets differ (remanence, direction, position), and field maps over an area of
several pitches (``calibrate --kind field``) hold those differences: the readings become
unique across pitches and twins.  ``estimate --absolute`` uses them to acquire the first
sample with no hint:

1. **Candidates**: a grid ``pitch / acq_grid`` apart over every pose whose sensors all lie
   inside their maps (x, y; and theta over +-``theta_range`` in 4 deg steps for dof 3),
   the model's readings there computed once (:class:`Candidates`).
2. **Search**: the sample's chi-square at every candidate; every local minimum of the grid
   (up to :data:`MAX_STARTS`, lowest first) refined by Gauss-Newton on the full model
   (maps included); fixes that leave the maps are dropped.
3. **Decision**: the best chi-square wins; the **margin** is the distance to the best fix
   farther than pitch/20 (another cell, a twin, any other minimum) in sigma,
   ``sqrt(chi2_runner_up - chi2_best)``: given the readings, the runner-up is
   ``exp(-margin^2 / 2)`` as likely as the winner.  A fix must fit within :data:`FIT_GATE`
   chi-square a degree of freedom; where it does not, the search runs again with each
   channel left out (:func:`robust_search`).  Under ``absolute_margin`` sigma (default 4:
   odds of e^8, about 3000 : 1) or over the gate the run is refused: the readings do not
   tell where it starts (:func:`acquire`).

The fix becomes the solvers' start hint (their own acquisition then folds onto it, and
they track on as usual; re-acquisition after lost lock stays local, about the motion's
prediction).  :func:`uniqueness` is the same search on the model's noise-free readings
over a grid of poses: each pose's margin to its nearest look-alike, as ``layout-check``
and ``calibrate --kind field`` report it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .errors import InputError
from .field.kernels import workspace
from .solvers import common as C
from .solvers.common import gauss_newton_ws

__all__ = [
    "Candidates",
    "AbsoluteFix",
    "mapped_box",
    "search",
    "uniqueness",
    "start_from_first_sample",
    "acquire",
    "robust_search",
    "in_maps",
    "MIN_MARGIN_SIGMA",
]

MIN_MARGIN_SIGMA = 4.0  # default --absolute-margin: the runner-up's likelihood exp(-8) of the best's
FIT_GATE = 5.0  # chi-square a degree of freedom an absolute fix must fit within (else: one channel out)
LOO_MAX_Z = 25.0  # a channel left out must misfit by less (sigma): a map's local error, not a sensor
# reading magnets the maps never saw (a start off the maps) or a spike
MAX_STARTS = 256  # local minima of the candidate grid refined per sample
THETA_STEP_RAD = math.radians(4.0)
THETA_RANGE_RAD = math.radians(20.0)  # the solvers' default theta_range_rad
THETA_LEVER_MM = 100.0  # theta counted as 100 mm x rad in separations (as the solvers do)


def _sensor_xy(model):
    lay = model.layout
    sxy = np.array([[s.x_mm, s.y_mm] for s in lay.sensors], dtype=float)
    if model.sensor_offset_mm is not None:
        sxy = sxy + np.asarray(model.sensor_offset_mm, float)
    return sxy


def _inner_world(model):
    """Per sensor the world rectangle (S, 4: x0, x1, y0, y1) of its fitted map, taper excluded
    (the kernels' inside test: cell ``iu`` with ``pad <= iu`` and ``iu + 3 < pad + shape``)."""
    rm = model.residual_map
    pad = int(rm.info.get("margin_knots", 0))
    step = float(rm.step_mm)
    g = np.array(rm.coef.shape[2:]) - 2 * pad
    o = np.asarray(rm.origin_mm, float) + pad * step
    return np.stack([o[:, 0], o[:, 0] + (g[0] - 3) * step, o[:, 1], o[:, 1] + (g[1] - 3) * step], axis=1)


def mapped_box(model, theta_rad=0.0):
    """The box (x0, x1, y0, y1) mm of platen poses at ``theta_rad`` whose sensors all lie in
    their maps, or None (no maps, or no such pose)."""
    if model.residual_map is None:
        return None
    w = _inner_world(model)
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    sxy = _sensor_xy(model)
    rx = c * sxy[:, 0] - s * sxy[:, 1]
    ry = s * sxy[:, 0] + c * sxy[:, 1]
    x0, x1 = float(np.max(w[:, 0] - rx)), float(np.min(w[:, 1] - rx))
    y0, y1 = float(np.max(w[:, 2] - ry)), float(np.min(w[:, 3] - ry))
    box = (x0, x1, y0, y1)
    return box if box[1] > box[0] and box[3] > box[2] else None


def in_maps(model, poses):
    """(N,) bool: poses (N, 3) at which every sensor lies on its fitted map (the rectangle
    inside the taper band; cells the calibration flagged as holes count as inside here: the
    map is interpolated there, and a fix must not be pushed out of them)."""
    w = _inner_world(model)
    sxy = _sensor_xy(model)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    px = poses[:, :1] + c * sxy[:, 0] - s * sxy[:, 1]
    py = poses[:, 1:2] + s * sxy[:, 0] + c * sxy[:, 1]
    return np.all((px >= w[:, 0]) & (px < w[:, 1]) & (py >= w[:, 2]) & (py < w[:, 3]), axis=1)


@njit(cache=True)
def _refine(v, inv_var, use, starts, n_dof, m, poses_out, cost_out):
    """Gauss-Newton from each start (K, 3) into poses_out (K, 3), chi-square into cost_out (K,)."""
    n_s = m[0].shape[0]
    n_c = v.shape[0]
    ws = workspace(n_s, m[7])
    h = np.empty(n_c)
    jac = np.empty((n_c, 3))
    outside = np.zeros(n_s, dtype=np.int64)
    pose = np.empty(3)
    for k in range(starts.shape[0]):
        for i in range(3):
            pose[i] = starts[k, i]
        c, _, _ = gauss_newton_ws(v, inv_var, use, pose, n_dof, 30, 1e-7, 0.0, m, h, jac, outside, ws)
        for i in range(3):
            poses_out[k, i] = pose[i]
        cost_out[k] = c


@dataclass
class Candidates:
    """The search grid over the mapped area: poses (T, X, Y, 3), which lie in the maps
    (T, X, Y), and the model's readings there (T, X, Y, C)."""

    model: object
    dof: int
    theta_rad: float
    theta_range_rad: float
    step_mm: float
    poses: np.ndarray
    inside: np.ndarray
    readings: np.ndarray
    box: tuple

    @classmethod
    def build(cls, model, dof=2, theta_rad=0.0, theta_range_rad=THETA_RANGE_RAD, grid_per_pitch=16):
        """The candidates of ``model`` (a FieldModel with field maps) for ``dof`` 2 (theta held
        at ``theta_rad``) or 3 (theta over +-``theta_range_rad``)."""
        if model.residual_map is None:
            raise InputError(
                "--absolute needs a model with field maps over the area to search "
                "(calibrate --kind field on a run over several pitches)"
            )
        n_th = 1 if dof == 2 else max(3, int(2.0 * theta_range_rad / THETA_STEP_RAD) + 1)
        ths = np.array([theta_rad]) if n_th == 1 else np.linspace(-theta_range_rad, theta_range_rad, n_th)
        boxes = [b for b in (mapped_box(model, float(t)) for t in ths) if b is not None]
        if not boxes:
            raise InputError("no pose puts every sensor inside its field map: nothing to search")
        x0, x1 = min(b[0] for b in boxes), max(b[1] for b in boxes)
        y0, y1 = min(b[2] for b in boxes), max(b[3] for b in boxes)
        step = model.layout.pitch_mm / grid_per_pitch
        gx = x0 + step * (0.5 + np.arange(max(1, int((x1 - x0) / step))))
        gy = y0 + step * (0.5 + np.arange(max(1, int((y1 - y0) / step))))
        poses = np.stack(np.meshgrid(ths, gx, gy, indexing="ij"), axis=-1)[..., [1, 2, 0]]
        flat = np.ascontiguousarray(poses.reshape(-1, 3))
        h, _ = model.predict(flat[:, 0], flat[:, 1], flat[:, 2])
        inside = in_maps(model, flat)
        shape = poses.shape[:3]
        box0 = mapped_box(model, float(theta_rad)) or (x0, x1, y0, y1)
        return cls(
            model,
            dof,
            float(theta_rad),
            float(theta_range_rad) if dof == 3 else 0.0,
            step,
            poses,
            inside.reshape(shape),
            h.reshape((*shape, -1)),
            box0,
        )

    @property
    def count(self):
        return int(self.inside.sum())


@dataclass
class AbsoluteFix:
    """One sample's global fix: the best pose and chi-square, the runner-up (the best fix
    farther than pitch/20) and the margin between them in sigma."""

    pose: np.ndarray
    chi2: float
    channels: int
    runner_up: np.ndarray | None
    runner_up_chi2: float
    candidates: int
    starts: int

    @property
    def margin_sigma(self):
        if self.runner_up is None or not np.isfinite(self.runner_up_chi2):
            return math.inf
        return math.sqrt(max(self.runner_up_chi2 - self.chi2, 0.0))

    @property
    def found(self):
        return np.isfinite(self.chi2)

    def to_dict(self):
        def pose(p):
            return None if p is None else {"x_mm": float(p[0]), "y_mm": float(p[1]), "theta_rad": float(p[2])}

        m = self.margin_sigma
        return {
            "pose": pose(self.pose),
            "chi2": float(self.chi2),
            "channels": self.channels,
            "runner_up": pose(self.runner_up),
            "runner_up_chi2": float(self.runner_up_chi2) if np.isfinite(self.runner_up_chi2) else None,
            "margin_sigma": float(m) if np.isfinite(m) else None,
            "candidates": self.candidates,
            "starts_refined": self.starts,
        }


def _local_minima(cost):
    """Mask of the finite local minima of a (T, X, Y) grid (edges and outside cells: inf)."""
    p = np.pad(cost, 1, mode="constant", constant_values=np.inf)
    c = p[1:-1, 1:-1, 1:-1]
    ok = np.isfinite(c)
    for axis in range(3):
        for d in (-1, 1):
            sl = [slice(1, -1)] * 3
            sl[axis] = slice(1 + d, p.shape[axis] - 1 + d)
            ok &= c <= p[tuple(sl)]
    return ok


def search(cands, v, inv_var, use=None, max_starts=MAX_STARTS, exclude=None):
    """The global fix of readings ``v`` (C,) V with weights ``inv_var`` (C,) over ``cands``.

    ``use`` (C,) bool: the channels to fit (default: the finite ones).  ``exclude`` (3,): a
    pose whose basin (within pitch/20) yields no fix (the noise-free look-alike search).
    Returns an :class:`AbsoluteFix`.
    """
    v = np.ascontiguousarray(v, dtype=np.float64)
    inv_var = np.ascontiguousarray(inv_var, dtype=np.float64)
    use = np.isfinite(v) if use is None else np.asarray(use, bool) & np.isfinite(v)
    w = np.where(use, inv_var, 0.0)
    r = np.where(use, v, 0.0) - cands.readings
    cost = np.einsum("...c,c->...", r * r, w)
    cost = np.where(cands.inside, cost, np.inf)
    mins = np.flatnonzero(_local_minima(cost))
    order = mins[np.argsort(cost.reshape(-1)[mins], kind="stable")][:max_starts]
    starts = np.ascontiguousarray(cands.poses.reshape(-1, 3)[order])
    poses = np.empty_like(starts)
    costs = np.empty(len(starts))
    pitch = cands.model.layout.pitch_mm
    _refine(v, inv_var, use, starts, cands.dof, cands.model.arrays(), poses, costs)
    # fixes that leave the maps (or the theta range searched) are not fixes of this search
    ok = np.isfinite(costs) & in_maps(cands.model, poses)
    if cands.dof == 3:
        ok &= np.abs(poses[:, 2]) <= cands.theta_range_rad + 1e-9
    costs = np.where(ok, costs, np.inf)
    if exclude is not None:
        costs = np.where(_separation(poses, np.asarray(exclude, float)) > pitch / 20, costs, np.inf)
    k = np.argsort(costs, kind="stable")
    poses, costs = poses[k], costs[k]
    n_use = int(use.sum())
    if not len(costs) or not np.isfinite(costs[0]):
        return AbsoluteFix(np.full(3, np.nan), math.inf, n_use, None, math.inf, cands.count, len(starts))
    far = np.flatnonzero((_separation(poses, poses[0]) > pitch / 20) & np.isfinite(costs))
    ru = poses[far[0]] if far.size else None
    ru_c = float(costs[far[0]]) if far.size else math.inf
    return AbsoluteFix(poses[0].copy(), float(costs[0]), n_use, ru, ru_c, cands.count, len(starts))


def robust_search(cands, v, inv_var, gate, min_channels):
    """:func:`search`; where the best fix is worse than ``gate`` (chi-square a degree of
    freedom), the search again with each channel left out in turn (a channel the maps miss
    there).  The best of all those fits wins, and its runner-up is the best fit of another pose
    with any one channel out: a pose that fits as well with another channel out is as likely.
    A channel that misfits that fix by more than :data:`LOO_MAX_Z` sigma is not left out (its
    sensor reads magnets the maps never saw, or a spike): the fix stands as it was, to be
    refused.  Returns (fix, index of the channel left out or None)."""
    use = np.isfinite(v)
    fix = search(cands, v, inv_var, use)
    dof = cands.dof
    if not fix.found or fix.chi2 / max(fix.channels - dof, 1) <= gate:
        return fix, None
    if use.sum() - 1 < max(min_channels, dof + 2):
        return fix, None
    fits = []  # (chi2, pose, channel left out, search)
    for c in np.flatnonzero(use):
        u = use.copy()
        u[c] = False
        f = search(cands, v, inv_var, u)
        if f.found:
            fits.append((f.chi2, f.pose, int(c), f))
            if f.runner_up is not None:
                fits.append((f.runner_up_chi2, f.runner_up, int(c), None))
    if not fits:
        return fix, None
    best = min(fits, key=lambda e: e[0])
    pitch = cands.model.layout.pitch_mm
    others = [e for e in fits if _separation(e[1][None, :], best[1])[0] > pitch / 20]
    ru = min(others, key=lambda e: e[0]) if others else None
    f = best[3]
    h, _ = cands.model.predict(f.pose[0], f.pose[1], f.pose[2])
    if abs(v[best[2]] - h[0, best[2]]) * math.sqrt(inv_var[best[2]]) > LOO_MAX_Z:
        return fix, None
    out = AbsoluteFix(
        f.pose,
        f.chi2,
        f.channels,
        None if ru is None else ru[1],
        math.inf if ru is None else ru[0],
        f.candidates,
        f.starts,
    )
    return out, best[2]


def _separation(poses, p):
    return np.maximum(
        np.hypot(poses[:, 0] - p[0], poses[:, 1] - p[1]), THETA_LEVER_MM * np.abs(poses[:, 2] - p[2])
    )


def _phi(z):
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def uniqueness(
    model,
    dof=2,
    theta_rad=0.0,
    theta_range_rad=THETA_RANGE_RAD,
    per_pitch=6,
    noise_v=None,
    min_sigma=MIN_MARGIN_SIGMA,
):
    """How unique each pose of the mapped area is: its margin to its nearest look-alike.

    Over a grid of ``per_pitch`` poses a pitch across the area where every sensor lies in
    its map (at ``theta_rad``), the model's own (noise-free) readings are searched for as
    :func:`search` does for a sample, the pose's own basin (pitch/20) left out: the best
    other fix's chi-square is the squared distance of its readings, in sigma (the model's
    noise, or ``noise_v``).  Returns a dict (JSON-ready) with the margins' minimum, 1st
    percentile and median, the share of poses under ``min_sigma``, the least unique pose
    and its look-alike, and ``first_sample_right``: the mean over the poses of
    ``Phi(margin / 2)``, the share of first samples ``estimate --absolute`` would place in
    the right cell at that noise; and ``margins`` (N,) with ``poses`` (N, 3) as arrays.
    """
    if model.residual_map is None:
        return None
    box = mapped_box(model, theta_rad)
    if box is None:
        return None
    noise = np.asarray(model.noise_v if noise_v is None else noise_v, float)
    noise = np.broadcast_to(noise, np.shape(model.noise_v))
    inv_var = 1.0 / noise**2
    cands = Candidates.build(model, dof, theta_rad, theta_range_rad)
    step = model.layout.pitch_mm / per_pitch
    gx = np.arange(box[0] + step / 2, box[1], step)
    gy = np.arange(box[2] + step / 2, box[3], step)
    poses = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    poses = np.column_stack([poses, np.full(len(poses), theta_rad)])
    if not len(poses):
        return None
    h, _ = model.predict(poses[:, 0], poses[:, 1], poses[:, 2])
    margins = np.empty(len(poses))
    partner = np.full((len(poses), 3), np.nan)
    for i in range(len(poses)):
        fix = search(cands, h[i], inv_var, exclude=poses[i])
        margins[i] = math.sqrt(fix.chi2) if fix.found else math.inf
        if fix.found:
            partner[i] = fix.pose
    fin = np.isfinite(margins)
    i = int(np.argmin(np.where(fin, margins, np.inf))) if fin.any() else None

    def pd(p):
        return {"x_mm": float(p[0]), "y_mm": float(p[1]), "theta_rad": float(p[2])}

    def stat(f):
        return float(f(margins[fin])) if fin.any() else None

    return {
        "dof": dof,
        "area_mm": {"x": [box[0], box[1]], "y": [box[2], box[3]]},
        "poses_checked": int(len(poses)),
        "per_pitch": per_pitch,
        "noise_mean_v": float(np.mean(noise)),
        "margin_sigma": {
            "min": stat(np.min),
            "p1": stat(lambda a: np.percentile(a, 1)),
            "median": stat(np.median),
        },
        "threshold_sigma": float(min_sigma),
        "below_threshold": int(np.sum(margins < min_sigma)),
        "first_sample_right": float(np.mean([_phi(m / 2) if np.isfinite(m) else 1.0 for m in margins]))
        if len(margins)
        else None,
        "least_unique": None
        if i is None
        else {
            "pose": pd(poses[i]),
            "look_alike": pd(partner[i]),
            "margin_sigma": float(margins[i]),
            "separation_mm": float(np.hypot(*(partner[i, :2] - poses[i, :2]))),
        },
        "margins": margins,
        "poses": poses,
    }


def describe_uniqueness(u):
    """One line on a :func:`uniqueness` result."""
    if u is None:
        return None
    ms = u["margin_sigma"]
    a = u["area_mm"]
    lu = u["least_unique"]
    if ms["min"] is None:
        return (
            f"uniqueness (estimate --absolute): {u['poses_checked']} poses, no look-alike of any "
            "inside the maps"
        )
    line = (
        f"uniqueness (estimate --absolute): {u['poses_checked']} poses over x "
        f"{a['x'][0]:.1f}..{a['x'][1]:.1f}, "
        f"y {a['y'][0]:.1f}..{a['y'][1]:.1f} mm, margin to the nearest look-alike {ms['min']:.3g} sigma at "
        f"least, {ms['median']:.3g} median (noise {1e3 * u['noise_mean_v']:.3g} mV); "
        f"{u['below_threshold']} under {u['threshold_sigma']:g} sigma; first samples in the right cell "
        f"~{100 * u['first_sample_right']:.2f} %"
    )
    if lu is not None:
        p, q = lu["pose"], lu["look_alike"]
        line += (
            f"; least unique ({p['x_mm']:.1f}, {p['y_mm']:.1f}) mm, like ({q['x_mm']:.1f}, "
            f"{q['y_mm']:.1f}) mm {lu['separation_mm']:.3g} mm away"
        )
    return line


def uniqueness_json(u):
    """A :func:`uniqueness` result without its arrays."""
    return None if u is None else {k: v for k, v in u.items() if k not in ("margins", "poses")}


def acquire(cands, v, inv_var, min_channels=3, min_margin=MIN_MARGIN_SIGMA):
    """The absolute decision on one sample: (fix, channel left out or None, why refused or None).

    :func:`robust_search`, then refused where the fix is worse than :data:`FIT_GATE` (with
    any one channel left out too) or its margin to the runner-up under ``min_margin`` sigma.
    """
    fix, left_out = robust_search(cands, v, inv_var, FIT_GATE, min_channels)
    if not fix.found:
        return fix, left_out, "no fix stays inside the field maps"
    red = fix.chi2 / max(fix.channels - cands.dof, 1)
    if red > FIT_GATE:
        return (
            fix,
            left_out,
            (
                f"it fits no pose inside the field maps (best {_where(fix.pose, cands.dof)}, chi-square "
                f"{red:.3g} a degree of freedom, over {FIT_GATE:g}, with any one channel left out too): "
                "does the run start outside the mapped area, or on another array or gap?"
            ),
        )
    if fix.margin_sigma < min_margin:
        ru = fix.runner_up
        return (
            fix,
            left_out,
            (
                f"it fits {_where(fix.pose, cands.dof)} and ({ru[0]:.2f}, {ru[1]:.2f}) mm alike (margin "
                f"{fix.margin_sigma:.2f} sigma, under {min_margin:g}): the maps do not tell these poses apart"
            ),
        )
    return fix, left_out, None


def _where(p, dof):
    return f"({p[0]:.3f}, {p[1]:.3f}) mm" + (f", theta {math.degrees(p[2]):.3f} deg" if dof == 3 else "")


def start_from_first_sample(batches, model, settings, st, inv_var):
    """``estimate --absolute``: the first sample's global fix over the mapped area becomes
    the start hint (``st`` set in place).  ``batches``: the run's iterator of Log batches.

    Returns (batches again, the first batch put back; a JSON-ready dict of the fix; a note
    for the summary).  Raises InputError where the model has no maps, no sample has enough
    channels, or :func:`acquire` refuses the first sample (a poor fit, or a margin under
    ``settings.absolute_margin`` sigma).
    """
    import itertools

    dof = settings.dof
    cands = Candidates.build(model, dof, settings.theta_rad, settings.theta_range_rad, settings.acq_grid)
    min_ch = int(st[C.S_MIN_CHANNELS])
    first = []
    row = None
    t_row = None
    for lg in batches:
        first.append(lg)
        v = np.asarray(lg.readings_v, float)
        ok = np.flatnonzero(np.isfinite(v).sum(axis=1) >= min_ch)
        if ok.size:
            row = v[ok[0]]
            t_row = float(lg.t_s[ok[0]])
            break
    rest = itertools.chain(first, batches)
    if row is None:
        raise InputError(f"--absolute: no sample has {min_ch} usable channels to acquire from")
    fix, left_out, refused = acquire(cands, row, inv_var, min_ch, settings.absolute_margin)
    if refused:
        hint = "" if "outside" in refused else "; give --start-x-mm/--start-y-mm instead"
        raise InputError(f"--absolute: the first sample (t = {t_row:.6g} s): {refused}{hint}")
    p = fix.pose
    st[C.S_START_X] = p[0]
    st[C.S_START_Y] = p[1]
    m = fix.margin_sigma
    ru = fix.runner_up
    out = "" if left_out is None else f" ({model.channels[left_out]} left out: the maps miss it there)"
    note = (
        f"absolute: first sample (t = {t_row:.6g} s) at {_where(p, dof)}, chi-square {fix.chi2:.3g} "
        f"over {fix.channels} channels{out}; "
        + (
            f"runner-up ({ru[0]:.2f}, {ru[1]:.2f}) mm, margin {m:.3g} sigma"
            if ru is not None
            else "no other fix"
        )
        + f" ({fix.candidates} candidates over the mapped area, {fix.starts} refined)"
    )
    info = {
        "t_s": t_row,
        **fix.to_dict(),
        "left_out": None if left_out is None else model.channels[left_out],
        "area_mm": _area(cands),
        "min_margin_sigma": settings.absolute_margin,
        "note": note,
    }
    return rest, info, note


def _area(cands):
    b = cands.box
    return {"x": [b[0], b[1]], "y": [b[2], b[3]]}


def report_to_calibration(res, per_pitch=4):
    """``calibrate --kind field``: how unique each pose of the new maps is, into the model JSON
    (``residual_map.info["uniqueness"]``, the file written again) and as a line for stderr.
    ``res``: the :class:`magpipe.fieldmap.FieldCalResult`.  Returns the line, or None."""
    u = uniqueness(res.model, per_pitch=per_pitch)
    if u is None:
        return None
    res.model.residual_map.info["uniqueness"] = uniqueness_json(u)
    res.info["uniqueness"] = uniqueness_json(u)
    if res.output is not None:
        res.model.save(res.output)
    return describe_uniqueness(u)
