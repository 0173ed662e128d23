"""Decoders of MCAP message data, one per encoding: JSON, ROS 2 CDR, ROS 1, protobuf.

Each gives the numeric field paths of a message (:meth:`paths`, for finding what a name means
and listing what exists) and the columns of chosen paths over a batch of messages
(:meth:`columns`: float64 or the field's integer type; NaN where a message lacks the field).

- ``cdr`` with a ``ros2msg`` or ``ros2idl`` schema, ``ros1`` with ``ros1msg``: by byte layout
  (:mod:`magpipe.io.cdr`), vectorized over messages of the same layout.
- ``json``: the batch parsed at once by pyarrow's JSON reader; a batch it cannot read as
  numbers (strings, bad JSON, a null time) goes through ``json.loads`` message by message,
  which names the message and field.
- ``protobuf``: mcap-protobuf-support's classes, message by message.

:func:`decoder_for` gives None for an encoding none of them reads.
"""

from __future__ import annotations

import io
import json

import numpy as np

from ..errors import FormatError
from . import cdr
from .field_path import format_path
from .ros_schema import parse_schema

__all__ = ["decoder_for", "JsonDecoder", "LayoutDecoder", "ProtobufDecoder", "MISSING"]

MISSING = object()
_SCHEMAS = {"cdr": ("ros2msg", "ros2idl"), "ros1": ("ros1msg",), "protobuf": ("protobuf",)}


def decoder_for(encoding, schema):
    """The decoder of messages in ``encoding`` with ``schema`` (a Schema record or None)."""
    enc = (encoding or "").lower()
    sch = getattr(schema, "encoding", "") or ""
    if enc == "json":
        return JsonDecoder()
    if enc in _SCHEMAS and sch in _SCHEMAS[enc]:
        if enc == "protobuf":
            return ProtobufDecoder(schema)
        return LayoutDecoder(parse_schema(schema.name, sch, schema.data), ros1=enc == "ros1")
    return None


class LayoutDecoder:
    """CDR or ROS 1 messages by byte layout."""

    def __init__(self, schema, ros1=False):
        self.schema, self.ros1 = schema, ros1

    def paths(self, data):
        lay = cdr.walk(self.schema, data, self.ros1)
        found = [(off, p, "number") for p, (off, _) in lay.scalars.items()]
        found += [(off, p, "string") for p, off in lay.strings.items()]
        for p, (off, _, n) in lay.arrays.items():
            found += [(off, (*p, i), "number") for i in range(n)] if n else [(off, p, "empty")]
        return {p: kind for _, p, kind in sorted(found, key=lambda f: f[0])}  # in message order

    def columns(self, batch, paths):
        return cdr.decode(self.schema, batch, paths, self.ros1)


def _get(obj, path):
    for step in path:
        try:
            obj = obj[step] if isinstance(obj, dict | list) else getattr(obj, step)
        except (KeyError, IndexError, TypeError, AttributeError):
            return MISSING
    return obj


class _ObjectDecoder:
    """Messages decoded one by one into objects, their fields read by path."""

    def load(self, data):
        raise NotImplementedError

    def flatten(self, obj, prefix, out):
        raise NotImplementedError

    def paths(self, data):
        out = {}
        self.flatten(self.load(data), (), out)
        return out


def _leaf_kind(v):
    if isinstance(v, bool | int | float):
        return "number"
    return "string" if isinstance(v, str | bytes) else "other"


class ProtobufDecoder(_ObjectDecoder):
    """Protobuf messages through the classes mcap-protobuf-support builds from the schema."""

    def __init__(self, schema):
        from mcap_protobuf.decoder import DecoderFactory

        try:
            self._decode = DecoderFactory().decoder_for("protobuf", schema)
        except Exception as exc:
            raise FormatError(f"protobuf schema {schema.name} does not load ({str(exc)[:100]})") from None

    def load(self, data, i=0):
        try:
            return self._decode(bytes(data))
        except Exception as exc:
            raise FormatError(f"message {i + 1} is not protobuf of its schema ({str(exc)[:80]})") from None

    def flatten(self, obj, prefix, out):
        fields = getattr(getattr(obj, "DESCRIPTOR", None), "fields", None)
        if fields is None:
            if isinstance(obj, list | tuple) or type(obj).__name__.startswith("Repeated"):
                if not len(obj):
                    out[prefix] = "empty"
                for i, v in enumerate(obj):
                    self.flatten(v, (*prefix, i), out)
            else:
                out[prefix] = _leaf_kind(obj)
            return
        for f in fields:
            self.flatten(getattr(obj, f.name), (*prefix, f.name), out)

    def columns(self, batch, paths):
        cols = [np.full(len(batch), np.nan) for _ in paths]
        for i, data in enumerate(batch.datas()):
            obj = self.load(data, i)
            for j, p in enumerate(paths):
                v = _get_proto(obj, p)
                if v is not MISSING:
                    cols[j][i] = v
        return cols


