"""glsdc: Kawato-Kim's modified GLSDC, x <- x + alpha (H^T W H)^-1 H^T W dy, per sample."""

from __future__ import annotations

from .ls_steps import MODE_GLSDC
from .lstrack import LsSolver


class GLSDC(LsSolver):
    name = "glsdc"
    description = "Gaussian least-squares differential correction with scale alpha (Kawato-Kim)"
    mode = MODE_GLSDC
