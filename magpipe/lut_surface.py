"""A 2D table's values from a smoothing cubic B-spline over its samples (``calibrate --surface spline``).

A cell's mean holds the error where the run's samples fell in it and says nothing between
the passes: with a zigzag's lines 1 mm apart, each 1 mm cell averages one pass, and the
bilinear interpolation between cell means misses the error's variation across the lines
(the field's detail is about the gap wide).  Here every valid sample's error (reference -
estimate, per quantity) is fitted by a uniform cubic B-spline surface of knots one cell
apart over the table's grid, with the field maps' curvature penalty
(:func:`magpipe.fieldmap_lsq.curvature_penalty`) whose weight is chosen by the residual of
every 5th sample held out (:func:`magpipe.fieldmap_lsq.choose_smooth`); the table's cells
then hold the surface at their centres.  The data go through once, in batches (normal
equations), so memory stays bounded.
"""

from __future__ import annotations

import numpy as np

from .fieldmap_lsq import (
    HOLDOUT_EVERY,
    NormalEquations,
    choose_smooth,
    curvature_penalty,
    solve_maps,
    spline_terms,
)

__all__ = ["SURFACES", "SplineSurface"]

SURFACES = ("cells", "spline")


class SplineSurface:
    """Normal equations of a B-spline surface per quantity, fed batch by batch.

    Parameters
    ----------
    origin_mm : (2,) the table's corner; step_mm : float, its cell (the knot spacing)
    shape : (nx, ny) the table's cells; n_q : int, the quantities (x, y[, theta])
    """

    def __init__(self, origin_mm, step_mm, shape, n_q):
        self.step = float(step_mm)
        # knots one cell apart from a cell before the corner: every point of the table lies
        # in a spline cell whose 4 x 4 knots exist
        self.origin = np.asarray(origin_mm, float) - self.step
        self.knots = (int(shape[0]) + 4, int(shape[1]) + 4)
        self.shape = tuple(int(v) for v in shape)
        self.extent = np.array(self.shape, float) * self.step
        self.nes = [NormalEquations() for _ in range(n_q)]
        self.row0 = 0

    def _rows(self, u_mm, v_mm):
        import scipy.sparse as sp

        # on the table (a point on its far edge into the last cell): every row on the grid
        u_mm = np.clip(u_mm, 0.0, np.nextafter(self.extent[0], 0.0))
        v_mm = np.clip(v_mm, 0.0, np.nextafter(self.extent[1], 0.0))
        w16, node = spline_terms(u_mm, v_mm, self.origin, self.step, self.knots)
        n = len(w16)
        rows = np.repeat(np.arange(n), 16)
        n_coef = self.knots[0] * self.knots[1]
        return sp.csr_matrix((w16.ravel(), (rows, node.ravel())), shape=(n, n_coef))

    def add(self, x_mm, y_mm, err):
        """Add samples at table positions (n,) with their errors (n, n_q) (folded if periodic)."""
        idx = np.arange(self.row0, self.row0 + len(x_mm))
        self.row0 += len(x_mm)
        held = idx % HOLDOUT_EVERY == 2
        for fold in (0, 1):
            sel = held == bool(fold)
            if sel.any():
                a = self._rows(x_mm[sel], y_mm[sel])
                for q, ne in enumerate(self.nes):
                    ne.add(a, err[sel, q], fold)

    def values(self, smooth="auto"):
        """The surface at the cell centres: ((nx, ny, n_q) values, {quantity index: smoothing})."""
        pen = curvature_penalty(self.knots[0], self.knots[1], 1)
        n_coef = self.knots[0] * self.knots[1]
        nx, ny = self.shape
        cx = self.origin[0] + (np.arange(nx) + 1.5) * self.step
        cy = self.origin[1] + (np.arange(ny) + 1.5) * self.step
        gx, gy = np.meshgrid(cx, cy, indexing="ij")
        a = self._rows(gx.ravel(), gy.ravel())
        out = np.zeros((nx, ny, len(self.nes)))
        chosen = {}
        for q, ne in enumerate(self.nes):
            lam, _, _ = choose_smooth([ne], [1.0], pen, n_coef, smooth)
            chosen[q] = float(lam)
            c = solve_maps([ne], [1.0], pen, lam, (0, 1), n_coef)
            out[:, :, q] = (a @ c).reshape(nx, ny)
        return out, chosen
