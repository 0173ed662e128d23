"""numba's start-up, made cheaper: BLAS's Cython table loaded without all of scipy.linalg,
and cached kernels loaded without importing numba's compiler registries.

Loading the first compiled kernel, cached or not, makes numba set up its CPU target, and
that imports ``scipy.linalg.cython_blas`` to check that a BLAS exists (numba.np.arraymath).
Importing it the usual way runs ``scipy.linalg/__init__`` first, 0.2-0.3 s of every
``magpipe estimate`` process, for a package the kernels do not use (they call no BLAS).
:func:`preload_blas` loads that one extension module under its own name, so numba's check
and any later BLAS lookup find it (a real module: its ``__pyx_capi__`` is all there), while
``import scipy.linalg`` later still works as usual.  It does nothing where scipy.linalg is
already loaded, and falls back to the usual import on any error.

Loading a kernel from numba's cache first "refreshes" the CPU target: it imports every
typing and lowering registry numba has (numba.cpython.*, numba.np.*, typed containers,
jitclass, ...), 0.3-0.5 s, though a cached kernel is machine code that needs none of them,
only numba's runtime.  :func:`light_cache_load` makes a cache load initialize the runtime
alone; a kernel that is not in the cache still compiles as before (numba's compiler
refreshes the target itself).  Applied to the numba versions it was checked on (their
``Cache.load_overload`` has the shape it replaces); any other version runs unchanged.
"""

from __future__ import annotations

import sys

__all__ = ["preload_blas", "light_cache_load"]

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


NUMBA_LOAD_OVERLOAD = None  # numba's own, where light_cache_load replaced it
_CHECKED = ((0, 59), (0, 68))  # numba versions whose Cache.load_overload this replaces (0.68 read)


def light_cache_load():
    """Load cached kernels with numba's runtime initialized, not its compiler's registries."""
    try:
        import numba
        import numba.core.caching as caching
        from numba.core.runtime import rtsys

        ver = tuple(int(p) for p in numba.__version__.split(".")[:2])
        if not (_CHECKED[0] <= ver <= _CHECKED[1]) or getattr(caching.Cache, "_magpipe_light", False):
            return
        cache = caching.Cache
        if not (hasattr(cache, "_load_overload") and hasattr(cache, "_guard_against_spurious_io_errors")):
            return
    except Exception:
        return

    def load_overload(self, sig, target_context):
        rtsys.initialize(target_context)  # what a cached kernel needs of the refresh
        with self._guard_against_spurious_io_errors():
            return self._load_overload(sig, target_context)

    global NUMBA_LOAD_OVERLOAD
    NUMBA_LOAD_OVERLOAD = cache.load_overload
    load_overload.__doc__ = cache.load_overload.__doc__
    cache.load_overload = load_overload
    cache._magpipe_light = True


preload_blas()
light_cache_load()
