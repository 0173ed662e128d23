"""nls: per-sample weighted Gauss-Newton / Levenberg-Marquardt on the field model."""

from __future__ import annotations

from .base import Solver
from .ls_steps import MODE_GN
from .lstrack import CARRY_SIZE, ls_batch, ls_shift_carry


class NLS(Solver):
    name = "nls"
    description = "per-sample weighted Gauss-Newton / Levenberg-Marquardt, warm-started"
    carry_size = CARRY_SIZE
    shift_carry = staticmethod(ls_shift_carry)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return ls_batch(MODE_GN, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events)
