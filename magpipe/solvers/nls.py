"""nls: per-sample weighted Gauss-Newton / Levenberg-Marquardt on the field model."""

from __future__ import annotations

from .ls_steps import MODE_GN
from .lstrack import LsSolver


class NLS(LsSolver):
    name = "nls"
    description = "per-sample weighted Gauss-Newton / Levenberg-Marquardt, warm-started"
    mode = MODE_GN
