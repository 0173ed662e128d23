"""calibrate: 2D error tables (build, apply), and the entry point of field-map calibration.

A calibration table (``magpipe.caltable/1``, Parquet) holds the position error
(reference - estimate) of a run on a regular grid of the *estimated* position
(Kawato & Kim sec. 7.1): x and y, and theta for 3-DOF runs.  Each cell keeps its
mean error, sample count and spread (std); cells with fewer than ``min_count``
valid samples are empty.  ``periodic`` folds the positions into one pitch from
the layout's mechanical zero, for arrays whose error repeats.

Fill rule for empty cells (``fill``):
    ``none`` (default): the cell stays NaN, so it lies outside the table;
    ``nearest``: the value of the nearest non-empty cell (grid distance; wrapping
    round the pitch when periodic), with ``filled = true`` in its row.

Applying (:meth:`CalTable.apply_columns`, :func:`apply_cal`, ``estimate --caltable``)
adds the bilinear interpolation of the cell means (``RegularGridInterpolator``
over the cell centres; constant over the outer half of the border cells) at the
estimated position, folded when periodic.  A sample whose interpolation touches an
empty cell gets no correction, ``valid = false`` and the flag :data:`F_OUTSIDE_TABLE`.
A sample beyond the table's outer edges follows the outside policy:
    ``invalid`` (default): no correction, ``valid = false``, flag set;
    ``clamp``: corrected with the value at the nearest point of the table, flag set,
    ``valid`` kept.
Nothing is ever extrapolated silently.  A table refuses a run of another model
(fingerprint) or layout unless forced.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from .errors import FormatError, InputError, ModelError
from .flags import F_OUTSIDE_TABLE
from .io.log import LOG_FORMAT, Log
from .layout import Layout

__all__ = [
    "CalTable",
    "CalResult",
    "ApplyResult",
    "build_lut",
    "calibrate",
    "apply_cal",
    "load_caltable",
    "CAL_FORMAT",
    "F_OUTSIDE_TABLE",
    "KINDS",
    "FILL_RULES",
    "OUTSIDE_POLICIES",
]

CAL_FORMAT = "magpipe.caltable/1"
KINDS = ("lut", "field")
FILL_RULES = ("none", "nearest")
OUTSIDE_POLICIES = ("invalid", "clamp")
DEFAULT_MIN_COUNT = 5
MAX_CELLS = 16_000_000
_BATCH = 500_000
_QTY = ("x", "y", "theta")
_UNIT = {
    "x": ("err_x_um", "std_x_um", 1e3),
    "y": ("err_y_um", "std_y_um", 1e3),
    "theta": ("err_theta_urad", "std_theta_urad", 1e6),
}


def _layout_key(doc):
    """What must agree between a table's layout and a run's: pitch, zero, sensors."""
    zero = doc.get("zero", {})
    return (
        round(float(doc["pitch_mm"]), 9),
        round(float(zero.get("x_mm", 0.0)), 9),
        round(float(zero.get("y_mm", 0.0)), 9),
        tuple(
            (s["id"], round(float(s["x_mm"]), 6), round(float(s["y_mm"]), 6), tuple(s["axes"]))
            for s in doc["sensors"]
        ),
    )


@dataclass
class CalTable:
    """A 2D calibration table in memory.

    Attributes
    ----------
    origin_mm : ndarray (2,), world position of the grid's corner (periodic: the zero)
    step_mm : ndarray (2,), cell size in x and y, mm
    periodic : bool, positions folded into one pitch
    pitch_mm : float
    err : dict quantity (``x``, ``y``, ``theta``) -> (nx, ny) mean error, mm (theta: rad);
        NaN in empty cells
    std : dict quantity -> (nx, ny) spread (sample std) of the error in each cell
    count : ndarray (nx, ny) int, valid samples per cell
    filled : ndarray (nx, ny) bool, cells whose value was filled from a neighbour
    meta : dict, the metadata document (``magpipe.caltable/1``)
    outside : ``invalid`` or ``clamp``, the policy beyond the table's edges
    force : bool, apply even to a run of another model or layout
    """

    origin_mm: np.ndarray
    step_mm: np.ndarray
    periodic: bool
    pitch_mm: float
    err: dict
    std: dict
    count: np.ndarray
    filled: np.ndarray
    meta: dict = field(default_factory=dict)
    outside: str = "invalid"
    force: bool = False

    def __post_init__(self):
        if self.outside not in OUTSIDE_POLICIES:
            raise InputError(
                f"outside policy must be one of {', '.join(OUTSIDE_POLICIES)}; got {self.outside!r}"
            )

    @property
    def shape(self):
        return tuple(self.count.shape)

    @property
    def quantities(self):
        return tuple(q for q in _QTY if q in self.err)

    @property
    def zero_mm(self):
        lay = self.meta.get("built_from", {}).get("layout", {})
        z = lay.get("zero", {})
        return float(z.get("x_mm", 0.0)), float(z.get("y_mm", 0.0))

    # -- evaluation -------------------------------------------------------------
    @functools.cached_property
    def _interp(self):
        from scipy.interpolate import RegularGridInterpolator

        vals = np.stack([self.err[q] for q in self.quantities], axis=-1)  # (nx, ny, k)
        axes = []
        for d in range(2):
            n, h = self.shape[d], float(self.step_mm[d])
            centres = (np.arange(n) + 0.5) * h
            if self.periodic:
                axes.append(np.concatenate([[-0.5 * h], centres, [(n + 0.5) * h]]))
            else:
                axes.append(np.concatenate([[0.0], centres, [n * h]]))
        mode = "wrap" if self.periodic else "edge"
        vals = np.pad(vals, ((1, 1), (1, 1), (0, 0)), mode=mode)
        return RegularGridInterpolator(
            tuple(axes), vals, method="linear", bounds_error=False, fill_value=np.nan
        )

    def correction(self, x_mm, y_mm):
        """Return (corr (N, k) in mm / rad per :attr:`quantities`, inside (N,) bool).

        ``inside`` is False beyond the table's outer edges (never when periodic); the
        correction there is the clamped one.  NaN where the interpolation touches an
        empty cell or the position is not finite.
        """
        x = np.asarray(x_mm, float)
        y = np.asarray(y_mm, float)
        u = x - self.origin_mm[0]
        v = y - self.origin_mm[1]
        ext = np.asarray(self.shape) * self.step_mm
        with np.errstate(invalid="ignore"):
            if self.periodic:
                u, v = np.mod(u, ext[0]), np.mod(v, ext[1])
                inside = np.isfinite(u) & np.isfinite(v)
            else:
                inside = (u >= 0) & (u <= ext[0]) & (v >= 0) & (v <= ext[1])
                u, v = np.clip(u, 0.0, ext[0]), np.clip(v, 0.0, ext[1])
        pts = np.stack([u, v], axis=-1)
        fin = np.all(np.isfinite(pts), axis=-1)
        corr = np.full((len(x), len(self.quantities)), np.nan)
        if fin.any():
            corr[fin] = self._interp(pts[fin])
        return corr, inside

    def apply_columns(self, cols):
        """Return a copy of trajectory columns (dict of (N,) arrays) with the table applied.

        Corrects ``x_mm``, ``y_mm`` (and ``theta_rad`` when the table has theta), recomputes
        ``periods_x``/``periods_y``, and sets ``valid`` and ``flags`` by the outside policy.
        """
        return self._apply(cols)[0]

    def _apply(self, cols):
        """apply_columns, and the mask (N,) of the samples corrected."""
        out = dict(cols)
        x = np.asarray(cols["x_mm"], float)
        y = np.asarray(cols["y_mm"], float)
        n = len(x)
        corr, inside = self.correction(x, y)
        fin = np.isfinite(x) & np.isfinite(y)
        has = np.all(np.isfinite(corr), axis=1)
        off = fin & ~inside
        apply = fin & has & (inside | (self.outside == "clamp"))
        bad = fin & ~apply  # no correction: empty cell, or beyond the edges under `invalid`
        qi = {q: i for i, q in enumerate(self.quantities)}
        out["x_mm"] = np.where(apply, x + np.where(apply, corr[:, qi["x"]], 0.0), x)
        out["y_mm"] = np.where(apply, y + np.where(apply, corr[:, qi["y"]], 0.0), y)
        if "theta" in qi and "theta_rad" in cols:
            th = np.asarray(cols["theta_rad"], float)
            out["theta_rad"] = np.where(apply, th + np.where(apply, corr[:, qi["theta"]], 0.0), th)
        flags = np.asarray(cols.get("flags", np.zeros(n, np.int64))).astype(np.int64)
        out["flags"] = flags | np.where(off | bad, F_OUTSIDE_TABLE, 0)
        valid = np.asarray(cols.get("valid", np.ones(n, bool)), bool)
        out["valid"] = valid & ~bad
        zx, zy = self.zero_mm
        for col, val, z in (("periods_x", out["x_mm"], zx), ("periods_y", out["y_mm"], zy)):
            if col in cols:
                with np.errstate(invalid="ignore"):
                    p = np.floor((val - z) / self.pitch_mm)
                out[col] = np.where(apply, np.where(np.isfinite(p), p, 0), cols[col]).astype(np.int64)
        return out, apply

    def apply(self, trajectory, path="<caltable>"):
        """Return a new in-memory Trajectory with the table applied (checks as apply_cal)."""
        from .io.trajectory import Trajectory

        self.check_trajectory(trajectory.meta, "<trajectory>", path)
        cols = self.apply_columns(trajectory.columns)
        return Trajectory(cols, {**trajectory.meta, "caltable": self.describe(path)})

    # -- compatibility ----------------------------------------------------------
    def _check(self, fingerprint, layout_doc, path, run):
        if self.force:
            return
        bf = self.meta.get("built_from", {})
        lay = bf.get("layout")
        if lay is not None and layout_doc is not None and _layout_key(lay) != _layout_key(layout_doc):
            raise ModelError(
                f"the table was built for layout {lay.get('name')} (pitch {lay['pitch_mm']} mm, "
                f"sensors {', '.join(s['id'] for s in lay['sensors'])}); {run} has layout "
                f"{layout_doc.get('name')} (pitch {layout_doc['pitch_mm']} mm, sensors "
                f"{', '.join(s['id'] for s in layout_doc['sensors'])} or placed elsewhere); "
                "build a table for this layout, or pass --force",
                path=path,
            )
        fp = bf.get("model_fingerprint")
        if fp is not None and fingerprint is None:
            raise ModelError(
                f"{run} does not record the model it was estimated with, so the "
                "table cannot tell it fits; pass --force to apply it anyway",
                path=path,
            )
        if fp is not None and fingerprint != fp:
            raise ModelError(
                f"the table was built for model {fp} ({bf.get('model_path') or 'unknown path'}); "
                f"{run} uses model {fingerprint}: build a table for this model, or pass --force",
                path=path,
            )

    def check_compatible(self, model, path="<caltable>"):
        """Raise ModelError when the table was built for another model or layout (unless forced)."""
        from .field.model import model_fingerprint

        self._check(model_fingerprint(model), model.layout.to_dict(), path, "the model")

    def check_trajectory(self, meta, traj_path, path="<caltable>"):
        """Raise ModelError when a trajectory's metadata does not match the table (unless forced)."""
        fp = meta.get("model", {}).get("fingerprint")
        self._check(fp, meta.get("layout"), path, f"trajectory {traj_path}")
        if self.force:
            return
        if meta.get("caltable"):
            prev = meta["caltable"].get("path", "a calibration table")
            raise ModelError(
                f"trajectory {traj_path} is already corrected by {prev}; apply a "
                "table to an uncorrected estimate, or pass --force",
                path=path,
            )
        dof = meta.get("settings", {}).get("dof")
        built = self.meta.get("built_from", {}).get("dof")
        if dof is not None and built is not None and int(dof) != int(built):
            raise ModelError(
                f"the table was built from a {built}-DOF estimate; trajectory "
                f"{traj_path} is {dof}-DOF: its errors differ; pass --force to "
                "apply it anyway",
                path=path,
            )

    def describe(self, path=None):
        """The table's summary for a trajectory's metadata."""
        m = self.meta
        bf = m.get("built_from", {})
        return {
            "path": None if path is None else str(path),
            "format": CAL_FORMAT,
            "kind": "lut",
            "grid": m.get("grid"),
            "quantities": list(self.quantities),
            "fill": m.get("fill"),
            "outside": self.outside,
            "forced": self.force,
            "built_from": {
                k: bf.get(k)
                for k in ("trajectory", "reference", "model_fingerprint", "model_path", "solver", "dof")
            },
        }

    # -- I/O ---------------------------------------------------------------------
    def columns(self):
        """The table's Parquet columns (one row per cell, ix-major)."""
        nx, ny = self.shape
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        cols = {
            "ix": ix.ravel(),
            "iy": iy.ravel(),
            "x_mm": self.origin_mm[0] + (ix.ravel() + 0.5) * self.step_mm[0],
            "y_mm": self.origin_mm[1] + (iy.ravel() + 0.5) * self.step_mm[1],
        }
        for q in self.quantities:
            cols[_UNIT[q][0]] = self.err[q].ravel() * _UNIT[q][2]
        cols["count"] = self.count.ravel().astype(np.int64)
        for q in self.quantities:
            cols[_UNIT[q][1]] = self.std[q].ravel() * _UNIT[q][2]
        cols["filled"] = self.filled.ravel().astype(bool)
        return cols

    def save(self, path):
        """Write the table to Parquet atomically."""
        from .io.table import write_table
        from .schema import validate

        validate(self.meta, "caltable", path)
        write_table(path, self.columns(), self.meta)


