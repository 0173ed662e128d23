"""A batch solved in pieces on several cores, stitched at the seams by the field's lattice.

nls and glsdc solve each sample from the last one's pose, and a Kalman filter forgets its
start within a few samples (its bandwidth at the default process noise), so a batch can be
cut into pieces.  The first piece carries on from the batch before; each later one starts
afresh on a few rows before its own (the overlap), acquiring globally in whatever period
cell or twin the readings first point to (a filter converges there too).  At a seam the
overlap rows, solved by both neighbours, give the lattice vector between the two frames,
and the piece is shifted by it.  Where the neighbours do not agree on the overlap to a
tenth of the noise-limited precision (another local minimum on a loose model, nothing
valid across the seam), the piece is solved again in order from the earlier piece's
state, exactly as a run in order would.
The events of a fresh acquisition on the overlap are not counted.

The kernels release the GIL (``nogil``), so the pieces run on threads.  The sticky period
flag (bit 16, "period count uncertain") is carried across seams here: once a row has it,
every later row does, as in a run in order.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .flags import F_PERIOD_UNCERTAIN
from .solvers import common as C

__all__ = ["PieceSolver", "PARALLEL_SOLVERS", "MIN_PIECE_ROWS"]

PARALLEL_SOLVERS = ("nls", "glsdc", "ekf", "ukf")
MIN_PIECE_ROWS = 20_000  # below this a piece's thread costs more than it saves
OVERLAP_ROWS = 64
SEAM_SIGMA = 0.1  # neighbours agreeing within this share of the position std: one track


class PieceSolver:
    """Solve the batches of one log in order, each in up to ``jobs`` pieces at once.

    ``solver``, ``inv_var``, ``arrays``, ``st`` are as for ``Solver.run_batch``; ``carry``
    the state the log starts from; ``symmetry`` the model's :class:`Symmetry` (the lattice
    the seams fold onto).  ``seams`` counts the seams stitched, ``serial`` those solved
    again in order.
    """

    def __init__(self, solver, model, settings, inv_var, arrays, st, carry, symmetry, jobs):
        self.solver = solver
        self.fresh = lambda: solver.init_carry(model, settings)
        self.inv_var = inv_var
        self.arrays = arrays
        self.st = st
        self.carry = carry
        self.symmetry = symmetry
        self.jobs = max(int(jobs), 1)
        self.pool = ThreadPoolExecutor(self.jobs) if self.jobs > 1 else None
        self.uncertain = False
        self.seams = 0
        self.serial = 0

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()

    def to_dict(self):
        return {"jobs": self.jobs, "seams": self.seams, "solved_in_order": self.serial}

    def run(self, t, readings, rejected, events):
        """The (N, N_OUT) solution of one batch; adds to ``rejected`` and ``events``."""
        n = len(t)
        k = min(self.jobs, max(n // MIN_PIECE_ROWS, 1))
        bounds = np.linspace(0, n, k + 1).astype(int)
        pieces = [(bounds[j], bounds[j + 1]) for j in range(k)]

        def fresh(ab):
            a, b = ab
            o = max(a - OVERLAP_ROWS, 0)
            return self._solve(self.fresh(), t[o:a], readings[o:a], t[a:b], readings[a:b])

        later = (
            self.pool.map(fresh, pieces[1:]) if self.pool is not None and k > 1 else map(fresh, pieces[1:])
        )
        out = np.empty((n, C.N_OUT), order="F")
        a, b = pieces[0]
        _, out[a:b], ev, rej, carry = self._solve(self.carry, None, None, t[a:b], readings[a:b])
        events += ev
        rejected += rej
        for (a, b), (out_ov, out_own, ev, rej, fresh_carry) in zip(pieces[1:], later, strict=True):
            self.seams += 1
            shift = self._seam(out[a - len(out_ov) : a], out_ov)
            if shift is None:  # not one track: solve it again in order
                self.serial += 1
                _, out_own, ev, rej, carry = self._solve(carry, None, None, t[a:b], readings[a:b])
            else:
                out_own[:, C.O_X] -= shift[0]
                out_own[:, C.O_Y] -= shift[1]
                carry = fresh_carry
                self.solver.shift_carry(carry, -shift[0], -shift[1])
            out[a:b] = out_own
            events += ev
            rejected += rej
        self.carry = carry
        self._sticky(out)
        return out

    def _solve(self, carry, t_ov, v_ov, t, v):
        """(overlap out or None, out, events, rejected, carry) of rows ``t`` from ``carry``,
        after the overlap rows (solved with events and rejections of their own, dropped)."""
        n_ch = v.shape[1]
        out_ov = None
        if t_ov is not None:
            out_ov = np.empty((len(t_ov), C.N_OUT), order="F")
            scratch_rej = np.zeros(n_ch, dtype=np.int64)
            scratch_ev = np.zeros(C.N_EVENTS, dtype=np.int64)
            carry = self.solver.run_batch(
                t_ov, v_ov, self.inv_var, self.arrays, self.st, carry, out_ov, scratch_rej, scratch_ev
            )
        ev = np.zeros(C.N_EVENTS, dtype=np.int64)
        rej = np.zeros(n_ch, dtype=np.int64)
        out = np.empty((len(t), C.N_OUT), order="F")
        carry = self.solver.run_batch(t, v, self.inv_var, self.arrays, self.st, carry, out, rej, ev)
        return out_ov, out, ev, rej, carry

    def _seam(self, prev, out_ov):
        """The lattice vector from the earlier piece's frame to this one's, where the two
        agree on the overlap's later half to ``SEAM_SIGMA`` of the position std; else None."""
        m = len(out_ov)
        ok = (prev[:, C.O_VALID] > 0.5) & (out_ov[:, C.O_VALID] > 0.5)
        ok[: m // 2] = False  # the fresh piece's first rows may still be converging
        if ok.sum() < 4 or not ok[-1]:
            return None
        dx = out_ov[ok, C.O_X] - prev[ok, C.O_X]
        dy = out_ov[ok, C.O_Y] - prev[ok, C.O_Y]
        sx, sy = self.symmetry.fold(np.median(dx), np.median(dy))
        sigma = np.median(np.hypot(prev[ok, C.O_SX], prev[ok, C.O_SY]))
        if np.max(np.hypot(dx - sx, dy - sy)) > SEAM_SIGMA * sigma:
            return None
        return float(sx), float(sy)

    def _sticky(self, out):
        flags = out[:, C.O_FLAGS].astype(np.int64)
        first = 0
        if not self.uncertain:
            hit = np.flatnonzero(flags & F_PERIOD_UNCERTAIN)
            if not hit.size:
                return
            first = int(hit[0])
            self.uncertain = True
        out[first:, C.O_FLAGS] = (flags[first:] | F_PERIOD_UNCERTAIN).astype(float)
