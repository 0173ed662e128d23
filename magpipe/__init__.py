"""magpipe: Hall-sensor positions of a planar stage above a periodic magnet array.

The public API; names are imported on first use so ``magpipe --help`` stays fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# The public names by the module that holds them.  One name per step, none a submodule's
# name (importing ``magpipe.fit`` would otherwise replace the function by the module), so
# the steps' entry points go by other names (_RENAMED: name -> (module, attribute)).
_MODULES = {
    "errors": ("MagpipeError", "InputError", "FormatError", "ModelError"),
    "layout": ("Layout", "load_layout"),
    "io.log": ("Log", "read_log", "write_log"),
    "field.model": ("FieldModel", "load_model"),
    "simulate": ("Imperfections",),
    "fit": ("fit_log",),
    "solvers.base": ("SolverSettings",),
    "estimate": ("estimate_log",),
    "unwrap": ("unwrap_phase",),
    "crlb": ("crlb_std", "rms_bound"),
    "calibrate": ("build_lut", "apply_cal"),
    "fieldmap": ("fit_field_map",),
    "manifest": ("read_manifest",),
}
_RENAMED = {
    "ingest_file": ("ingest", "ingest"),
    "simulate_log": ("simulate", "simulate"),
    "estimate_file": ("estimate", "estimate"),
    "unwrap_file": ("unwrap", "unwrap"),
    "make_report": ("report", "report"),
    "check_layout": ("layout_check", "layout_check"),
    "run_batch": ("batch", "batch"),
}
_API = {name: (mod, name) for mod, names in _MODULES.items() for name in names} | _RENAMED

__all__ = sorted(_API) + ["__version__"]


def __getattr__(name):
    where = _API.get(name)
    if where is None:
        raise AttributeError(f"module 'magpipe' has no attribute {name!r}")
    mod, attr = where
    value = getattr(importlib.import_module(f".{mod}", __name__), attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
