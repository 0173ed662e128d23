"""Ingest a raw Hall log (CSV, Parquet or MCAP) into the canonical log (``magpipe.log/1``).

The format comes from the file's first bytes: ``PAR1`` is Parquet, ``\\x89MCAP0\\r\\n``
is MCAP, anything else is CSV text (:mod:`magpipe.io.csv` describes the dialects,
:mod:`magpipe.io.mcap_raw` and ``schemas/ingest-mcap.schema.json`` the accepted
MCAP messages).  A raw Parquet file is any Parquet file with numeric columns
(integers, floats, decimals; a timestamp or duration time column is read in
its own unit).  ``-`` reads standard input.

Columns: time from ``time_col``, else the first of ``t_s``, ``t``, ``time``,
``timestamp`` (for MCAP, else the message log time); one column per channel of
the layout, looked up by the channel's name unless ``mapping`` names another
(``{"A_x": "ch0"}``); the reference columns ``x_mm``, ``y_mm``, ``theta_rad`` and
``z_mm`` when present (mappable too).  Names match exactly, else ignoring case,
else as the last part of a dotted name (``hall.A_x``).  Readings are multiplied
by ``scale``; time is converted from ``time_unit`` to seconds and must be finite
and strictly increasing (checked on the float64 seconds written, so across
batches too).  Channel and reference values must be finite or missing; missing
(empty, NaN) readings are counted per channel.

Every problem is a :class:`~magpipe.errors.MagpipeError` with one line naming the
file, the row (the N-th data row; for CSV also the file line) and the column,
and the output appears only when the whole input was good (temp file + rename).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .atomic import check_not_input
from .errors import FormatError, InputError
from .io.csv import CsvSource, to_float
from .io.log import REFERENCE, LogWriter
from .io.mcap_raw import LOG_TIME, MAGIC, McapSource
from .layout import load_layout

__all__ = ["ingest", "IngestResult", "TIME_NAMES", "TIME_UNITS"]

TIME_NAMES = ("t_s", "t", "time", "timestamp")
TIME_UNITS = {"s": 1, "ms": 10**3, "us": 10**6, "µs": 10**6, "μs": 10**6, "ns": 10**9}
_HEAD_BYTES = 1 << 16
_COMPRESSED = {
    b"\x1f\x8b": ("gzip", "gunzip -c"),
    b"\x28\xb5\x2f\xfd": ("zstd", "zstd -dc"),
    b"\xfd7zXZ\x00": ("xz", "xz -dc"),
    b"BZh": ("bzip2", "bzip2 -dc"),
}


@dataclass(frozen=True)
class IngestResult:
    """What :func:`ingest` wrote.

    Attributes
    ----------
    output : str
        The log file written.
    source_format : str
        ``"csv"``, ``"parquet"`` or ``"mcap"``.
    rows : int
        Samples written.
    channels, reference : tuple of str
        The channel columns (layout order) and the reference columns written.
    nan_counts : dict
        Channel name -> number of empty/NaN readings.
    source : str
        The input as named in messages (``<stdin>`` for standard input).
    t_first_s, t_last_s : float
        First and last time written (s; relative to ``epoch_offset_s`` when there is one).
    columns : dict
        Output column -> source column (or field) it came from.
    notes : tuple of str
        Anything else worth a line (blank lines skipped, other MCAP messages skipped).
    epoch_offset_s : int or None
        Whole seconds subtracted from the time column (epoch timestamps), kept in the log's
        metadata as ``epoch_offset_s``; None when the times were already small.
    interval_s, jitter_s, max_gap_s : float
        Median sample interval, rms deviation of the other intervals from it (gaps left out)
        and the largest interval (s).
    n_gaps : int
        Intervals longer than 2 median intervals.
    """

    output: str
    source_format: str
    rows: int
    channels: tuple[str, ...]
    reference: tuple[str, ...]
    nan_counts: dict
    source: str = ""
    t_first_s: float = math.nan
    t_last_s: float = math.nan
    columns: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    epoch_offset_s: int | None = None
    interval_s: float = math.nan
    jitter_s: float = math.nan
    max_gap_s: float = math.nan
    n_gaps: int = 0

    @property
    def duration_s(self):
        return self.t_last_s - self.t_first_s if self.rows else math.nan

    def summary(self):
        """A few lines saying what was read and written, for the CLI to print."""
        span = f"{self.duration_s:.6g} s"
        if self.rows > 1 and self.t_last_s > self.t_first_s:
            span += f" at {(self.rows - 1) / (self.t_last_s - self.t_first_s):.6g} Hz"
        span += f" (t_s {self.t_first_s:.6g} to {self.t_last_s:.6g} s)"
        ref = ", ".join(self.reference) or "none"
        rows = f"{self.rows} row{'s' if self.rows != 1 else ''}"
        lines = [
            f"ingested {rows} of {self.source or 'input'} ({self.source_format}) into {self.output}: {span}",
            f"channels {', '.join(self.channels)}; reference {ref}",
        ]
        missing = {c: n for c, n in self.nan_counts.items() if n}
        if missing:
            lines.append(
                "empty/NaN readings: "
                + ", ".join(f"{c} {n}" + (" (all)" if n == self.rows else "") for c, n in missing.items())
            )
        else:
            lines.append("empty/NaN readings: none")
        if self.epoch_offset_s is not None:
            import datetime

            when = datetime.datetime.fromtimestamp(self.epoch_offset_s, datetime.UTC)
            lines.append(
                f"t_s is relative to epoch {self.epoch_offset_s} s ({when:%Y-%m-%dT%H:%M:%SZ} if Unix "
                "time), kept in the log's metadata as epoch_offset_s"
            )
        if self.rows > 2 and math.isfinite(self.interval_s):
            ms = 1e3
            lines.append(
                f"timing: interval {ms * self.interval_s:.6g} ms (median), jitter "
                f"{ms * self.jitter_s:.3g} ms rms, largest gap {ms * self.max_gap_s:.6g} ms, "
                f"{self.n_gaps} gap{'s' if self.n_gaps != 1 else ''} over 2 intervals"
            )
        lines.extend(self.notes)
        return "\n".join(lines)


def ingest(
    raw,
    layout,
    output,
    *,
    mapping=None,
    time_col=None,
    time_unit="s",
    scale=1.0,
    batch_rows=200_000,
    topic=None,
):
    """Read a raw Hall log and write it as a canonical log; return an :class:`IngestResult`.

    Parameters
    ----------
    raw : str or path
        A CSV, Parquet or MCAP file, or ``-`` for standard input.
    layout : Layout, str or path
        The sensor layout (a :class:`~magpipe.layout.Layout`, a JSON file or a built-in name).
    output : str or path
        The log file to write (``-``: standard output).  Never the input.
    mapping : dict or iterable of "NAME=COLUMN", optional
        Channel or reference name (or ``t_s``) -> source column or field.
    time_col : str, optional
        The time column; default ``t_s``, ``t``, ``time`` or ``timestamp``.
    time_unit : {"s", "ms", "us", "ns"}
        Unit of the time column.
    scale : float
        Factor applied to every channel reading (``0.001`` for mV), not to time
        or reference columns.
    batch_rows : int
        Rows per batch: memory stays bounded however long the log.
    topic : str, optional
        MCAP only: read the messages of this topic only.

    Raises
    ------
    InputError, FormatError
        One line naming the file, row and column; no output file is left behind.
    """
    unit = _check_unit(time_unit)
    scale = _check_scale(scale)
    batch_rows = _check_batch_rows(batch_rows)
    layout = load_layout(layout)
    explicit = _parse_mapping(mapping, layout)
    if "t_s" in explicit:
        mapped = explicit.pop("t_s")
        if time_col is not None and str(time_col) != mapped:
            raise InputError(f"--time-col {time_col} and --map t_s={mapped} disagree; give one")
        time_col = mapped
    check_not_input(output, [raw])
    with _open_source(raw, topic) as src:
        plan = _plan(src, layout, explicit, time_col)
        return _run(src, plan, layout, output, unit, scale, batch_rows, topic)


# -- options ---------------------------------------------------------------------------------


def _check_unit(time_unit):
    unit = str(time_unit).strip()
    if unit not in TIME_UNITS:
        raise InputError(f"--time-unit: expected one of s, ms, us, ns; got {time_unit!r}")
    return "us" if unit in ("µs", "μs") else unit


def _check_scale(scale):
    try:
        value = float(scale)
    except (TypeError, ValueError):
        raise InputError(f"--scale: expected a number; got {scale!r}") from None
    if not math.isfinite(value) or value == 0:
        raise InputError(f"--scale: expected a finite non-zero number; got {scale!r}")
    return value


def _check_batch_rows(batch_rows):
    try:
        n = int(batch_rows)
    except (TypeError, ValueError):
        n = 0
    if n < 1 or n != batch_rows:
        raise InputError(f"batch_rows: expected a positive integer; got {batch_rows!r}")
    return n


def _parse_mapping(mapping, layout):
    """Return {target: source} from a dict or "NAME=COLUMN" strings, checking the targets."""
    if not mapping:
        return {}
    if isinstance(mapping, dict):
        items = list(mapping.items())
    else:
        items = []
        for m in [mapping] if isinstance(mapping, str) else mapping:
            if not isinstance(m, str) or "=" not in m:
                raise InputError(f"--map: expected NAME=COLUMN (e.g. A_x=ch0); got {m!r}")
            items.append(tuple(m.split("=", 1)))
    valid = (*layout.channels, *REFERENCE, "t_s")
    out = {}
    for key, value in items:
        key, value = str(key).strip(), str(value).strip()
        if key not in valid:
            raise InputError(
                f"--map {key}={value}: {key} is neither a channel of layout "
                f"{layout.name} ({', '.join(layout.channels)}) nor a reference "
                f"column ({', '.join(REFERENCE)}) nor t_s"
            )
        if not value:
            raise InputError(f"--map {key}=: give the source column after '='")
        if out.get(key, value) != value:
            raise InputError(f"--map {key}: mapped twice ({out[key]} and {value})")
        out[key] = value
    return out


# -- opening the input -----------------------------------------------------------------------


class _Prefixed(io.RawIOBase):
    """A stream that replays the bytes already read for sniffing, then the rest."""

    def __init__(self, head, rest):
        self._head, self._rest = memoryview(head), rest

    def readable(self):
        return True

    def readinto(self, buf):
        if self._head.nbytes:
            n = min(len(buf), self._head.nbytes)
            buf[:n] = self._head[:n]
            self._head = self._head[n:]
            return n
        data = self._rest.read(len(buf))
        buf[: len(data)] = data
        return len(data)


def _read_head(stream, label):
    parts, have = [], 0
    while have < _HEAD_BYTES:
        try:
            chunk = stream.read(_HEAD_BYTES - have)
        except OSError as exc:
            raise InputError(f"cannot read ({exc.strerror or exc})", path=label) from None
        if isinstance(chunk, str):
            raise InputError("expected a binary stream, got text", path=label)
        if not chunk:
            break
        parts.append(chunk)
        have += len(chunk)
    return b"".join(parts)


def _stdin():
    stream = getattr(sys.stdin, "buffer", None) or sys.stdin
    if stream is None:
        raise InputError("no standard input", path="<stdin>")
    try:
        tty = sys.stdin.isatty()
    except (AttributeError, ValueError, OSError):
        tty = False
    if tty:
        raise InputError("standard input is a terminal; pipe a log in or give its path", path="<stdin>")
    return stream


@contextlib.contextmanager
def _open_source(raw, topic):
    """Yield the source (CSV, Parquet or MCAP) that ``raw``'s first bytes announce."""
    label = "<stdin>" if str(raw) == "-" else str(raw)
    with contextlib.ExitStack() as stack:
        if label == "<stdin>":
            stream, size, path = _stdin(), None, None
        else:
            try:
                stream = stack.enter_context(open(raw, "rb"))  # noqa: SIM115
            except FileNotFoundError:
                raise FormatError("no such file", path=label) from None
            except IsADirectoryError:
                raise FormatError("is a folder; expected a CSV, Parquet or MCAP file", path=label) from None
            except OSError as exc:
                raise InputError(f"cannot read ({exc.strerror or exc})", path=label) from None
            seekable = stream.seekable()
            size = os.fstat(stream.fileno()).st_size if seekable else None
            path = str(raw) if seekable else None
        head = _read_head(stream, label)
        eof = len(head) < _HEAD_BYTES
        rest = stream if path is None else None  # a pipe: replay the head, then the rest
        if head.startswith(b"PAR1"):
            if rest is not None:
                spool = stack.enter_context(tempfile.TemporaryFile())  # Parquet needs seeks
                try:
                    spool.write(head)
                    shutil.copyfileobj(rest, spool, 1 << 20)
                    spool.seek(0)
                except OSError as exc:
                    raise InputError(
                        f"cannot buffer standard input in a temp file ({exc.strerror or exc})", path=label
                    ) from None
            yield _ParquetSource(label, path or spool)
        elif head.startswith(MAGIC):
            if rest is None:
                stream.seek(0)
            else:
                stream = io.BufferedReader(_Prefixed(head, rest), 1 << 20)
            yield McapSource(label, stream, size, topic)
        else:
            for magic, (name, cmd) in _COMPRESSED.items():
                if head.startswith(magic):
                    raise FormatError(
                        f"{name}-compressed; decompress it first, e.g. {cmd} FILE | magpipe ingest - ...",
                        path=label,
                    )
            if head.startswith(b"PK\x03\x04"):
                raise FormatError("a zip archive (or a spreadsheet); export it as CSV first", path=label)
            source = path or io.BufferedReader(_Prefixed(head, rest), 1 << 20)
            yield CsvSource(label, source, head, eof)


