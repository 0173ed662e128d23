"""magpipe: Hall-sensor positions of a planar stage above a periodic magnet array.

The public API; names are imported on first use so ``magpipe --help`` stays fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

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
    "ingest": "ingest",
    "simulate": "simulate",
    "Imperfections": "simulate",
    "fit": "fit",
    "fit_log": "fit",
    "estimate": "estimate",
    "estimate_log": "estimate",
    "unwrap": "unwrap",
    "crlb": "crlb",
    "calibrate": "calibrate",
    "apply_cal": "calibrate",
    "report": "report",
    "layout_check": "layout_check",
}

__all__ = sorted(_API) + ["__version__"]


def __getattr__(name):
    mod = _API.get(name)
    if mod is None:
        raise AttributeError(f"module 'magpipe' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