def load_caltable(path, outside=None, force=False):
    """Read a calibration table file; return a :class:`CalTable`.

    ``outside`` overrides the table's stored policy (``invalid`` or ``clamp``); ``force``
    lets it apply to a run of another model or layout.
    """
    from .io.table import open_table, read_columns
    from .schema import validate

    pf, meta = open_table(path, CAL_FORMAT)
    validate(meta, "caltable", path)
    grid = meta["grid"]
    nx, ny = (int(v) for v in grid["shape"])
    qs = [q for q in _QTY if q in meta["quantities"]]
    names = ["ix", "iy", "count", "filled"] + [c for q in qs for c in _UNIT[q][:2]]
    cols, _ = read_columns(path, names, CAL_FORMAT)
    if len(cols["ix"]) != nx * ny:
        raise FormatError(
            f"expected {nx} x {ny} = {nx * ny} cells (grid.shape); got {len(cols['ix'])} rows", path=path
        )
    ix, iy = cols["ix"].astype(np.int64), cols["iy"].astype(np.int64)
    if (
        ix.min() < 0
        or iy.min() < 0
        or ix.max() >= nx
        or iy.max() >= ny
        or len(np.unique(ix * ny + iy)) != nx * ny
    ):
        raise FormatError("ix, iy must name each cell of the grid once", path=path, column="ix")

    def grid_of(values, dtype=float):
        g = np.empty((nx, ny), dtype=dtype)
        g[ix, iy] = values
        return g

    err = {q: grid_of(cols[_UNIT[q][0]]) / _UNIT[q][2] for q in qs}
    std = {q: grid_of(cols[_UNIT[q][1]]) / _UNIT[q][2] for q in qs}
    policy = meta.get("outside", "invalid") if outside is None else outside
    return CalTable(
        origin_mm=np.asarray(grid["origin_mm"], float),
        step_mm=np.asarray(grid["step_mm"], float),
        periodic=bool(grid["periodic"]),
        pitch_mm=float(grid["pitch_mm"]),
        err=err,
        std=std,
        count=grid_of(cols["count"], np.int64),
        filled=grid_of(cols["filled"].astype(bool), bool),
        meta=meta,
        outside=policy,
        force=bool(force),
    )


