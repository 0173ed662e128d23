"""magpipe: Hall-sensor positions of a planar stage above a periodic magnet array.

The public API; names are imported on first use so ``magpipe --help`` stays fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# One name per step; none shares its name with a submodule (importing ``magpipe.fit``
# would otherwise replace the function ``magpipe.fit`` by the module).
_API = {
    "MagpipeError": "errors",
    "InputError": "errors",
    "FormatError": "errors",
    "ModelError": "errors",
    "Layout": "layout",
    "load_layout": "layout",
    "Log": "io.log",
    "read_log": "io.log",
    "write_log": "io.log",
    "FieldModel": "field.model",
    "load_model": "field.model",
    "ingest_file": ("ingest", "ingest"),
    "simulate_log": ("simulate", "simulate"),
    "Imperfections": "simulate",
    "fit_log": "fit",
    "SolverSettings": "solvers.base",
    "estimate_log": "estimate",
    "estimate_file": ("estimate", "estimate"),
    "unwrap_phase": "unwrap",
    "unwrap_file": ("unwrap", "unwrap"),
    "crlb_std": "crlb",
    "rms_bound": "crlb",
    "build_lut": "calibrate",
    "apply_cal": "calibrate",
    "fit_field_map": "fieldmap",
    "make_report": ("report", "report"),
    "check_layout": ("layout_check", "layout_check"),
    "run_batch": ("batch", "batch"),
    "read_manifest": "manifest",
}

__all__ = sorted(_API) + ["__version__"]


def __getattr__(name):
    where = _API.get(name)
    if where is None:
        raise AttributeError(f"module 'magpipe' has no attribute {name!r}")
    mod, attr = where if isinstance(where, tuple) else (where, name)
    value = getattr(importlib.import_module(f".{mod}", __name__), attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
