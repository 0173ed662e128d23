"""glsdc: Kawato-Kim's modified GLSDC, x <- x + alpha (H^T W H)^-1 H^T W dy, per sample."""

from __future__ import annotations

from .base import Solver
from .ls_steps import MODE_GLSDC
from .lstrack import CARRY_SIZE, ls_batch, ls_shift_carry


class GLSDC(Solver):
    name = "glsdc"
    description = "Gaussian least-squares differential correction with scale alpha (Kawato-Kim)"
    carry_size = CARRY_SIZE
    shift_carry = staticmethod(ls_shift_carry)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return ls_batch(
            MODE_GLSDC, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events
        )