# -- building ------------------------------------------------------------------------


def _traj_source(trajectory):
    """(meta, batches factory, label) of a trajectory path or in-memory Trajectory."""
    from .io.trajectory import TRAJ_FORMAT, Trajectory

    if isinstance(trajectory, Trajectory):
        meta = trajectory.meta

        def batches(names):
            n = len(trajectory)
            for i in range(0, n, _BATCH):
                yield {k: np.asarray(trajectory.columns[k])[i : i + _BATCH] for k in names}

        return meta, batches, "<trajectory>", set(trajectory.columns)
    from .io.table import iter_batches, open_table

    pf, meta = open_table(trajectory, TRAJ_FORMAT)

    def batches(names):
        yield from iter_batches(pf, names, trajectory, _BATCH)

    return meta, batches, str(trajectory), set(pf.schema_arrow.names)


def _ref_source(reference):
    """(layout dict, batches factory, label, columns) of a reference log path or Log."""
    if isinstance(reference, Log):
        ref = {"t_s": reference.t_s, **reference.reference}

        def batches(names):
            for i in range(0, len(reference), _BATCH):
                yield {k: np.asarray(ref[k])[i : i + _BATCH] for k in names}

        return reference.layout.to_dict(), batches, "<log>", set(ref)
    from .io.table import iter_batches, open_table

    pf, meta = open_table(reference, LOG_FORMAT)
    if "layout" not in meta:
        raise FormatError("log metadata has no layout", path=reference)

    def batches(names):
        yield from iter_batches(pf, names, reference, _BATCH)

    return meta["layout"], batches, str(reference), set(pf.schema_arrow.names)


