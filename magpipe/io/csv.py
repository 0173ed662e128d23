"""Raw CSV Hall logs: sniff the dialect, stream numeric columns in batches.

A raw CSV is UTF-8 text with a header row naming its columns, then one sample
per line.  The delimiter (``,`` ``;`` tab, or runs of spaces) is sniffed from the
first lines; with ``;``, tab or spaces a decimal comma (``0,5``) is recognised
too.  Cells are parsed by Arrow (correctly rounded, so a float written with
``repr`` reads back bit for bit).  An empty cell, ``NaN``, ``NA``, ``N/A``,
``null`` or ``None`` is a missing value (NaN); spaces around a number are
allowed.  Blank lines, and lines whose cells are all empty, are skipped (a line
of spaces is refused as a ragged row).

Numbering, as a user counts: **row N is the N-th line after the header, i.e.
line N+1 of the file** (a skipped blank line still counts).  Errors name the
file, the row, the line and the column::

    log.csv row 1042, column A_x: expected a number or an empty cell; got 'abc' (line 1043)

:class:`CsvSource` is one of ingest's sources: ``names``, then
``batches(wanted)`` yielding ``(rows, columns)`` where ``rows`` is an int64
array of row numbers and ``columns`` maps each wanted name to float64 values.
"""

from __future__ import annotations

import codecs
import contextlib
import csv as _csv
import io
import re

import numpy as np

from ..errors import FormatError, InputError

__all__ = ["CsvSource", "sniff", "to_float", "NULL_VALUES"]

NULL_VALUES = ["", "NA", "N/A", "n/a", "na", "null", "NULL", "Null", "None", "none", "#N/A"]
BLOCK_BYTES = 1 << 20  # Arrow block: ~40 MB of Arrow memory; bigger is no faster
MAX_LINE_BYTES = BLOCK_BYTES  # a longer line is refused (Arrow could not parse it either)
_SAMPLE_LINES = 50
_DELIMS = (",", ";", "\t")
_DEC_COMMA = re.compile(r"^[+-]?\d*,\d+(?:[eE][+-]?\d+)?$")
_DEC_POINT = re.compile(r"^[+-]?(?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?$")
_ARROW_CELL = re.compile(r"In CSV column #(\d+): Row #(\d+)")
_ARROW_ROW = re.compile(r"Row #(\d+): Expected (\d+) columns, got (\d+):")


def _clip(text, n=40):
    return text if len(text) <= n else text[: n - 3] + "..."


def _decode_head(head, eof, label):
    """Return the text of the first bytes, refusing binary data with a clear message.

    Only the header must decode here; a bad byte further on is reported by the
    reader with its row and column (and only if that column is used).
    """
    nul = head.find(b"\x00")
    if nul >= 0:
        line = head.count(b"\n", 0, nul) + 1
        raise FormatError(
            f"binary data, not CSV text (a NUL byte on line {line}); expected a CSV, Parquet or MCAP file",
            path=label,
        )
    end = min((i for i in (head.find(b"\n"), head.find(b"\r")) if i >= 0), default=len(head))
    try:
        codecs.getincrementaldecoder("utf-8")().decode(head[:end], final=eof or end < len(head))
    except UnicodeDecodeError as exc:
        raise FormatError(
            f"not UTF-8 text (byte 0x{head[exc.start]:02x} at offset {exc.start}"
            "); expected a CSV, Parquet or MCAP file",
            path=label,
        ) from None
    text = head.decode("utf-8", errors="replace")
    return text[1:] if text.startswith("\ufeff") else text


def _split(line, delim):
    if delim is None:
        return line.split()
    try:
        return next(_csv.reader([line], delimiter=delim), [])
    except _csv.Error:
        return line.split(delim)


