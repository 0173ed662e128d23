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

A cached kernel holds its machine code and, for linking it into code compiled later, its
LLVM bitcode, which numba parses on every load (0.12 s of a ukf run's 0.2 s kernel load) to
list the symbols it defines.  :func:`lazy_shared_bitcode` keeps that list beside magpipe's
other caches (``numba-symbols/``, keyed by the digest of the machine code, written on the
first load) and parses the bitcode only when something links against the kernel.
"""

from __future__ import annotations

import sys

__all__ = ["preload_blas", "light_cache_load", "lazy_shared_bitcode"]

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


def _symbols_file(object_code):
    import hashlib

    from ..cachedir import cache_dir

    key = hashlib.blake2b(object_code, digest_size=20).hexdigest()
    return cache_dir() / "numba-symbols" / key


def _read_symbols(object_code):
    """The symbols a cached kernel's bitcode defines, as the last load listed them, or None."""
    try:
        text = _symbols_file(object_code).read_text()
    except (OSError, UnicodeDecodeError):
        return None
    names = text.split("\n")
    if len(names) < 2 or names[-1] != "":  # a file cut short: no trailing newline
        return None
    return set(names[:-1])


def _write_symbols(object_code, names):
    """Keep ``names`` for the next load (written to a temporary file, then renamed); a cache
    that cannot be written is no error."""
    import os

    try:
        path = _symbols_file(object_code)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text("".join(f"{n}\n" for n in sorted(names)))
        os.replace(tmp, path)
    except OSError:
        pass


def lazy_shared_bitcode():
    """Load cached kernels without parsing their bitcode until something links against it."""
    try:
        import numba
        from llvmlite import binding as ll
        from numba.core import codegen

        ver = tuple(int(p) for p in numba.__version__.split(".")[:2])
        lib = codegen.CPUCodeLibrary
        if not (_CHECKED[0] <= ver <= _CHECKED[1]) or getattr(lib, "_magpipe_lazy", False):
            return
        numba_unserialize = lib._unserialize.__func__
        numba_for_linking = lib._get_module_for_linking
    except Exception:
        return

    def _unserialize(cls, codegen_, state):
        name, kind, data = state
        if kind != "object":
            return numba_unserialize(cls, codegen_, state)
        object_code, shared_bitcode = data
        names = _read_symbols(object_code)
        if names is None:  # numba's own load, and the list kept for the next one
            self = numba_unserialize(cls, codegen_, state)
            mod = self._shared_module
            gvs = (gv for gs in (mod.functions, mod.global_variables) for gv in gs)
            _write_symbols(object_code, {gv.name for gv in gvs if not gv.is_declaration})
            return self
        # numba's load (codegen.CPUCodeLibrary._unserialize), the bitcode kept unparsed
        self = codegen_.create_library(name)
        self.enable_object_caching()
        self._set_compiled_object(object_code)
        self._magpipe_bitcode = shared_bitcode
        self._finalize_final_module()
        codegen_._engine._defined_symbols |= names
        return self

    def _get_module_for_linking(self):
        bitcode = getattr(self, "_magpipe_bitcode", None)
        if bitcode is not None and self._shared_module is None:
            self._shared_module = ll.parse_bitcode(bitcode)
            self._magpipe_bitcode = None
        return numba_for_linking(self)

    lib._unserialize = classmethod(_unserialize)
    lib._get_module_for_linking = _get_module_for_linking
    lib._magpipe_lazy = True


preload_blas()
light_cache_load()
lazy_shared_bitcode()