def _joined(traj_batches, ref_batches, traj_label, ref_label):
    """Yield (trajectory batch, reference rows at the same t_s) in step (both sorted by time)."""
    ref_iter = iter(ref_batches)
    buf = None
    exhausted = False
    row0 = 0
    last_t = -np.inf
    for tb in traj_batches:
        t = np.asarray(tb["t_s"], float)
        if not len(t):
            continue
        d = np.diff(np.concatenate([[last_t], t]))
        if np.any(~(d > 0)):
            i = int(np.flatnonzero(~(d > 0))[0])
            raise InputError(
                f"t_s must increase; got {float(t[i])!r} after {float(last_t if i == 0 else t[i - 1])!r}",
                path=traj_label,
                row=row0 + i + 1,
                column="t_s",
            )
        last_t = t[-1]
        tol = 1e-9 + 1e-12 * np.abs(t)
        while not exhausted and (buf is None or buf["t_s"][-1] < t[-1] - tol[-1]):
            nb = next(ref_iter, None)
            if nb is None:
                exhausted = True
                break
            buf = nb if buf is None else {k: np.concatenate([buf[k], nb[k]]) for k in buf}
        rt = buf["t_s"] if buf is not None else np.empty(0)
        if len(rt):
            j = np.clip(np.searchsorted(rt, t), 0, len(rt) - 1)
            jm = np.maximum(j - 1, 0)
            pick = np.where(np.abs(rt[jm] - t) < np.abs(rt[j] - t), jm, j)
            ok = np.abs(rt[pick] - t) <= tol
        else:
            pick, ok = np.zeros(len(t), np.int64), np.zeros(len(t), bool)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"no reference sample at t_s = {float(t[i])!r} in {ref_label}; "
                "calibrate needs the log the trajectory was estimated from",
                path=traj_label,
                row=row0 + i + 1,
                column="t_s",
            )
        yield tb, {k: v[pick] for k, v in buf.items()}
        buf = {k: v[pick[-1] :] for k, v in buf.items()}
        row0 += len(t)


