"""A 2D table computed from field maps (``calibrate --surface maps``).

A table built from a run's samples (:func:`magpipe.calibrate.build_lut`) knows the error on
the run's tracks only: between a zigzag's passes, 1 mm apart, the error of a 2.5 mm gap's
field varies at about the lines' Nyquist limit and neither cell means nor a smoothing
spline recover it (20 µm left in y on the crossed matrix).  Field maps fitted on the same
run (``calibrate --kind field``) interpolate the field itself, per sensor, with the head's
model; three sensors sweep three offset copies of the tracks.  This module asks the maps
what a least-squares solve of the plain model makes of their readings: at each cell
centre c, the pose p whose plain-model estimate is c (p = c + e(p), a fixed point found
in a few passes; e = p - estimate, as a run's table holds it), and the table holds e(p).

The estimate is the plain model's weighted least-squares pose (the nls and glsdc fixes;
the filters' lie within their noise of it) at theta = 0, from the truth's neighbourhood:
the minimum a tracking solver follows.  A cell whose pose puts a sensor outside its map
is empty.
"""

from __future__ import annotations

import numpy as np

from .absolute import in_maps, mapped_box
from .caltable import UNITS
from .errors import InputError, ModelError

__all__ = ["table_from_maps"]

GN_ITER = 8
FIXED_POINT = 4
MAX_CELLS = 4_000_000


def _solve_plain(model, readings, x0, y0, dof):
    """The plain model's weighted least-squares poses from ``readings`` (N, C), Gauss-Newton
    from (x0, y0, 0); theta held at 0 when ``dof`` is 2.  Returns (x, y, theta)."""
    w = 1.0 / np.asarray(model.noise_v, float) ** 2
    pose = np.stack([x0, y0, np.zeros_like(x0)], axis=1)
    for _ in range(GN_ITER):
        h, jac = model.predict(pose[:, 0], pose[:, 1], pose[:, 2])
        jac = jac[:, :, :dof]
        r = readings - h
        a = np.einsum("nci,c,ncj->nij", jac, w, jac)
        g = np.einsum("nci,c,nc->ni", jac, w, r)
        step = np.linalg.solve(a, g[..., None])[..., 0]
        pose[:, :dof] += step
        if np.max(np.abs(step[:, :2])) < 1e-7:
            break
    return pose[:, 0], pose[:, 1], pose[:, 2]


def table_from_maps(maps, model, *, cell_mm=0.25, dof=2, fill="none", outside="invalid"):
    """A :class:`~magpipe.caltable.CalTable` of the plain ``model``'s error, from ``maps``.

    Parameters
    ----------
    maps : FieldModel with residual maps (``calibrate --kind field``), the field's truth
    model : FieldModel, the model the runs to correct are estimated with
    cell_mm : float, the table's cell (bilinear between centres: a quarter of the gap or less)
    dof : 2 or 3, the runs' degrees of freedom (3: theta is estimated, and tabled)
    """
    from .lut_build import assemble_table, fill_nearest

    if maps.residual_map is None:
        raise ModelError("the maps model has no residual maps (make it with calibrate --kind field)")
    if maps.layout.to_dict() != model.layout.to_dict():
        raise ModelError("the maps model's layout is not the model's")
    cell = float(cell_mm)
    if not np.isfinite(cell) or cell <= 0:
        raise InputError(f"cell size must be a positive number of mm; got {cell_mm}")
    box = mapped_box(maps)  # the platen poses whose sensors all lie on their maps (theta = 0)
    if box is None:
        raise ModelError("the sensors' maps have no platen position in common")
    lo, hi = np.array([box[0], box[2]]), np.array([box[1], box[3]])
    i0 = np.ceil(lo / cell - 0.5)
    origin = i0 * cell
    shape = tuple(int(v) for v in np.floor(hi / cell - 0.5) - i0 + 1)
    if shape[0] < 1 or shape[1] < 1 or shape[0] * shape[1] > MAX_CELLS:
        raise InputError(
            f"a {cell:g} mm grid over the maps makes {shape[0]} x {shape[1]} cells; choose another --cell-mm"
        )
    cx = origin[0] + (np.arange(shape[0]) + 0.5) * cell
    cy = origin[1] + (np.arange(shape[1]) + 0.5) * cell
    gx, gy = (v.ravel() for v in np.meshgrid(cx, cy, indexing="ij"))
    px, py = gx.copy(), gy.copy()
    for _ in range(FIXED_POINT):  # p = c + e(p): the pose whose estimate is the centre
        truth, _ = maps.predict(px, py, 0.0)
        ex, ey, eth = _solve_plain(model, truth, px, py, dof)
        px, py = gx + (px - ex), gy + (py - ey)
    qs = ["x", "y"] + (["theta"] if dof == 3 else [])
    e = {"x": px - ex, "y": py - ey, "theta": -eth}
    empty = ~in_maps(maps, np.stack([px, py, np.zeros_like(px)], axis=1)).reshape(shape)
    err = {q: np.where(empty, np.nan, e[q].reshape(shape)) for q in qs}
    std = {q: np.full(shape, np.nan) for q in qs}
    filled = np.zeros(shape, bool)
    if fill == "nearest" and empty.any() and not empty.all():
        err = fill_nearest(err, empty, False)
        filled = empty.copy()
    full = ~empty
    return assemble_table(
        origin,
        np.array([cell, cell]),
        shape,
        False,
        model.layout.pitch_mm,
        err,
        std,
        (~empty).astype(np.int64),
        filled,
        fill=fill,
        outside=outside,
        min_count=1,
        surface={
            "kind": "from field maps: the plain model's least-squares error at each cell centre, "
            "on the maps' readings (theta = 0)",
        },
        built_from={
            "maps": {"fingerprint": maps.fingerprint(), "source": maps.fit_info.get("source")},
            "model_fingerprint": model.fingerprint(),
            "model_path": model.fit_info.get("source"),
            "solver": "least squares (nls, glsdc)",
            "dof": int(dof),
            "layout": model.layout.to_dict(),
        },
        stats={
            "samples": int(full.sum()),
            "cells": int(shape[0] * shape[1]),
            "cells_empty": int(empty.sum()),
            "cells_filled": int(filled.sum()),
            "table_rms": {q: float(np.sqrt(np.mean(err[q][full] ** 2)) * UNITS[q][2]) for q in qs},
            "units": "um for x and y, urad for theta",
        },
    )