class _ParquetSource:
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
            raise FormatError(f"not a readable Parquet file ({_first_line(exc)})", path=label) from None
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
            raise FormatError(f"damaged Parquet data ({_first_line(exc)})", path=self.label) from None


def _first_line(exc):
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if len(text) <= 100 else text[:97] + "..."


# -- which source column feeds which output column -------------------------------------------


@dataclass
class _Plan:
    time: str  # source column of time (or LOG_TIME)
    time_name: str  # how messages call it
    channels: list  # source column per layout channel
    reference: dict  # reference name -> source column

    @property
    def wanted(self):
        return list(dict.fromkeys([self.time, *self.channels, *self.reference.values()]))


def _find(name, names):
    """The source column ``name`` means: exact, else ignoring case, else a dotted suffix."""
    if name in names:
        return name
    low = name.lower()
    for match in (
        [n for n in names if n.lower() == low],
        [n for n in names if n.lower().endswith("." + low)],
    ):
        if len(match) == 1:
            return match[0]
    return None


def _plan(src, layout, explicit, time_col):
    names = src.names
    noun = "fields" if src.format == "mcap" else "columns"
    listing = ", ".join(names)
    listing = f"the {noun} are {listing if len(listing) <= 160 else listing[:157] + '...'}"

    if time_col is not None:
        time = _find(str(time_col), names)
        if time is None and src.format == "mcap" and str(time_col) == "log_time":
            time = LOG_TIME
        if time is None:
            raise InputError(
                f"no time {noun[:-1]} {time_col} (--time-col); {listing}",
                path=src.label,
                column=str(time_col),
            )
    else:
        time = next((c for c in (_find(n, names) for n in TIME_NAMES) if c), None)
        if time is None and src.format == "mcap":
            time = LOG_TIME
        if time is None:
            raise InputError(
                f"no time {noun[:-1]}: expected one of {', '.join(TIME_NAMES)} "
                f"(or give --time-col); {listing}",
                path=src.label,
            )

    channels = []
    for ch in layout.channels:
        if ch in explicit:
            col = _find(explicit[ch], names)
            if col is None:
                raise InputError(
                    f"no {noun[:-1]} {explicit[ch]} (from --map {ch}={explicit[ch]}); {listing}",
                    path=src.label,
                    column=explicit[ch],
                )
        else:
            col = _find(ch, names)
            if col is None:
                raise InputError(
                    f"missing channel {noun[:-1]} {ch} (layout {layout.name}); "
                    f"{listing}; map one with --map {ch}={noun[:-1].upper()}",
                    path=src.label,
                    column=ch,
                )
        channels.append(col)

    reference = {}
    for ref in REFERENCE:
        if ref in explicit:
            col = _find(explicit[ref], names)
            if col is None:
                raise InputError(
                    f"no {noun[:-1]} {explicit[ref]} (from --map {ref}={explicit[ref]}); {listing}",
                    path=src.label,
                    column=explicit[ref],
                )
            reference[ref] = col
        else:
            col = _find(ref, names)
            if col is not None and col not in channels and col != time:
                reference[ref] = col
    return _Plan(time, "log_time" if time == LOG_TIME else time, channels, reference)


