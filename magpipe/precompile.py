"""Compile and cache every solver's kernels once, where magpipe is installed (``make install``).

numba caches a compiled kernel beside its source (``cache=True``) and compiles it at its
first call otherwise: in a fresh install the first ``estimate`` of each solver waited on
the compiler (a Kalman filter 1-2 min).  :func:`precompile` runs each solver with both
``dof`` on a small simulated log, with a model of each basis (separable and full) and one
with amplitude states for the filters, through :func:`magpipe.estimate.estimate`, the
call ``magpipe estimate`` makes, so the kernels that path takes are all in the cache.
:func:`compile_bytecode` writes magpipe's own ``.pyc`` files first: where
``PYTHONDONTWRITEBYTECODE`` is set (as on CI machines) Python never writes them, and every
start compiled magpipe's modules from source (30-40 ms of a 0.4 s short run).

    python -m magpipe.precompile        # prints one progress line per run on stderr
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

__all__ = ["compile_bytecode", "precompile", "precompile_runs"]


def compile_bytecode():
    """Write the bytecode of every magpipe module beside its source; True when all compiled."""
    import compileall

    return bool(compileall.compile_dir(str(Path(__file__).parent), quiet=1))


def precompile_runs():
    """The runs :func:`precompile` makes: (basis, solver, settings keywords)."""
    from .solvers.base import SOLVERS

    runs = []
    for basis in ("separable", "full"):
        for solver in SOLVERS:
            for dof in (2, 3):
                runs.append((basis, solver, {"dof": dof}))
    for solver in ("ekf", "ukf"):
        runs.append(("separable", solver, {"dof": 2, "estimate_amplitude": True}))
    return runs


def precompile(progress=None):
    """Run every solver once on a small simulated log (compiling and caching its kernels).

    ``progress(i, n, label)`` is called before each run.  Returns the runs' count.
    """
    from .estimate import estimate
    from .fit import fit_log
    from .simulate import simulate
    from .solvers.base import SolverSettings

    runs = precompile_runs()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        models = {}
        for basis, harmonics in (("separable", (1, 5)), ("full", (1, 5))):
            raster = tmp / f"raster_{basis}.parquet"
            simulate("kawato3", raster, trajectory="raster", rate_hz=200, duration_s=20, seed=1, basis=basis)
            models[basis] = tmp / f"model_{basis}.json"
            fit_log(raster, basis, harmonics).model.save(models[basis])
        run = tmp / "run.parquet"
        simulate("kawato3", run, trajectory="zigzag", rate_hz=800, duration_s=0.25, seed=2)
        for i, (basis, solver, kw) in enumerate(runs):
            if progress is not None:
                progress(i, len(runs), f"{solver} {basis} " + " ".join(f"{k}={v}" for k, v in kw.items()))
            estimate(run, models[basis], tmp / "out.parquet", solver, SolverSettings(**kw))
        _absolute(models)
    return len(runs)


def _absolute(models):
    """``estimate --absolute``'s refinement kernel, for each basis: a model without maps has
    the same argument types as one with them (maps are arrays of size 0)."""
    import numpy as np

    from .absolute import _refine
    from .field.model import load_model

    for path in models.values():
        m = load_model(path)
        n_ch = len(m.channels)
        starts = np.zeros((1, 3))
        for dof in (2, 3):
            _refine(
                np.zeros(n_ch),
                np.ones(n_ch),
                np.ones(n_ch, bool),
                starts,
                dof,
                m.arrays(),
                np.empty((1, 3)),
                np.empty(1),
            )


def main():
    t0 = time.perf_counter()

    def progress(i, n, label):
        print(
            f"\rprecompiling magpipe's kernels: {i + 1}/{n} {label:<40} {time.perf_counter() - t0:5.0f} s",
            end="",
            file=sys.stderr,
            flush=True,
        )

    compile_bytecode()
    n = precompile(progress)
    done = f"precompiled magpipe's kernels: {n} runs in {time.perf_counter() - t0:.0f} s"
    print(f"\r{done:<80}", file=sys.stderr)


if __name__ == "__main__":
    main()