class _CellStats:
    """Count, mean and sum of squared deviations per cell, merged batch by batch (Chan et al.)."""

    def __init__(self, n_cells, k):
        self.n = np.zeros(n_cells)
        self.mean = np.zeros((n_cells, k))
        self.m2 = np.zeros((n_cells, k))

    def add(self, cell, values):
        nc = len(self.n)
        nb = np.bincount(cell, minlength=nc).astype(float)
        hit = nb > 0
        mb = np.zeros_like(self.mean)
        m2b = np.zeros_like(self.m2)
        for q in range(values.shape[1]):
            mb[:, q] = np.bincount(cell, values[:, q], minlength=nc)
            mb[hit, q] /= nb[hit]
            m2b[:, q] = np.bincount(cell, (values[:, q] - mb[cell, q]) ** 2, minlength=nc)
        tot = self.n + nb
        delta = mb - self.mean
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(tot > 0, nb / np.where(tot > 0, tot, 1), 0.0)
        self.mean += delta * w[:, None]
        self.m2 += m2b + delta**2 * (self.n * w)[:, None]
        self.n = tot


def _fill_nearest(values, empty, periodic):
    """Copy into empty cells the value of the nearest non-empty cell (grid distance)."""
    from scipy.spatial import cKDTree

    nx, ny = empty.shape
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pts = np.stack([ix.ravel(), iy.ravel()], axis=1).astype(float)
    full = ~empty.ravel()
    tree = cKDTree(pts[full], boxsize=(nx, ny) if periodic else None)
    _, j = tree.query(pts[~full])
    src = np.flatnonzero(full)[j]
    out = {}
    for q, v in values.items():
        flat = v.ravel().copy()
        flat[~full] = flat[src]
        out[q] = flat.reshape(nx, ny)
    return out