# -- the batch loop --------------------------------------------------------------------------


def _rebatch(batches, n):
    """Regroup ``(rows, columns)`` batches into batches of exactly ``n`` rows (the last fewer)."""
    rows_parts, col_parts, have = [], [], 0
    for rows, cols in batches:
        if not len(rows):
            continue
        rows_parts.append(rows)
        col_parts.append(cols)
        have += len(rows)
        while have >= n:
            rows, cols = _join(rows_parts, col_parts)
            yield rows[:n], {k: v[:n] for k, v in cols.items()}
            have -= n
            rows_parts, col_parts = ([rows[n:]], [{k: v[n:] for k, v in cols.items()}]) if have else ([], [])
    if have:
        yield _join(rows_parts, col_parts)


def _join(rows_parts, col_parts):
    if len(rows_parts) == 1:
        return rows_parts[0], col_parts[0]
    return (np.concatenate(rows_parts), {k: np.concatenate([c[k] for c in col_parts]) for k in col_parts[0]})


def _seconds(t, div):
    """Times in seconds (float64) from values in units of 1/div s; integers split exactly."""
    if t.dtype.kind in "iu":
        if div == 1:
            return t.astype(np.float64)
        q, r = np.divmod(t, div)
        return q.astype(np.float64) + r.astype(np.float64) / div
    t = t.astype(np.float64, copy=False)
    return t / div if div != 1 else t


