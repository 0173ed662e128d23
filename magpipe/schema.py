"""Validation of on-disk JSON documents against the shipped JSON Schemas."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

from .errors import FormatError

__all__ = ["load_schema", "validate", "read_json"]

_DIR = Path(__file__).parent / "schemas"


@functools.cache
def load_schema(name):
    """Return the parsed JSON Schema ``schemas/<name>.schema.json``."""
    with open(_DIR / f"{name}.schema.json", encoding="utf-8") as fh:
        return json.load(fh)


def _where(error):
    return _join(error.absolute_path)


def _first_nonfinite(doc):
    """The path (list of keys) and value of the first NaN or infinite number in ``doc``, or None."""
    stack = [((), doc)]
    while stack:
        where, node = stack.pop()
        if isinstance(node, float) and not math.isfinite(node):
            return list(where), node
        if isinstance(node, dict):
            stack.extend(((*where, k), v) for k, v in reversed(list(node.items())))
        elif isinstance(node, list):
            stack.extend(((*where, i), v) for i, v in reversed(list(enumerate(node))))
    return None


def _join(parts):
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "top level"


def validate(doc, name, path):
    """Check ``doc`` against schema ``name``; raise FormatError naming ``path`` and the field.

    Besides the schema, every number must be finite: JSON as Python writes it may hold
    ``NaN`` or ``Infinity``, which no schema type rules out.
    """
    import jsonschema

    validator = jsonschema.Draft202012Validator(load_schema(name))
    try:
        errors = sorted(validator.iter_errors(doc), key=lambda e: list(map(str, e.absolute_path)))
    except RecursionError:
        raise FormatError("JSON nested too deeply", path=path) from None
    if errors:
        err = errors[0]
        raise FormatError(f"{_where(err)}: {err.message}", path=path)
    bad = _first_nonfinite(doc)
    if bad is not None:
        raise FormatError(f"{_join(bad[0])}: expected a finite number; got {bad[1]}", path=path)
    return doc


def read_json(path, name):
    """Read a JSON file and validate it against schema ``name``."""
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise FormatError("no such file", path=path) from None
    except UnicodeDecodeError:
        raise FormatError("not a UTF-8 JSON file", path=path) from None
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path=path
        ) from None
    except IsADirectoryError:
        raise FormatError("is a folder, expected a JSON file", path=path) from None
    except RecursionError:
        raise FormatError("JSON nested too deeply", path=path) from None
    return validate(doc, name, path)
