"""Parquet tables with a magpipe metadata document in the Arrow schema.

Every Parquet file magpipe writes carries ``magpipe`` in its schema metadata: a
JSON document with ``format`` (e.g. ``magpipe.log/1``) and what that format needs
(the layout for a log, the solver settings for a trajectory).  Writing goes
through a temp file beside the target and ``os.replace``.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from ..atomic import atomic_path
from ..errors import FormatError

__all__ = ["TableWriter", "write_table", "open_table", "read_meta", "read_columns"]

META_KEY = b"magpipe"
FOOTER_KEY = b"magpipe.footer"


def _schema(columns, meta):
    import pyarrow as pa

    fields = []
    for name, arr in columns.items():
        arr = np.asarray(arr)
        if arr.dtype == bool:
            typ = pa.bool_()
        elif np.issubdtype(arr.dtype, np.integer):
            typ = pa.int64()
        else:
            typ = pa.float64()
        fields.append(pa.field(name, typ))
    return pa.schema(fields, metadata={META_KEY: json.dumps(meta).encode()})


def _arrow(values, typ):
    """An Arrow array of a numpy column, from its buffer where the kinds match (``pa.array``
    imports pandas: 0.4 s of a short run's start)."""
    import pyarrow as pa

    arr = np.asarray(values)
    if pa.types.is_boolean(typ) and arr.dtype == bool:
        bits = np.packbits(arr, bitorder="little")
        return pa.Array.from_buffers(typ, len(arr), [None, pa.py_buffer(bits)])
    kind = "i" if pa.types.is_integer(typ) else "f"
    if arr.ndim == 1 and arr.dtype.kind == kind:
        data = np.ascontiguousarray(arr, dtype=np.int64 if kind == "i" else np.float64)
        return pa.Array.from_buffers(typ, len(data), [None, pa.py_buffer(data)])
    return pa.array(arr, type=typ)


class TableWriter:
    """Stream batches of columns into a Parquet file, atomically.

    Use as a context manager; ``write(columns)`` takes a dict of equal-length
    1-D arrays (the same names every time).  The file appears only on success.
    """

    def __init__(self, path, meta, compression="zstd"):
        self.path = path
        self.meta = meta
        self.compression = compression
        self._writer = None
        self._ctx = None
        self.rows = 0
        self.footer = {}  # metadata known only at the end (stats), merged on read

    def __enter__(self):
        self._ctx = atomic_path(self.path, suffix=".parquet")
        self._tmp = self._ctx.__enter__()
        return self

    def write(self, columns):
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._writer is None:
            self._schema = _schema(columns, self.meta)
            # dictionary pages only where values repeat (flags, counts): measured floats never
            # do, and trying costs 4x the write (48k rows x 10 float columns: 125 -> 29 ms)
            coded = [f.name for f in self._schema if not pa.types.is_floating(f.type)]
            self._writer = pq.ParquetWriter(
                str(self._tmp), self._schema, compression=self.compression, use_dictionary=coded
            )
        arrays = [_arrow(columns[f.name], f.type) for f in self._schema]
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self._schema))
        self.rows += len(arrays[0]) if arrays else 0

    def set_meta(self, **updates):
        """Update the metadata document before the first write."""
        if self._writer is not None:
            raise RuntimeError("metadata is fixed once the first batch is written")
        self.meta = {**self.meta, **updates}

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None and self._writer is None:
                raise FormatError("nothing to write: no rows", path=self.path)
            if self._writer is not None:
                if self.footer and exc_type is None:
                    self._writer.add_key_value_metadata({FOOTER_KEY: json.dumps(self.footer)})
                self._writer.close()
        except BaseException:
            self._ctx.__exit__(*sys.exc_info())
            raise
        return self._ctx.__exit__(exc_type, exc, tb)


def write_table(path, columns, meta):
    """Write columns (dict of 1-D arrays) with metadata ``meta`` to Parquet atomically."""
    with TableWriter(path, meta) as w:
        w.write(columns)