EPOCH_MIN_S = 1e6  # a first time this large (11.6 days) is an epoch timestamp, not a run's clock


def _epoch_offset(traw, div):
    """Whole seconds to subtract from raw times (units 1/div s) whose first value is an epoch."""
    first = traw[0]
    if not np.isfinite(first) or abs(first) < EPOCH_MIN_S * div:
        return None
    if traw.dtype.kind in "iu":
        return int(first) // div
    return math.floor(float(first) / div)


def _shift(traw, offset, div):
    """Raw times minus ``offset`` seconds, exactly for integer times."""
    if not offset:
        return traw
    if traw.dtype.kind == "u":  # unsigned would wrap below the offset and pass the order check
        traw = traw.astype(np.int64) if traw.max() < 2**63 else traw.astype(np.float64)
    if traw.dtype.kind in "iu":
        return traw - np.int64(offset * div)
    return traw - float(offset) * div


class _Timing:
    """Streaming statistics of the sample intervals: median, jitter, gaps."""

    SETTLE = 1000  # intervals the median is taken over

    def __init__(self):
        self.buf, self.have = [], 0
        self.interval = None
        self.n_gaps = self.n_ok = 0
        self.max_gap = -math.inf
        self.sq = 0.0

    def add(self, dt):
        if self.interval is None:
            self.buf.append(dt)
            self.have += len(dt)
            if self.have >= self.SETTLE:
                self._settle()
        elif len(dt):
            self._count(dt)

    def _settle(self):
        d = np.concatenate(self.buf) if self.buf else np.empty(0)
        self.buf = []
        self.interval = float(np.median(d)) if len(d) else math.nan
        if len(d):
            self._count(d)

    def _count(self, dt):
        self.max_gap = max(self.max_gap, float(dt.max()))
        gap = dt > 2 * self.interval
        self.n_gaps += int(gap.sum())
        dev = dt[~gap] - self.interval
        self.sq += float(dev @ dev)
        self.n_ok += len(dev)

    def finish(self):
        if self.interval is None:
            self._settle()
        jitter = math.sqrt(self.sq / self.n_ok) if self.n_ok else math.nan
        return self.interval, jitter, (self.max_gap if self.n_ok or self.n_gaps else math.nan), self.n_gaps


