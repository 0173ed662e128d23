"""Raw Parquet Hall logs: any Parquet file with numeric columns, read in batches with pyarrow.

Integers, floats and decimals are read as numbers, strings parsed as numbers (as CSV cells), a
timestamp or duration time column in its own unit; nulls are missing readings.
"""

from __future__ import annotations

import numpy as np

from ..errors import FormatError, InputError
from .csv import to_float

__all__ = ["ParquetSource", "first_line"]


class ParquetSource:
    """A raw Parquet file with numeric columns, read in batches with pyarrow."""

    format = "parquet"

    def __init__(self, label, source):
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.label = label
        try:
            self._pf = pq.ParquetFile(source)
            schema = self._pf.schema_arrow
        except (pa.ArrowException, OSError, ValueError, TypeError, IndexError) as exc:
            raise FormatError(f"not a readable Parquet file ({first_line(exc)})", path=label) from None
        self.names = list(schema.names)
        self._types = {f.name: f.type for f in schema}

    def where(self, row):
        return ""

    def native_unit(self, name):
        import pyarrow as pa

        t = self._types.get(name)
        if t is not None and (pa.types.is_timestamp(t) or pa.types.is_duration(t)):
            return t.unit
        return None

    def _check_type(self, name):
        import pyarrow as pa

        t = self._types[name]
        if pa.types.is_dictionary(t):
            t = t.value_type
        if (
            pa.types.is_integer(t)
            or pa.types.is_floating(t)
            or pa.types.is_decimal(t)
            or pa.types.is_timestamp(t)
            or pa.types.is_duration(t)
            or pa.types.is_string(t)
            or pa.types.is_large_string(t)
        ):
            return
        raise FormatError(f"expected a numeric column; got {t}", path=self.label, column=name)

    def _convert(self, arr, rows, name):
        import pyarrow as pa
        import pyarrow.compute as pc

        if pa.types.is_dictionary(arr.type):
            arr = arr.dictionary_decode()
        t = arr.type
        if pa.types.is_string(t) or pa.types.is_large_string(t):
            return to_float(arr, rows, name, self.label)
        if pa.types.is_timestamp(t) or pa.types.is_duration(t):
            arr = pc.cast(arr, pa.int64())
        elif not pa.types.is_integer(arr.type):
            arr = pc.cast(arr, pa.float64())
        return arr.to_numpy(zero_copy_only=False)  # ints stay ints (time precision); nulls NaN

    def batches(self, wanted, batch_rows=65536, required=()):
        import pyarrow as pa

        wanted = list(dict.fromkeys(wanted))
        for name in wanted:
            self._check_type(name)
        done = 0
        try:
            for batch in self._pf.iter_batches(batch_size=batch_rows, columns=wanted):
                n = batch.num_rows
                rows = np.arange(done + 1, done + n + 1, dtype=np.int64)
                by_name = dict(zip(batch.schema.names, batch.columns, strict=True))
                cols = {c: self._convert(by_name[c], rows, c) for c in wanted}
                done += n
                yield rows, cols
        except (pa.ArrowException, OSError, ValueError, TypeError, IndexError, KeyError) as exc:
            if isinstance(exc, InputError):
                raise
            raise FormatError(f"damaged Parquet data ({first_line(exc)})", path=self.label) from None


def first_line(exc):
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if len(text) <= 100 else text[:97] + "..."