def build_lut(
    trajectory,
    reference,
    *,
    cell_mm=1.0,
    periodic=False,
    min_count=DEFAULT_MIN_COUNT,
    fill="none",
    outside="invalid",
):
    """Build a calibration table from a trajectory and its reference; return a :class:`CalTable`.

    Parameters
    ----------
    trajectory : path of a ``magpipe.trajectory/1`` file, or an in-memory Trajectory
    reference : path of the log the trajectory was estimated from, or a Log
    cell_mm : float, cell size, mm (periodic: adjusted so whole cells fill one pitch)
    periodic : bool, fold positions into one pitch from the layout's zero
    min_count : int, fewest valid samples for a cell not to be empty
    fill : ``none`` or ``nearest``, the rule for empty cells (see the module docstring)
    outside : ``invalid`` or ``clamp``, the policy stored in the table for applying it
    """
    cell = float(cell_mm)
    if not np.isfinite(cell) or cell <= 0:
        raise InputError(f"cell size must be a positive number of mm; got {cell_mm}")
    if int(min_count) < 1:
        raise InputError(f"min count must be at least 1; got {min_count}")
    if fill not in FILL_RULES:
        raise InputError(f"fill must be one of {', '.join(FILL_RULES)}; got {fill!r}")
    if outside not in OUTSIDE_POLICIES:
        raise InputError(f"outside policy must be one of {', '.join(OUTSIDE_POLICIES)}; got {outside!r}")
    meta, traj_batches, traj_label, traj_cols = _traj_source(trajectory)
    if "layout" not in meta or "model" not in meta:
        raise FormatError(
            "trajectory metadata has no layout or model (not written by magpipe estimate?)", path=traj_label
        )
    lay = Layout.from_dict(meta["layout"], path=f"{traj_label} (layout in metadata)")
    ref_layout, ref_batches, ref_label, ref_cols = _ref_source(reference)
    for c in ("x_mm", "y_mm"):
        if c not in ref_cols:
            raise InputError(
                f"the reference log has no column {c}: calibration needs "
                "reference positions (interferometer, encoder or simulator truth)",
                path=ref_label,
                column=c,
            )
    if _layout_key(ref_layout) != _layout_key(meta["layout"]):
        raise InputError(
            f"the log's layout ({ref_layout.get('name')}) is not the one the "
            f"trajectory was estimated with ({meta['layout'].get('name')})",
            path=ref_label,
        )
    dof = int(meta.get("settings", {}).get("dof", 2))
    qs = ["x", "y"] + (["theta"] if dof == 3 and "theta_rad" in ref_cols and "theta_rad" in traj_cols else [])
    est_names = ["t_s", "x_mm", "y_mm", "valid"] + (["theta_rad"] if "theta" in qs else [])
    ref_names = ["t_s", "x_mm", "y_mm"] + (["theta_rad"] if "theta" in qs else [])

    # the grid
    if periodic:
        n = max(1, int(round(lay.pitch_mm / cell)))
        step = np.array([lay.pitch_mm / n] * 2)
        origin = np.array([lay.zero_x_mm, lay.zero_y_mm])
        shape = (n, n)
    else:
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for b in traj_batches(["x_mm", "y_mm", "valid"]):
            ok = np.asarray(b["valid"], bool) & np.isfinite(b["x_mm"]) & np.isfinite(b["y_mm"])
            if ok.any():
                xy = np.stack([b["x_mm"][ok], b["y_mm"][ok]], axis=1)
                lo, hi = np.minimum(lo, xy.min(0)), np.maximum(hi, xy.max(0))
        if not np.all(np.isfinite(lo)):
            raise InputError("the trajectory has no valid sample to calibrate on", path=traj_label)
        step = np.array([cell, cell])
        i0 = np.floor(lo / cell)
        origin = i0 * cell
        shape = tuple(int(v) for v in (np.floor(hi / cell) - i0 + 1))
    if shape[0] * shape[1] > MAX_CELLS:
        raise InputError(
            f"a {cell:g} mm grid over the run makes {shape[0]} x {shape[1]} cells, "
            f"more than {MAX_CELLS:,}; choose a larger --cell-mm"
        )

    # the errors, cell by cell
    stats = _CellStats(shape[0] * shape[1], len(qs))
    n_used = 0
    ss = np.zeros(len(qs))
    for tb, rb in _joined(traj_batches(est_names), ref_batches(ref_names), traj_label, ref_label):
        e = np.stack(
            [rb["x_mm"] - tb["x_mm"], rb["y_mm"] - tb["y_mm"]]
            + ([np.angle(np.exp(1j * (rb["theta_rad"] - tb["theta_rad"])))] if "theta" in qs else []),
            axis=1,
        )
        ok = np.asarray(tb["valid"], bool) & np.all(np.isfinite(e), axis=1)
        u = np.asarray(tb["x_mm"], float)[ok] - origin[0]
        v = np.asarray(tb["y_mm"], float)[ok] - origin[1]
        if periodic:
            u, v = np.mod(u, lay.pitch_mm), np.mod(v, lay.pitch_mm)
        iu = np.clip(np.floor(u / step[0]).astype(np.int64), 0, shape[0] - 1)
        iv = np.clip(np.floor(v / step[1]).astype(np.int64), 0, shape[1] - 1)
        stats.add(iu * shape[1] + iv, e[ok])
        n_used += int(ok.sum())
        ss += (e[ok] ** 2).sum(0)
    if n_used == 0:
        raise InputError("no valid sample of the trajectory has a finite reference", path=traj_label)
    count = stats.n.reshape(shape).astype(np.int64)
    empty = count < int(min_count)
    if empty.all():
        raise InputError(
            f"no cell holds {min_count} valid samples ({n_used} samples over "
            f"{shape[0]} x {shape[1]} cells): lower --min-count or enlarge "
            "--cell-mm",
            path=traj_label,
        )
    err, std = {}, {}
    with np.errstate(invalid="ignore", divide="ignore"):
        for k, q in enumerate(qs):
            err[q] = np.where(empty, np.nan, stats.mean[:, k].reshape(shape))
            var = stats.m2[:, k].reshape(shape) / (count - 1)
            std[q] = np.where(empty | (count < 2), np.nan, np.sqrt(var))
    filled = np.zeros(shape, bool)
    if fill == "nearest" and empty.any():
        err = _fill_nearest(err, empty, periodic)
        filled = empty.copy()
    rms = np.sqrt(ss / n_used)
    full = ~empty
    scale = {q: _UNIT[q][2] for q in qs}
    table_meta = {
        "format": CAL_FORMAT,
        "kind": "lut",
        "grid": {
            "origin_mm": [float(v) for v in origin],
            "step_mm": [float(v) for v in step],
            "shape": [int(shape[0]), int(shape[1])],
            "periodic": bool(periodic),
            "pitch_mm": float(lay.pitch_mm),
            "cell_centre": "origin + (i + 0.5) * step",
            "index": "row ix * shape[1] + iy: ix along x, iy along y",
        },
        "quantities": qs,
        "error": "reference - estimate; apply as estimate + error",
        "min_count": int(min_count),
        "fill": fill,
        "outside": outside,
        "interpolation": "bilinear between cell centres (scipy RegularGridInterpolator), "
        "constant over the outer half of border cells; none where it touches "
        "an empty cell",
        "built_from": {
            "trajectory": traj_label,
            "reference": ref_label,
            "model_fingerprint": meta.get("model", {}).get("fingerprint"),
            "model_path": meta.get("model_path"),
            "solver": meta.get("solver"),
            "dof": dof,
            "layout": meta["layout"],
        },
        "stats": {
            "samples": int(n_used),
            "cells": int(shape[0] * shape[1]),
            "cells_empty": int(empty.sum()),
            "cells_filled": int(filled.sum()),
            "error_rms": {q: float(rms[k] * scale[q]) for k, q in enumerate(qs)},
            "table_rms": {
                q: float(
                    np.sqrt(np.average(stats.mean[:, k].reshape(shape)[full] ** 2, weights=count[full]))
                    * scale[q]
                )
                for k, q in enumerate(qs)
            },
            "spread_rms": {
                q: float(np.sqrt(stats.m2[:, k].reshape(shape)[full].sum() / count[full].sum()) * scale[q])
                for k, q in enumerate(qs)
            },
            "units": "um for x and y, urad for theta",
        },
    }
    return CalTable(
        origin_mm=origin,
        step_mm=step,
        periodic=bool(periodic),
        pitch_mm=float(lay.pitch_mm),
        err=err,
        std=std,
        count=count,
        filled=filled,
        meta=table_meta,
        outside=outside,
    )