def _num(v):
    return str(int(v)) if np.asarray(v).dtype.kind in "iu" else repr(float(v))


def _check_time(t, traw, rows, last_t, last_raw, name, src):
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        v = traw[i]
        msg = (
            f"{name} is empty; every sample needs a time"
            if np.isnan(v)
            else f"{name} must be finite; got {_num(v)}"
        )
        raise InputError(msg + src.where(int(rows[i])), path=src.label, row=int(rows[i]), column=name)
    bad = np.empty(len(t), dtype=bool)
    bad[0] = t[0] <= last_t
    np.less_equal(t[1:], t[:-1], out=bad[1:])
    if bad.any():
        i = int(np.argmax(bad))
        cur, prev = traw[i], (traw[i - 1] if i else last_raw)
        msg = f"{name} must increase; got {_num(cur)} after {_num(prev)}"
        if cur > prev:
            msg += " (equal once converted to float64 seconds)"
        raise InputError(msg + src.where(int(rows[i])), path=src.label, row=int(rows[i]), column=name)


def _check_finite(values, raw, rows, column, src, scale):
    bad = np.isinf(values)
    if bad.any():
        i = int(np.argmax(bad))
        got = _num(raw[i])
        msg = (
            f"expected a finite number or an empty cell; got {got}"
            if np.isinf(raw[i])
            else f"{got} times --scale {scale!r} overflows float64"
        )
        raise InputError(msg + src.where(int(rows[i])), path=src.label, row=int(rows[i]), column=column)


