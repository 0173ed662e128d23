"""The magpipe command line: a thin click layer over the library.

Each command lives in its own module, parses its options, makes one library call
and prints what it did on stderr (data and result summaries on stdout); heavy
modules are imported inside the commands, so ``magpipe --help`` stays fast.
"""

from __future__ import annotations

from .batch import batch
from .calibrate import apply_cal, calibrate
from .estimate import estimate
from .fit import fit
from .group import main
from .ingest import ingest
from .layout_check import layout_check
from .options import FINITE, NONNEG, POSITIVE, Real
from .report import report
from .simulate import simulate
from .unwrap import unwrap

__all__ = ["main", "Real", "POSITIVE", "NONNEG", "FINITE"]

for _cmd in (ingest, simulate, fit, estimate, unwrap, calibrate, apply_cal, report, layout_check, batch):
    main.add_command(_cmd)