# -- entry points --------------------------------------------------------------------


@dataclass
class CalResult:
    """What :func:`calibrate` did with ``kind="lut"``: the table and where it went."""

    table: CalTable
    output: str | None

    def summary(self):
        m = self.table.meta
        g, st = m["grid"], m["stats"]
        step = g["step_mm"][0]
        lines = [
            f"lut: {g['shape'][0]} x {g['shape'][1]} cells of {step:.4g} mm"
            + (" folded into one pitch" if g["periodic"] else "")
            + f", {st['samples']} valid samples, {st['cells'] - st['cells_empty']} cells "
            f"with >= {m['min_count']} samples, {st['cells_empty']} empty"
            + (
                f" ({st['cells_filled']} filled from the nearest)"
                if st["cells_filled"]
                else " (outside the table)"
            )
            + (f" -> {self.output}" if self.output else "")
        ]
        for q in m["quantities"]:
            u = "urad" if q == "theta" else "um"
            lines.append(
                f"  {q}: error rms {st['error_rms'][q]:.3g} {u}, tabulated "
                f"{st['table_rms'][q]:.3g} {u}, spread within cells "
                f"{st['spread_rms'][q]:.3g} {u}"
            )
        return "\n".join(lines)


def calibrate(
    trajectory,
    reference,
    output,
    *,
    kind="lut",
    cell_mm=1.0,
    periodic=False,
    min_count=None,
    fill="none",
    outside="invalid",
    model=None,
    map_step_mm=None,
    smooth="auto",
):
    """Build a calibration and write it: a table (``lut``) or a field-mapped model (``field``).

    ``lut`` needs ``trajectory`` (estimated from ``reference``) and writes a Parquet table;
    ``field`` needs ``model`` and fits residual maps on the ``reference`` log (the
    trajectory is not used), writing a model JSON.  Returns a :class:`CalResult` or a
    :class:`magpipe.fieldmap.FieldCalResult`.
    """
    from .atomic import check_not_input

    if kind not in KINDS:
        raise InputError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
    if kind == "field":
        from .fieldmap import DEFAULT_MIN_COUNT as MAP_MIN
        from .fieldmap import DEFAULT_STEP_MM, calibrate_field

        if model is None:
            raise InputError("field calibration needs the model to map (--model)")
        return calibrate_field(
            reference,
            model,
            output,
            step_mm=DEFAULT_STEP_MM if map_step_mm is None else map_step_mm,
            smooth=smooth,
            min_count=MAP_MIN if min_count is None else min_count,
        )
    if trajectory is None:
        raise InputError("a calibration table needs the trajectory estimated from the reference log")
    check_not_input(output, [trajectory, reference])
    table = build_lut(
        trajectory,
        reference,
        cell_mm=cell_mm,
        periodic=periodic,
        min_count=DEFAULT_MIN_COUNT if min_count is None else min_count,
        fill=fill,
        outside=outside,
    )
    if output is not None:
        table.save(output)
    return CalResult(table, None if output is None else str(output))