def _run(src, plan, layout, output, unit, scale, batch_rows, topic):
    unit = src.native_unit(plan.time) or unit
    div = TIME_UNITS[unit]
    columns = {
        "t_s": plan.time_name,
        **dict(zip(layout.channels, plan.channels, strict=True)),
        **plan.reference,
    }
    source_meta = {
        "file": src.label,
        "format": src.format,
        "layout": layout.name,
        "time": {"column": plan.time_name, "unit": unit},
        "columns": columns,
        "scale": scale,
    }
    if topic is not None:
        source_meta["topic"] = topic
    nan_counts = np.zeros(len(layout.channels), dtype=np.int64)
    last_t, last_raw, t_first, rows_done = -np.inf, None, math.nan, 0
    offset, timing = None, _Timing()
    batches = src.batches(plan.wanted, batch_rows, required=(plan.time,))
    try:
        # Parquet encoding releases the GIL: write batch k while batch k+1 is parsed.
        with LogWriter(output, layout, meta={"source": source_meta}) as writer, ThreadPoolExecutor(1) as pool:
            pending = None
            for rows, cols in _rebatch(batches, batch_rows):
                traw = cols[plan.time]
                if not rows_done:
                    offset = _epoch_offset(traw, div)
                    if offset is not None:
                        source_meta["time"]["epoch_offset_s"] = offset
                        writer.set_meta(epoch_offset_s=offset, source=source_meta)
                t = _seconds(_shift(traw, offset, div), div)
                _check_time(t, traw, rows, last_t, last_raw, plan.time_name, src)
                timing.add(np.diff(t) if not rows_done else np.diff(t, prepend=last_t))
                readings = np.empty((len(t), len(plan.channels)))
                for j, col in enumerate(plan.channels):
                    raw = cols[col]
                    readings[:, j] = raw * scale if scale != 1.0 else raw
                    _check_finite(readings[:, j], raw, rows, col, src, scale)
                reference = {}
                for ref, col in plan.reference.items():
                    reference[ref] = cols[col].astype(np.float64, copy=False)
                    _check_finite(reference[ref], cols[col], rows, col, src, 1.0)
                nan_counts += np.isnan(readings).sum(axis=0)
                if pending is not None:
                    pending.result()
                pending = pool.submit(writer.write_batch, t, readings, reference)
                if not rows_done:
                    t_first = float(t[0])
                rows_done += len(t)
                last_t, last_raw = t[-1], traw[-1]
            if pending is not None:
                pending.result()
            if not rows_done:
                raise InputError(
                    "no data rows" + (" after the header" if src.format == "csv" else ""), path=src.label
                )
    except BrokenPipeError:  # the reader of our stdout went away: the CLI ends quietly
        raise
    except OSError as exc:  # the reader turns its own OSErrors into FormatError: this is output
        raise InputError(
            f"cannot write the output ({exc.strerror or _first_line(exc)})", path=output
        ) from None
    finally:
        batches.close()
    notes = tuple(getattr(src, "notes", ()))
    interval, jitter, max_gap, n_gaps = timing.finish()
    return IngestResult(
        output=str(output),
        source_format=src.format,
        rows=rows_done,
        channels=tuple(layout.channels),
        reference=tuple(plan.reference),
        nan_counts={c: int(n) for c, n in zip(layout.channels, nan_counts, strict=True)},
        source=src.label,
        t_first_s=t_first,
        t_last_s=float(last_t) if rows_done else math.nan,
        columns=columns,
        notes=notes,
        epoch_offset_s=offset,
        interval_s=interval,
        jitter_s=jitter,
        max_gap_s=max_gap,
        n_gaps=n_gaps,
    )
