"""numba's start-up, made cheaper: BLAS's Cython table loaded without all of scipy.linalg.

Loading the first compiled kernel, cached or not, makes numba set up its CPU target, and
that imports ``scipy.linalg.cython_blas`` to check that a BLAS exists (numba.np.arraymath).
Importing it the usual way runs ``scipy.linalg/__init__`` first, 0.2-0.3 s of every
``magpipe estimate`` process, for a package the kernels do not use (they call no BLAS).
:func:`preload_blas` loads that one extension module under its own name, so numba's check
and any later BLAS lookup find it (a real module: its ``__pyx_capi__`` is all there), while
``import scipy.linalg`` later still works as usual.  It does nothing where scipy.linalg is
already loaded, and falls back to the usual import on any error.
"""

from __future__ import annotations

import sys

__all__ = ["preload_blas"]

_NAME = "scipy.linalg.cython_blas"


def preload_blas():
    """Load ``scipy.linalg.cython_blas`` alone (without scipy.linalg's package) if not loaded."""
    if _NAME in sys.modules or "scipy.linalg" in sys.modules:
        return
    try:
        import importlib.util
        from pathlib import Path

        import scipy

        found = sorted((Path(scipy.__file__).parent / "linalg").glob("cython_blas.*"))
        found = [p for p in found if p.suffix in (".so", ".pyd")]
        if not found:
            return
        spec = importlib.util.spec_from_file_location(_NAME, found[0])
        module = importlib.util.module_from_spec(spec)
        sys.modules[_NAME] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[_NAME]
            raise
    except Exception:  # numba imports it the usual way
        return


preload_blas()
