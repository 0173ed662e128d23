"""The house's layering, read from the sources (imports inside functions count too).

base (errors, flags, schema, layout, atomic) <- io/ <- field/ <- solvers/ <- the pipeline
steps <- cli/: a module imports only from its own layer or below, only cli/ imports click,
nothing imports cli/ but ``python -m magpipe``, and no modules import each other in a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "magpipe"
BASE = {
    "magpipe", "magpipe.errors", "magpipe.flags", "magpipe.schema", "magpipe.layout", "magpipe.atomic",
    "magpipe.cachedir",
}  # fmt: skip
LAYERS = ("io", "field", "solvers")  # bottom up, above the base


def _modules():
    mods = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = list(p.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


MODULES = _modules()


def _owner(name):
    """The magpipe module that ``name`` (a module or a name in one) is defined in."""
    while name not in MODULES:
        name = name.rpartition(".")[0]
    return name


def _imports(mod, path):
    """(magpipe modules, top-level packages outside magpipe) that ``mod`` imports anywhere."""
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    inner, outer = set(), set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                full = ".".join(base + ([node.module] if node.module else []))
            else:
                full = node.module
            # `from pkg import sub` imports the submodule sub
            names = [f"{full}.{a.name}" if f"{full}.{a.name}" in MODULES else full for a in node.names]
        else:
            continue
        for n in names:
            if n == "magpipe" or n.startswith("magpipe."):
                inner.add(_owner(n))
            else:
                outer.add(n.partition(".")[0])
    inner.discard(mod)
    return inner, outer


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _layer(mod):
    """0 the base, 1.. io, field, solvers, len(LAYERS) + 1 the steps, + 2 the CLI."""
    if mod in BASE:
        return 0
    parts = mod.split(".")
    if len(parts) > 1 and parts[1] in LAYERS:
        return 1 + LAYERS.index(parts[1])
    if len(parts) > 1 and parts[1] in ("cli", "__main__"):
        return len(LAYERS) + 2
    return len(LAYERS) + 1


def test_the_parser_sees_the_imports():
    inner, outer = GRAPH["magpipe.estimate"]
    assert {"magpipe.errors", "magpipe.solvers.base", "magpipe.atomic"} <= inner  # top and in functions
    assert "numpy" in outer and "pyarrow" in outer
    assert "magpipe.cli.options" in GRAPH["magpipe.cli.estimate"][0]  # relative, from a package


@pytest.mark.parametrize("layer", ["base", *LAYERS])
def test_lower_layers_import_nothing_above_them(layer):
    level = 0 if layer == "base" else 1 + LAYERS.index(layer)
    bad = [
        f"{m} imports {d}"
        for m, (inner, _) in GRAPH.items()
        if _layer(m) == level
        for d in sorted(inner)
        if _layer(d) > level
    ]
    assert not bad, "\n".join(bad)


def test_only_the_cli_uses_click_and_nothing_imports_the_cli():
    assert [m for m, (_, outer) in GRAPH.items() if "click" in outer and _layer(m) != len(LAYERS) + 2] == []
    assert [
        f"{m} imports {d}"
        for m, (inner, _) in GRAPH.items()
        if _layer(m) != len(LAYERS) + 2
        for d in inner
        if _layer(d) == len(LAYERS) + 2
    ] == []


def _cycles():
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(GRAPH[v][0]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert _cycles() == []
