"""The CLI as users meet it: real files, exit codes, exact error text."""

import json
import os
import subprocess
import sys

import click
import pytest

from magpipe.cli import main


@pytest.fixture
def run(cli):
    return cli


def test_every_command_and_option_has_help(run):
    res = run("--help")
    assert res.exit_code == 0
    assert set(main.commands) == {
        "ingest", "simulate", "fit", "estimate", "unwrap", "calibrate", "apply-cal", "report",
        "layout-check", "batch",
    }  # fmt: skip
    for name, cmd in main.commands.items():
        assert cmd.help and cmd.help.strip(), name
        assert f"\n  {name} " in res.output, name  # listed, with its help
        r = run(name, "--help")
        assert r.exit_code == 0 and r.output.startswith(f"Usage: main {name} "), name
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.help and p.help.strip(), f"{name} {p.opts[0]} has no help text"
                assert p.opts[-1] in r.output, f"{name} {p.opts[-1]}"


def test_help_is_fast_and_imports_nothing_heavy():
    code = (
        "import sys, magpipe.cli; "
        "print(sorted(m for m in ('numpy', 'scipy', 'pyarrow', 'pandas', 'numba') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_estimate_loads_no_scipy_linalg_nor_pandas(run, tmp_path):
    """A small estimate's start-up: numba's BLAS check is served by the one extension module
    (magpipe.field.jit), not all of scipy.linalg; pandas stays out; the result is the same."""
    log, model = tmp_path / "z.parquet", tmp_path / "m.json"
    assert run("simulate", "--duration", 1, "--seed", 2, "-o", log).exit_code == 0
    assert run("fit", log, "-o", model).exit_code == 0
    outs = {}
    for how in ("preload", "plain"):
        outs[how] = tmp_path / f"{how}.parquet"
        code = (
            "import sys\n"
            + ("import scipy.linalg\n" if how == "plain" else "")
            + "from magpipe.cli import main\n"
            + f"main(['estimate', {str(log)!r}, '--model', {str(model)!r}, '--solver', 'ukf', "
            + f"'-o', {str(outs[how])!r}], standalone_mode=False)\n"
            + "import numba.np.arraymath as am\n"
            + "print(sorted(m for m in ('scipy.linalg', 'pandas') if m in sys.modules), am._HAVE_BLAS)\n"
        )
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        want = "['scipy.linalg'] True" if how == "plain" else "[] True"
        assert res.stdout.strip() == want, res.stderr
    import pyarrow.parquet as pq

    assert pq.read_table(outs["preload"]).equals(pq.read_table(outs["plain"]))


def test_cached_kernels_load_without_numbas_compiler_registries(run, tmp_path):
    """A run whose kernels are all cached initializes numba's runtime only
    (magpipe.field.jit.light_cache_load): none of the typing and lowering registries a
    compile needs is imported, and the result is the one of numba's own cache load."""
    log, model = tmp_path / "z.parquet", tmp_path / "m.json"
    assert run("simulate", "--duration", 1, "--seed", 3, "-o", log).exit_code == 0
    assert run("fit", log, "-o", model).exit_code == 0
    registries = ("numba.np.arraymath", "numba.np.linalg", "numba.typed.typeddict", "numba.cpython.setobj")
    outs = {}
    for how in ("warm", "light", "numba"):  # the first run fills any cache entry missing
        outs[how] = tmp_path / f"{how}.parquet"
        code = (
            "import sys\n"
            + "import magpipe.field.jit as jit, numba.core.caching as caching\n"
            + ("caching.Cache.load_overload = jit.NUMBA_LOAD_OVERLOAD\n" if how == "numba" else "")
            + "from magpipe.cli import main\n"
            + f"main(['estimate', {str(log)!r}, '--model', {str(model)!r}, '--solver', 'nls', "
            + f"'-o', {str(outs[how])!r}], standalone_mode=False)\n"
            + f"print(sorted(m for m in {registries!r} if m in sys.modules))\n"
        )
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        if how == "light":
            assert res.stdout.strip() == "[]", res.stderr
        if how == "numba":
            assert res.stdout.strip() == str(sorted(registries)), res.stderr
    import pyarrow.parquet as pq

    assert pq.read_table(outs["light"]).equals(pq.read_table(outs["numba"]))


def test_precompile_writes_magpipes_bytecode_where_python_would_not():
    """``make install``'s precompile step writes a .pyc for every magpipe module even with
    PYTHONDONTWRITEBYTECODE set (Python then never writes them, and each start compiled the
    modules from source), and Python then loads them instead of the source."""
    import importlib.util
    from pathlib import Path

    import magpipe

    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    code = "from magpipe.precompile import compile_bytecode; assert compile_bytecode()"
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    sources = sorted(Path(magpipe.__file__).parent.rglob("*.py"))
    assert len(sources) > 50
    for src in sources:
        pyc = Path(importlib.util.cache_from_source(str(src)))
        assert pyc.exists() and pyc.stat().st_mtime >= src.stat().st_mtime, src
    # a fresh interpreter says it imports magpipe.estimate from that bytecode
    out = subprocess.run(
        [sys.executable, "-v", "-c", "import magpipe.estimate"], env=env, capture_output=True, text=True
    )
    used = f"{importlib.util.cache_from_source(str(Path(magpipe.__file__).parent / 'estimate.py'))} matches"
    assert used in out.stderr


def test_cached_kernels_load_their_bitcode_only_to_link(tmp_path):
    """A cached kernel's bitcode is parsed only when something links against it
    (magpipe.field.jit.lazy_shared_bitcode): the first load lists its symbols, the next uses
    the list; a kernel compiled later that calls it still links and runs."""
    (tmp_path / "lazymod.py").write_text(
        "from numba import njit\n\n@njit(cache=True)\ndef f(x):\n    return 2.0 * x + 1.0\n"
    )
    env = {**os.environ, "MAGPIPE_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}
    code = (
        "import magpipe.field.jit\n"
        "from numba import njit\n"
        "import lazymod\n"
        "print(lazymod.f(3.0))\n"
        "lib = lazymod.f.overloads[lazymod.f.signatures[0]].library\n"
        "print(getattr(lib, '_magpipe_bitcode', None) is not None)\n"
        "g = njit(lambda x: lazymod.f(x) + 1.0)\n"
        "print(g(3.0), getattr(lib, '_magpipe_bitcode', None) is not None)\n"
    )
    outs = []
    for _ in range(3):  # compiled, loaded by numba (symbols listed), loaded lazily
        cmd = [sys.executable, "-c", code]
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        outs.append(res.stdout.split())
    assert outs[0] == ["7.0", "False", "8.0", "False"]
    assert outs[1] == ["7.0", "False", "8.0", "False"]
    assert outs[2] == ["7.0", "True", "8.0", "False"]  # parsed to link g, not before
    assert len(list((tmp_path / "cache" / "numba-symbols").iterdir())) == 1


def test_version(run):
    res = run("--version")
    assert res.exit_code == 0 and "magpipe, version" in res.output


def test_simulate_fit_estimate_unwrap_pipeline(run, tmp_path):
    log, model, traj = tmp_path / "z.parquet", tmp_path / "m.json", tmp_path / "t.parquet"
    r = run("simulate", "--trajectory", "zigzag", "--duration", 8, "--seed", 3, "-o", log)
    assert r.exit_code == 0, r.output
    r = run("fit", log, "-o", model)
    assert r.exit_code == 0, r.output
    assert "residual rms per channel" in r.stdout
    doc = json.loads(model.read_text())
    assert set(doc["fit"]["residual_rms_v"]) == {"A_x", "A_y", "B_x", "B_y", "C_x", "C_y"}
    for solver in ("nls", "glsdc"):
        r = run("estimate", log, "--model", model, "--solver", solver, "-o", traj)
        assert r.exit_code == 0, r.output
        assert "samples/s" in r.stderr
    r = run("unwrap", traj, "-o", tmp_path / "u.parquet")
    assert r.exit_code == 0 and "0 ambiguous jumps in x" in r.stderr


def test_errors_are_one_line_exit_1_and_leave_nothing(run, tmp_path):
    r = run("fit", tmp_path / "missing.parquet", "-o", tmp_path / "m.json")
    assert r.exit_code == 1
    assert r.stderr == f"Error: {tmp_path / 'missing.parquet'}: no such file\n"
    assert list(tmp_path.iterdir()) == []


def test_output_may_not_overwrite_input(run, tmp_path):
    log = tmp_path / "z.parquet"
    run("simulate", "--duration", 1, "-o", log)
    before = log.read_bytes()
    r = run("unwrap", log, "--pitch-mm", 50.8, "-o", log)
    assert r.exit_code == 1 and "would overwrite the input" in r.stderr
    assert log.read_bytes() == before


def test_usage_error_is_exit_2(run):
    assert run("estimate").exit_code == 2
    assert run("simulate", "--harmonics", "x", "-o", "a.parquet").exit_code == 2


def test_damaged_log_gives_one_line(run, tmp_path):
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"PAR1 this is not parquet")
    r = run("fit", bad, "-o", tmp_path / "m.json")
    assert r.exit_code == 1
    assert r.stderr.startswith(f"Error: {bad}: not a readable Parquet file")
    assert r.stderr.count("\n") == 1
    assert not (tmp_path / "m.json").exists()


def test_every_public_name_resolves():
    import magpipe

    for name in magpipe.__all__:
        assert getattr(magpipe, name) is not None, name
    import magpipe.fit  # noqa: F401  a submodule import must not shadow an API name

    assert callable(magpipe.fit_log)
