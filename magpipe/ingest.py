"""Ingest a raw Hall log (CSV, Parquet or MCAP) into the canonical log (``magpipe.log/1``).

The format comes from the file's first bytes: ``PAR1`` is Parquet, ``\\x89MCAP0\\r\\n``
is MCAP, anything else is CSV text (:mod:`magpipe.io.csv` describes the dialects).  A raw
Parquet file is any Parquet file with numeric columns (integers, floats, decimals; a timestamp
or duration time column is read in its own unit).  MCAP messages may be JSON, ROS 2 CDR, ROS 1
or protobuf, the readings on one topic and the reference on others (interpolated to the
readings' times); fields are reached by path, ``A_x=/hall:data[0]``
(:mod:`magpipe.io.mcap_raw`).  ``-`` reads standard input.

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

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .atomic import check_not_input
from .errors import InputError
from .io.log import REFERENCE, LogWriter
from .io.parquet_raw import first_line
from .io.raw_open import open_source
from .io.timing import TIME_NAMES, TIME_UNITS, Timing, epoch_offset, seconds, shift
from .layout import load_layout

__all__ = ["ingest", "IngestResult", "TIME_NAMES", "TIME_UNITS"]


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
    max_ref_gap_ms=None,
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
    time_col : str or list of str, optional
        The time column; default ``t_s``, ``t``, ``time`` or ``timestamp``.  MCAP: a field
        path, ``TOPIC:FIELD`` for one topic (one per topic), a stamp (``header.stamp``: ``sec``
        + ``nanosec``) or ``log_time``; default those names, else the log time.
    time_unit : {"s", "ms", "us", "ns"}
        Unit of the time column.
    scale : float
        Factor applied to every channel reading (``0.001`` for mV), not to time
        or reference columns.
    batch_rows : int
        Rows per batch: memory stays bounded however long the log.
    topic : str, optional
        MCAP only: the topic of the readings (default: the one whose fields are named like the
        layout's channels, or the topic a mapping names: ``A_x=/hall:data[0]``).
    max_ref_gap_ms : float, optional
        MCAP, a reference on another topic: a sample farther than this from a reference
        message gets NaN reference (counted in the notes); default two sample intervals of the
        slower topic.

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
    time_cols = [] if time_col is None else [time_col] if isinstance(time_col, str) else list(time_col)
    if "t_s" in explicit:
        mapped = explicit.pop("t_s")
        if time_cols and time_cols != [mapped]:
            raise InputError(f"--time-col {time_cols[0]} and --map t_s={mapped} disagree; give one")
        time_cols = [mapped]
    gap_s = _check_gap(max_ref_gap_ms)
    check_not_input(output, [raw])
    with open_source(raw, topic) as src:
        if src.format == "mcap":
            src.max_ref_gap_s = gap_s
            plan = _Plan(*src.plan(layout, explicit, time_cols, unit))
        else:
            if len(time_cols) > 1:
                raise InputError(f"--time-col given {len(time_cols)} times; one time column, please")
            plan = _plan(src, layout, explicit, time_cols[0] if time_cols else None)
        return _run(src, plan, layout, output, unit, scale, batch_rows, topic)


def _check_gap(max_ref_gap_ms):
    if max_ref_gap_ms is None:
        return None
    try:
        value = float(max_ref_gap_ms)
    except (TypeError, ValueError):
        value = math.nan
    if not value > 0 or math.isnan(value):
        raise InputError(f"--max-ref-gap-ms: expected a positive number; got {max_ref_gap_ms!r}")
    return value / 1e3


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


# -- which source column feeds which output column -------------------------------------------


@dataclass
class _Plan:
    time: str  # source column of time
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
    noun = "columns"  # MCAP sources plan for themselves (topics, field paths)
    listing = ", ".join(names)
    listing = f"the {noun} are {listing if len(listing) <= 160 else listing[:157] + '...'}"

    if time_col is not None:
        time = _find(str(time_col), names)
        if time is None:
            raise InputError(
                f"no time {noun[:-1]} {time_col} (--time-col); {listing}",
                path=src.label,
                column=str(time_col),
            )
    else:
        time = next((c for c in (_find(n, names) for n in TIME_NAMES) if c), None)
        if time is None:
            raise InputError(
                f"no time {noun[:-1]}: expected one of {', '.join(TIME_NAMES)} "
                f"(or give --time-col); {listing}",
                path=src.label,
            )

    def mapped(name):  # the column --map NAME=... names: it must exist
        col = _find(explicit[name], names)
        if col is None:
            raise InputError(
                f"no {noun[:-1]} {explicit[name]} (from --map {name}={explicit[name]}); {listing}",
                path=src.label,
                column=explicit[name],
            )
        return col

    channels = []
    for ch in layout.channels:
        if ch in explicit:
            col = mapped(ch)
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
            reference[ref] = mapped(ref)
        else:
            col = _find(ref, names)
            if col is not None and col not in channels and col != time:
                reference[ref] = col
    return _Plan(time, time, channels, reference)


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
    topic = getattr(src, "readings_topic", topic)  # MCAP: the topic the readings came from
    if topic is not None:
        source_meta["topic"] = topic
    nan_counts = np.zeros(len(layout.channels), dtype=np.int64)
    last_t, last_raw, t_first, rows_done = -np.inf, None, math.nan, 0
    offset, timing = None, Timing()
    batches = src.batches(plan.wanted, batch_rows, required=(plan.time,))
    try:
        # Parquet encoding releases the GIL: write batch k while batch k+1 is parsed.
        with LogWriter(output, layout, meta={"source": source_meta}) as writer, ThreadPoolExecutor(1) as pool:
            pending = None
            for rows, cols in _rebatch(batches, batch_rows):
                traw = cols[plan.time]
                if not rows_done:
                    offset = epoch_offset(traw, div)
                    if offset is not None:
                        source_meta["time"]["epoch_offset_s"] = offset
                        writer.set_meta(epoch_offset_s=offset, source=source_meta)
                t = seconds(shift(traw, offset, div), div)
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
            f"cannot write the output ({exc.strerror or first_line(exc)})", path=output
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