@dataclass
class ApplyResult:
    """What :func:`apply_cal` did: samples, how many were corrected, outside the table."""

    output: str
    samples: int
    corrected: int
    outside: int
    invalidated: int
    valid: int

    def summary(self):
        return (
            f"applied the table to {self.samples} samples: {self.corrected} corrected, "
            f"{self.outside} outside the table ({self.invalidated} marked invalid), "
            f"{self.valid} valid -> {self.output}"
        )


def apply_cal(trajectory, caltable, output, *, outside=None, force=False):
    """Apply a calibration table to a trajectory file; write the corrected one (atomic).

    Parameters
    ----------
    trajectory : path of a ``magpipe.trajectory/1`` file
    caltable : path of a ``magpipe.caltable/1`` file
    output : path of the trajectory to write
    outside : ``invalid`` or ``clamp`` (default: the table's policy)
    force : apply to a run of another model or layout, or an already corrected one
    """
    from .atomic import check_not_input
    from .io.table import TableWriter, iter_batches, open_table
    from .io.trajectory import TRAJ_FORMAT

    check_not_input(output, [trajectory, caltable])
    pf, meta = open_table(trajectory, TRAJ_FORMAT)
    cal = load_caltable(caltable, outside=outside, force=force)
    cal.check_trajectory(meta, trajectory, caltable)
    for c in ("x_mm", "y_mm", "valid", "flags"):
        if c not in pf.schema_arrow.names:
            raise FormatError(f"missing column {c}", path=trajectory, column=c)
    n = corrected = off = invalidated = valid = 0
    header = {k: v for k, v in meta.items() if k != "caltable"}
    with TableWriter(output, header) as w:
        for b in iter_batches(pf, pf.schema_arrow.names, trajectory, _BATCH):
            out, applied = cal._apply(b)
            hit = (out["flags"] & F_OUTSIDE_TABLE) > 0
            was = np.asarray(b["valid"], bool)
            n += len(hit)
            off += int(hit.sum())
            corrected += int(applied.sum())
            invalidated += int((was & ~out["valid"]).sum())
            valid += int(out["valid"].sum())
            w.write(out)
        w.footer = {
            "caltable": {
                **cal.describe(caltable),
                "applied": {"samples": n, "corrected": corrected, "outside": off, "invalidated": invalidated},
            }
        }
    return ApplyResult(str(output), n, corrected, off, invalidated, valid)