def sniff(head, eof, label="<csv>"):
    """Return ``(delimiter, decimal_comma, names)`` from the first bytes of a CSV.

    ``delimiter`` is ``None`` for runs of whitespace.  Raises FormatError for
    binary data, an empty file, a missing header or duplicate column names.
    """
    text = _decode_head(head, eof, label)
    lines = re.split(r"\r\n|\r|\n", text)
    if not eof:
        if len(lines) < 2:
            raise FormatError(f"no line break in the first {len(head)} bytes; not a CSV file", path=label)
        lines.pop()  # a partial line
    if not text.strip():
        raise FormatError("empty file; expected a CSV header row, or a Parquet or MCAP file", path=label)
    header = lines[0]
    if not header.strip():
        raise FormatError("line 1 is blank; expected a header row naming the columns", path=label)
    sample = [ln for ln in lines[1 : _SAMPLE_LINES + 1] if ln.strip()]

    best, best_score = None, (-1.0, 0)
    for d in _DELIMS:
        n = len(_split(header, d))
        if n < 2:
            continue
        fit = sum(len(_split(ln, d)) == n for ln in sample) / len(sample) if sample else 1.0
        if (fit, n) > best_score:
            best, best_score = d, (fit, n)
    n_ws = len(header.split())
    if n_ws >= 2 and best_score[0] < 1.0:
        fit = sum(len(ln.split()) == n_ws for ln in sample) / len(sample) if sample else 1.0
        if fit > best_score[0]:
            best, best_score = None, (fit, n_ws)
    delim = best if best_score[0] >= 0 else ","  # one column: let the caller complain

    names = [c.strip() for c in _split(header, delim)]
    if names and all(_is_number(c) for c in names):
        raise FormatError(
            f"line 1 must be a header row naming the columns (e.g. t_s,A_x,...); "
            f"got numbers: {_clip(header)!r}",
            path=label,
        )
    names = [c or f"(column {i + 1})" for i, c in enumerate(names)]
    seen = set()
    for c in names:
        if c in seen:
            raise FormatError(f"duplicate column name {c!r} in the header (line 1)", path=label, column=c)
        seen.add(c)

    decimal_comma = False
    if delim != ",":
        cells = [c.strip() for ln in sample for c in _split(ln, delim)]
        decimal_comma = any(_DEC_COMMA.match(c) for c in cells) and not any(
            _DEC_POINT.match(c) for c in cells
        )
    return delim, decimal_comma, names


