"""Uniform cubic B-spline maps: weights, the grid cell of a point, a map's value, its taper.

A residual map (:class:`magpipe.field.model.ResidualMap`) holds, per sensor, coefficients
(3, Gx, Gy) of its world field components on knots ``step_mm`` apart from ``origin_mm``.  A
point's grid coordinate is ``gu = (px - origin) / step``, its cell ``iu = floor(gu)``; the
coefficients ``iu .. iu+3`` weigh in with the uniform cubic B-spline weights of ``gu - iu``; the
point is on the grid iff ``0 <= iu`` and ``iu + 3 < G``.  The numba kernels
(:mod:`magpipe.field.kernels`) evaluate the same; this numpy twin serves the fit
(:mod:`magpipe.fieldmap`) and the simulator.  A fitted map is padded with a taper band
(:func:`taper_knots`, :func:`taper_pad`) in which it falls smoothly to zero.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bspline3_weights", "grid_cells", "residual_field_v", "taper_knots", "taper_pad"]


def bspline3_weights(u):
    """Uniform cubic B-spline weights (N, 4) at fractional offsets u (N,) in [0, 1)."""
    u = np.asarray(u, float)
    u2, u3 = u * u, u * u * u
    return np.stack(
        [(1 - 3 * u + 3 * u2 - u3) / 6, (4 - 6 * u2 + 3 * u3) / 6, (1 + 3 * u + 3 * u2 - 3 * u3) / 6, u3 / 6],
        axis=-1,
    )


def grid_cells(px_mm, py_mm, origin_mm, step_mm, shape):
    """Spline cell (iu, iv), offsets (u, v) and the inside mask of world points in one grid."""
    gu = (np.asarray(px_mm, float) - origin_mm[0]) / step_mm
    gv = (np.asarray(py_mm, float) - origin_mm[1]) / step_mm
    with np.errstate(invalid="ignore"):
        iu, iv = np.floor(gu), np.floor(gv)
        inside = (iu >= 0) & (iv >= 0) & (iu + 3 < shape[0]) & (iv + 3 < shape[1])
    iu = np.where(inside, iu, 0).astype(np.int64)
    iv = np.where(inside, iv, 0).astype(np.int64)
    return iu, iv, gu - iu, gv - iv, inside


def residual_field_v(rmap, sensor_index, px_mm, py_mm):
    """World field (N, 3) in V of one sensor's residual map at world points, and inside (N,).

    Zero where a point lies beyond the map's grid (as the kernels do: no correction there);
    ``inside`` is False there, in the map's taper band and in its holes (where the kernels
    flag it).
    The numpy twin of the map part of :func:`magpipe.field.kernels.predict_ws`.
    """
    coef = np.asarray(rmap.coef[sensor_index], float)  # (3, Gx, Gy)
    origin, step = np.asarray(rmap.origin_mm)[sensor_index], float(rmap.step_mm)
    iu, iv, u, v, on_grid = grid_cells(px_mm, py_mm, origin, step, coef.shape[1:])
    wu, wv = bspline3_weights(u), bspline3_weights(v)
    out = np.zeros((len(iu), 3))
    for a in range(4):
        for b in range(4):
            w = wu[:, a] * wv[:, b]
            out += coef[:, iu + a, iv + b].T * w[:, None]
    out[~on_grid] = 0.0
    pad = int(rmap.info.get("margin_knots", 0))
    inner = np.array(coef.shape[1:]) - 2 * pad
    *_, inside = grid_cells(px_mm, py_mm, origin + pad * step, step, inner)
    holes = getattr(rmap, "holes", None)
    if holes is not None:  # cells the calibration found too far from its samples
        inside &= ~np.asarray(holes[sensor_index], bool)[iu, iv]
    return out, inside


def taper_knots(step_mm):
    """Knots a map is padded with on each side: a ramp of about 2 mm down to zero, then 3
    zero knots (so the spline reaches zero with its first and second derivatives)."""
    return 3 + max(2, int(round(2.0 / float(step_mm))))


def taper_pad(coef, pad):
    """Coefficients (S, 3, Gx, Gy) padded by ``pad`` knots a side: the edge knots' values
    times a smooth ramp from 1 to 0 over ``pad - 3`` knots, then zeros."""
    n_ramp = pad - 3
    k = np.arange(1, n_ramp + 1) / (n_ramp + 1)
    ramp = 1.0 - k * k * (3.0 - 2.0 * k)  # smoothstep down: knot 1 .. n_ramp out from the edge
    out = coef
    for ax in (2, 3):
        n = out.shape[ax]
        edge_lo = np.take(out, [0], axis=ax)
        edge_hi = np.take(out, [n - 1], axis=ax)
        shape = [1, 1, 1, 1]
        shape[ax] = n_ramp
        r = ramp.reshape(shape)
        zeros = np.zeros(out.shape[:ax] + (3,) + out.shape[ax + 1 :])
        lo_band = np.flip(edge_lo * r, axis=ax)  # outermost ramp knot first
        hi_band = edge_hi * r
        out = np.concatenate([zeros, lo_band, out, hi_band, zeros], axis=ax)
    return out