def _get_proto(obj, path):
    for step in path:
        try:
            obj = obj[step] if isinstance(step, int) else getattr(obj, step)
        except (IndexError, AttributeError, TypeError):
            return MISSING
    return obj if isinstance(obj, int | float) else MISSING


class JsonDecoder(_ObjectDecoder):
    """JSON objects: numbers or null, nested objects and arrays reached by path."""

    def load(self, data, i=0):
        try:
            doc = json.loads(bytes(data))
        except (ValueError, RecursionError) as exc:
            raise _RowError(i, f"message is not JSON ({_clip(str(exc), 60)})") from None
        if not isinstance(doc, dict):
            raise _RowError(i, f"expected a JSON object per message; got {type(doc).__name__}")
        return doc

    def flatten(self, obj, prefix, out):
        items = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            path = (*prefix, k)
            if isinstance(v, dict | list) and v:
                self.flatten(v, path, out)
            elif isinstance(v, dict | list):
                out.setdefault(path, "empty")
            else:
                out.setdefault(path, "number" if v is None else _leaf_kind(v))

    def columns(self, batch, paths, required=()):
        """Columns at ``paths``; the paths in ``required`` must be numbers in every message."""
        fast = _json_fast(batch, paths, required)
        return fast if fast is not None else self._slow(batch, paths, required)

    def _slow(self, batch, paths, required):
        cols = [np.full(len(batch), np.nan) for _ in paths]
        optional = [p not in required for p in paths]
        n_optional = sum(optional)
        for i, data in enumerate(batch.datas()):
            doc = self.load(data, i)
            absent = 0
            for j, p in enumerate(paths):
                v = doc.get(p[0], MISSING) if len(p) == 1 else _get(doc, p)
                cls = v.__class__
                if cls is float or cls is int:
                    try:
                        cols[j][i] = v
                    except OverflowError:
                        raise _RowError(i, "number too large for float64", p) from None
                elif v is None or v is MISSING:
                    if not optional[j]:
                        what = "null" if v is None else "missing"
                        raise _RowError(i, f"the time field {format_path(p)} is {what}", p)
                    absent += v is MISSING
                else:
                    raise _RowError(i, f"expected a number or null; got {_clip(json.dumps(v))}", p)
            if n_optional and absent == n_optional:
                raise _RowError(i, "none", None)
        return cols


class _RowError(FormatError):
    """A message of a batch that does not decode; the source adds file, row and topic."""

    def __init__(self, index, message, path=None):
        super().__init__(message)
        self.index, self.path_steps = index, path


def _json_fast(batch, paths, required):
    """The columns through pyarrow's JSON reader; None when the batch needs the slow path."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.json as pj

    n = len(batch)
    blob = batch.joined(b"\n")
    if blob.count(b"\n") != n - 1:
        return None  # a message spans lines
    try:
        table = pj.read_json(
            io.BytesIO(blob), read_options=pj.ReadOptions(use_threads=False, block_size=len(blob) + 1)
        )
    except (pa.ArrowException, ValueError):
        return None
    if table.num_rows != n:
        return None
    cols = []
    for p in paths:
        arr = table.column(p[0]) if p[0] in table.column_names else None
        if arr is None:
            col = np.full(n, np.nan)
        else:
            try:
                arr = arr.combine_chunks()
                for step in p[1:]:
                    if isinstance(step, int) and pa.types.is_list(arr.type):
                        if pc.min(pc.list_value_length(arr)).as_py() in (None,) or (
                            pc.min(pc.list_value_length(arr)).as_py() <= step
                        ):
                            return None
                        arr = pc.list_element(arr, step)
                    elif isinstance(step, str) and pa.types.is_struct(arr.type):
                        if arr.type.get_field_index(step) < 0:
                            return None
                        arr = pc.struct_field(arr, step)
                    else:
                        return None
            except (pa.ArrowException, ValueError, KeyError):
                return None
            t = arr.type
            if not (pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_null(t)):
                return None
            col = arr.to_numpy(zero_copy_only=False).astype(np.float64)
        if p in required and np.isnan(col).any():
            return None
        cols.append(col)
    optional = [c for p, c in zip(paths, cols, strict=True) if p not in required]
    if optional and np.isnan(np.column_stack(optional)).all(axis=1).any():
        return None  # a message with none of the fields: the slow path tells null from absent
    return cols


def _clip(text, n=40):
    return text if len(text) <= n else text[: n - 3] + "..."