def _is_number(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def _cast(arr):
    import pyarrow as pa
    import pyarrow.compute as pc

    return pc.cast(arr, pa.float64())


def to_float(arr, rows, column, label, decimal_comma=False, line_offset=None):
    """Return float64 values (NaN for nulls) of an Arrow string array.

    A cell that is not a number raises InputError naming ``label``, the row
    (``rows[i]``) and ``column``; ``line_offset`` adds ``(line L)`` with L = row + offset.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    original = arr
    if decimal_comma:
        arr = pc.replace_substring(arr, ",", ".")
    try:
        out = _cast(arr)
    except pa.ArrowInvalid:
        arr = pc.utf8_trim_whitespace(arr)
        arr = pc.if_else(pc.is_in(arr, value_set=pa.array(NULL_VALUES)), None, arr)
        try:
            out = _cast(arr)
        except pa.ArrowInvalid:
            i = _first_bad(arr)
            row = int(rows[i])
            where = f" (line {row + line_offset})" if line_offset is not None else ""
            raise InputError(
                f"expected a number or an empty cell; got {_clip(original[i].as_py())!r}{where}",
                path=label,
                row=row,
                column=column,
            ) from None
    return out.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)


def _as_int(arr):
    """int64 values of an Arrow string array of integers (epoch nanoseconds stay exact), or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    try:
        out = pc.cast(pc.utf8_trim_whitespace(arr), pa.int64())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return None if out.null_count else out.to_numpy(zero_copy_only=False)


def _first_bad(arr):
    """Index of the first cell Arrow cannot cast to float64 (bisection; error path only)."""
    import pyarrow as pa

    lo, hi = 0, len(arr)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        try:
            _cast(arr.slice(lo, mid - lo))
            lo = mid
        except pa.ArrowInvalid:
            hi = mid
    return lo


class _SpacesToTabs(io.RawIOBase):
    """A binary stream that rewrites runs of whitespace as one tab, trimming line ends."""

    def __init__(self, raw, label):
        self._raw, self._label = raw, label
        self._carry, self._out, self._pos, self._eof = b"", b"", 0, False

    def readable(self):
        return True

    def readinto(self, buf):
        while self._pos >= len(self._out) and not self._eof:
            data = self._raw.read(1 << 20)
            if not data:
                self._eof, text, self._carry = True, self._carry, b""
            else:
                data = self._carry + data
                cut = data.rfind(b"\n") + 1
                if cut == 0:
                    if len(data) > MAX_LINE_BYTES:
                        raise FormatError(
                            f"a line longer than {MAX_LINE_BYTES >> 20} MiB; not a CSV file?",
                            path=self._label,
                        )
                    self._carry = data
                    continue
                text, self._carry = data[:cut], data[cut:]
            # split/join is ~10x faster than re.sub here
            self._out = b"\n".join(b"\t".join(ln.split()) for ln in text.split(b"\n"))
            self._pos = 0
        n = min(len(buf), len(self._out) - self._pos)
        buf[:n] = self._out[self._pos : self._pos + n]
        self._pos += n
        return n


class CsvSource:
    """A raw CSV log opened for streaming.

    Parameters
    ----------
    label : str
        File name used in messages (``<stdin>`` for standard input).
    source : str or binary file object
        A path (read natively by Arrow) or a stream positioned at the file's start.
    head : bytes
        The first bytes of the file (up to 64 KiB), for sniffing.
    eof : bool
        Whether ``head`` is the whole file.
    """

    format = "csv"

    def __init__(self, label, source, head, eof):
        self.label = label
        self._source = source
        self._delim, self._decimal_comma, self.names = sniff(head, eof, label)
        self._header_only = eof and len(re.split(rb"\r\n|\r|\n", head.strip(b"\r\n"))) < 2
        self.blank_rows = 0

    @property
    def notes(self):
        """Lines for the summary: what was skipped."""
        n = self.blank_rows
        return (f"skipped {n} blank line{'s' if n != 1 else ''}",) if n else ()

    def where(self, row):
        """Text locating row ``row`` in the file, for messages."""
        return f" (line {row + 1})"

    def native_unit(self, name):
        return None

    def _arrow_error(self, exc):
        # No invalid_row_handler: pyarrow decodes the row text for it as strict UTF-8 and
        # reports a failure as an "unraisable" exception.  Its messages carry the file
        # line when parsing single-threaded, so read the facts from them.
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        m = _ARROW_ROW.search(msg)
        if m:
            line, expected, got = (int(g) for g in m.groups())
            column = self.names[got] if got < min(expected, len(self.names)) else None
            spaces = ": only spaces" if not msg[m.end() :].strip() else ""
            return FormatError(
                f"expected {expected} fields like the header; got {got} (line {line}{spaces})",
                path=self.label,
                row=line - 1,
                column=column,
            )
        m = _ARROW_CELL.search(msg)
        if m and "UTF8" in msg:
            col, line = int(m.group(1)), int(m.group(2))
            return FormatError(
                f"not UTF-8 text (line {line}); a CSV file must be UTF-8",
                path=self.label,
                row=line - 1,
                column=self.names[col] if col < len(self.names) else None,
            )
        if "straddl" in msg:
            return FormatError(
                f"a line longer than {BLOCK_BYTES >> 20} MiB; not a CSV file?", path=self.label
            )
        return FormatError(f"unreadable CSV ({msg[:100]})", path=self.label)

    def batches(self, wanted, batch_rows=None, required=()):
        """Yield ``(rows, {name: float64 array})`` for the columns ``wanted``.

        Arrow's blocks set the batch size (``batch_rows`` is for the caller to regroup).
        """
        wanted = list(dict.fromkeys(wanted))
        if self._header_only:
            return
        with contextlib.ExitStack() as stack:
            src = self._source
            if self._delim is None:
                if isinstance(src, str):
                    src = stack.enter_context(open(src, "rb"))
                src = _SpacesToTabs(src, self.label)
            yield from self._read(src, wanted, required)

    def _read(self, src, wanted, required=()):
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.csv as pcsv

        ropt = pcsv.ReadOptions(
            use_threads=False, block_size=BLOCK_BYTES, column_names=self.names, skip_rows=1
        )
        # blank lines stay rows (all null, dropped below) so that row N is line N+1
        popt = pcsv.ParseOptions(delimiter=self._delim or "\t", ignore_empty_lines=False)
        copt = pcsv.ConvertOptions(
            include_columns=wanted,
            column_types={c: pa.string() for c in wanted},
            null_values=NULL_VALUES,
            strings_can_be_null=True,
            quoted_strings_can_be_null=True,
        )
        done = 0
        try:
            reader = pcsv.open_csv(src, read_options=ropt, parse_options=popt, convert_options=copt)
            for batch in reader:
                n = batch.num_rows
                if n == 0:
                    continue
                rows = np.arange(done + 1, done + n + 1, dtype=np.int64)
                done += n
                arrays = [batch.column(c) for c in wanted]
                if arrays and min(a.null_count for a in arrays) > 0:
                    # lines whose cells are all empty (blank lines): no sample, skip
                    blank = np.ones(n, dtype=bool)
                    for a in arrays:
                        blank &= a.is_null().to_numpy(zero_copy_only=False)
                    if blank.any():
                        keep = pa.array(~blank)
                        arrays = [pc.filter(a, keep) for a in arrays]
                        rows = rows[~blank]
                        self.blank_rows += int(blank.sum())
                cols = {
                    c: (_as_int(a) if c in required else None) for c, a in zip(wanted, arrays, strict=True)
                }
                cols = {
                    c: to_float(a, rows, c, self.label, self._decimal_comma, 1)
                    if cols[c] is None
                    else cols[c]
                    for c, a in zip(wanted, arrays, strict=True)
                }
                yield rows, cols
        except (pa.ArrowException, OSError) as exc:
            raise self._arrow_error(exc) from None
