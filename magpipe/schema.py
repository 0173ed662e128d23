"""Validation of on-disk JSON documents against the shipped JSON Schemas.

A document that passed is remembered by a digest of its text and its schema's
(``$MAGPIPE_CACHE_DIR`` or ``~/.cache/magpipe``, folder ``valid/``): the same model read
again by the next of a Makefile's hundred ``estimate`` runs skips jsonschema, its import
(~0.15 s) and the walk over a mapped model's arrays (~0.07 s). A changed byte or schema
is a new digest, validated afresh; a document that failed is never remembered.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from pathlib import Path

from .cachedir import cache_dir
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


@functools.cache
def _schema_bytes(name):
    return (_DIR / f"{name}.schema.json").read_bytes()


def _digest(name, text):
    """The digest of a document's text (bytes) under schema ``name``."""
    h = hashlib.blake2b(_schema_bytes(name), digest_size=20)
    h.update(b"\0")
    h.update(text)
    return h.hexdigest()


def _valid_dir():
    return cache_dir() / "valid"


def _known_valid(key):
    try:
        return (_valid_dir() / key).is_file()
    except OSError:
        return False


def _remember_valid(key):
    """Mark ``key`` valid (an empty file); a cache that cannot be written is no error."""
    try:
        folder = _valid_dir()
        folder.mkdir(parents=True, exist_ok=True)
        (folder / key).touch()
    except OSError:
        pass


def validate(doc, name, path, *, text=None):
    """Check ``doc`` against schema ``name``; raise FormatError naming ``path`` and the field.

    Besides the schema, every number must be finite: JSON as Python writes it may hold
    ``NaN`` or ``Infinity``, which no schema type rules out.  ``text``, the document's
    bytes as read, keys the record of documents that passed (the module's docstring);
    without it the document's canonical JSON does.
    """
    try:
        raw = text if text is not None else json.dumps(doc, sort_keys=True, allow_nan=True).encode()
    except (TypeError, ValueError, RecursionError):
        raw = None  # not JSON-able as it stands: the schema will say why
    key = None if raw is None else _digest(name, raw)
    if key is not None and _known_valid(key):
        return doc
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
    if key is not None:
        _remember_valid(key)
    return doc


def read_json(path, name):
    """Read a JSON file and validate it against schema ``name``."""
    try:
        with open(path, "rb") as fh:
            text = fh.read()
        doc = json.loads(text.decode("utf-8"))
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
    return validate(doc, name, path, text=text)
