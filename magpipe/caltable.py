"""The 2D calibration table (``magpipe.caltable/1``): its grid, evaluation, checks and file I/O.

A calibration table (Parquet) holds the position error (reference - estimate) of a run on
a regular grid of the *estimated* position (Kawato & Kim sec. 7.1): x and y, and theta for
3-DOF runs.  Each cell keeps its mean error, sample count and spread (std); cells with
fewer than the builder's ``min_count`` valid samples are empty (NaN) or filled from the
nearest cell (``filled``).  ``periodic`` folds the positions into one pitch from the
layout's mechanical zero, for arrays whose error repeats.  :mod:`magpipe.calibrate` builds
tables; this module is what applying one needs (``estimate --caltable``, ``apply-cal``).

Applying (:meth:`CalTable.apply_columns`) adds the bilinear interpolation of the cell means
(``RegularGridInterpolator`` over the cell centres; constant over the outer half of the
border cells) at the estimated position, folded when periodic.  A sample whose
interpolation touches an empty cell gets no correction, ``valid = false`` and the flag
:data:`F_OUTSIDE_TABLE`.  A sample beyond the table's outer edges follows the outside policy:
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

__all__ = ["CalTable", "load_caltable", "CAL_FORMAT", "F_OUTSIDE_TABLE", "FILL_RULES", "OUTSIDE_POLICIES"]

CAL_FORMAT = "magpipe.caltable/1"
FILL_RULES = ("none", "nearest")
OUTSIDE_POLICIES = ("invalid", "clamp")
QUANTITIES = ("x", "y", "theta")
UNITS = {
    "x": ("err_x_um", "std_x_um", 1e3),
    "y": ("err_y_um", "std_y_um", 1e3),
    "theta": ("err_theta_urad", "std_theta_urad", 1e6),
}


def layout_key(doc):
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
        return tuple(q for q in QUANTITIES if q in self.err)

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
        if lay is not None and layout_doc is not None and layout_key(lay) != layout_key(layout_doc):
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
            cols[UNITS[q][0]] = self.err[q].ravel() * UNITS[q][2]
        cols["count"] = self.count.ravel().astype(np.int64)
        for q in self.quantities:
            cols[UNITS[q][1]] = self.std[q].ravel() * UNITS[q][2]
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
    qs = [q for q in QUANTITIES if q in meta["quantities"]]
    names = ["ix", "iy", "count", "filled"] + [c for q in qs for c in UNITS[q][:2]]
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

    err = {q: grid_of(cols[UNITS[q][0]]) / UNITS[q][2] for q in qs}
    std = {q: grid_of(cols[UNITS[q][1]]) / UNITS[q][2] for q in qs}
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
