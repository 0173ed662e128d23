"""Open a raw Hall log by its first bytes: Parquet, MCAP or CSV text; ``-`` is standard input.

A pipe is read through a replaying stream (the sniffed bytes, then the rest); Parquet, which
needs seeks, is spooled to a temp file first.  Compressed files and zip archives are refused
with the command that unpacks them.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import sys
import tempfile

from ..errors import FormatError, InputError
from .csv import CsvSource
from .mcap_raw import MAGIC, McapSource
from .parquet_raw import ParquetSource

__all__ = ["open_source"]

_HEAD_BYTES = 1 << 16
_COMPRESSED = {
    b"\x1f\x8b": ("gzip", "gunzip -c"),
    b"\x28\xb5\x2f\xfd": ("zstd", "zstd -dc"),
    b"\xfd7zXZ\x00": ("xz", "xz -dc"),
    b"BZh": ("bzip2", "bzip2 -dc"),
}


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
def open_source(raw, topic):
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
            yield ParquetSource(label, path or spool)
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