def open_table(path, expected_format=None):
    """Open a Parquet file; return (ParquetFile, meta dict). Raise FormatError when damaged."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if str(path) == "-":
        raise FormatError("Parquet cannot be read from a pipe here; give a file", path=path)
    try:
        # no pre-buffering: it keeps whole row groups around and memory grows with the file
        pf = pq.ParquetFile(str(path), pre_buffer=False, buffer_size=1 << 22)
    except FileNotFoundError:
        raise FormatError("no such file", path=path) from None
    except IsADirectoryError:
        raise FormatError("is a folder, expected a Parquet file", path=path) from None
    except (pa.ArrowInvalid, pa.ArrowException, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FormatError(f"not a readable Parquet file ({msg})", path=path) from None
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    meta = {}
    if raw is not None:
        try:
            meta = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise FormatError("damaged magpipe metadata in the Parquet footer", path=path) from None
        if not isinstance(meta, dict):
            raise FormatError("damaged magpipe metadata in the Parquet footer: not a JSON object", path=path)
    raw_footer = (pf.metadata.metadata or {}).get(FOOTER_KEY)
    if raw_footer is not None:
        try:
            footer = json.loads(raw_footer)
            meta.update(footer if isinstance(footer, dict) else {})
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise FormatError("damaged magpipe metadata in the Parquet footer", path=path) from None
    if expected_format is not None:
        got = meta.get("format")
        fmts = (expected_format,) if isinstance(expected_format, str) else tuple(expected_format)
        if got not in fmts:
            got = got or "a Parquet file without magpipe metadata"
            raise FormatError(f"expected a {' or '.join(fmts)} file; got {got}", path=path)
    return pf, meta


def read_meta(path, expected_format=None):
    """Return the metadata document of a magpipe Parquet file."""
    return open_table(path, expected_format)[1]


def _numpy(col):
    """A writable numpy copy of a null-free primitive Arrow array, from its data buffer
    (pyarrow's ``to_numpy`` imports pandas: 0.4 s of a short run's start)."""
    import pyarrow as pa

    t = col.type
    kind = "f" if pa.types.is_floating(t) else "i" if pa.types.is_signed_integer(t) else "u"
    dtype = np.dtype(f"{kind}{t.bit_width // 8}")
    data = np.frombuffer(col.buffers()[1], dtype=dtype, count=len(col) + col.offset)
    return data[col.offset :].copy()


def _bools(col):
    """A numpy bool copy of a null-free Arrow boolean array, from its bit-packed buffer
    (``pyarrow.compute``'s cast costs a short run 25 ms of imports)."""
    bits = np.frombuffer(col.buffers()[1], dtype=np.uint8)
    return np.unpackbits(bits, count=len(col) + col.offset, bitorder="little")[col.offset :].astype(bool)


def iter_batches(pf, columns, path, batch_rows=1 << 20):
    """Yield dicts of float/int/bool numpy arrays, ``batch_rows`` rows at a time."""
    import pyarrow as pa

    names = set(pf.schema_arrow.names)
    missing = [c for c in columns if c not in names]
    if missing:
        raise FormatError(f"missing column {missing[0]}", path=path, column=missing[0])
    try:
        for batch in pf.iter_batches(batch_size=batch_rows, columns=list(columns), use_threads=False):
            out = {}
            for name, col in zip(batch.schema.names, batch.columns, strict=True):
                t = col.type
                if pa.types.is_boolean(t) and col.null_count == 0:
                    out[name] = _bools(col)
                elif pa.types.is_boolean(t):  # nulls read as their slots' bits, as before
                    import pyarrow.compute as pc

                    out[name] = _numpy(pc.cast(col, pa.uint8(), safe=False)).astype(bool)
                elif pa.types.is_integer(t) and col.null_count == 0:
                    out[name] = _numpy(col)
                elif pa.types.is_floating(t) and col.null_count == 0:
                    out[name] = _numpy(col).astype(np.float64, copy=False)
                elif pa.types.is_integer(t) or pa.types.is_floating(t):  # nulls read as NaN
                    out[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
                else:
                    raise FormatError(f"expected a numeric column; got {t}", path=path, column=name)
            yield out
    except (pa.ArrowInvalid, pa.ArrowException, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FormatError(f"damaged Parquet data ({msg})", path=path) from None


def read_columns(path, columns, expected_format=None):
    """Read whole columns; return (dict of arrays, meta)."""
    pf, meta = open_table(path, expected_format)
    parts = list(iter_batches(pf, columns, path))
    if not parts:
        return {c: np.empty(0) for c in columns}, meta
    return {c: np.concatenate([p[c] for p in parts]) for c in columns}, meta
