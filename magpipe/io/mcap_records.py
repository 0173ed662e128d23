"""MCAP records in file order, messages a chunk at a time, kept as offsets into the chunk.

The top-level records are read here (the data section's CRC and each chunk's checked, a
record longer than the file refused, message indexes skipped unparsed); the records inside a
chunk are split in one pass that keeps each message as (channel, log time, offset, size) into
the decompressed chunk.  A :class:`Batch` gathers one topic's messages over chunks and gives
them to a decoder as a byte matrix (fixed layouts), joined text (JSON) or one by one.
Whatever a damaged or truncated file makes the parser raise becomes one FormatError.
"""

from __future__ import annotations

import struct
import zlib
from io import BytesIO

import numpy as np

from ..errors import FormatError

__all__ = ["iter_records", "Messages", "Batch", "MAGIC"]

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")
_U64 = struct.Struct("<Q")
_WALK = 32  # records walked before their sizes are looked at for a period
_CHUNK = struct.Struct("<QQQII")
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 2, 3, 4, 5, 6, 15


class Messages:
    """Messages of one chunk: ``channel``, ``log_time`` (int64 ns), ``start``, ``size`` into ``raw``."""

    __slots__ = ("raw", "buf", "channel", "log_time", "start", "size")

    def __init__(self, raw, channel, log_time, start, size):
        self.raw, self.buf = raw, np.frombuffer(raw, dtype=np.uint8)
        self.channel, self.log_time, self.start, self.size = channel, log_time, start, size


class Batch:
    """Messages of one topic gathered from several chunks, in file order."""

    def __init__(self):
        self.parts = []  # (Messages, indices into it)
        self.n = 0
        self._flat = None

    def add(self, msgs, idx):
        if len(idx):
            self.parts.append((msgs, idx))
            self.n += len(idx)
            self._flat = None

    def __len__(self):
        return self.n

    @property
    def sizes(self):
        return np.concatenate([m.size[i] for m, i in self.parts]) if self.parts else np.empty(0, np.int64)

    @property
    def log_time(self):
        return np.concatenate([m.log_time[i] for m, i in self.parts]) if self.parts else np.empty(0, np.int64)

    def data(self, k):
        """The bytes of message ``k`` (0-based in the batch)."""
        for m, idx in self.parts:
            if k < len(idx):
                j = idx[k]
                return m.raw[m.start[j] : m.start[j] + m.size[j]]
            k -= len(idx)
        raise IndexError(k)

    def datas(self):
        for m, idx in self.parts:
            raw = m.raw
            for s, z in zip(m.start[idx].tolist(), m.size[idx].tolist(), strict=True):
                yield raw[s : s + z]

    def joined(self, sep):
        return sep.join(self.datas())

    def _joined(self):
        """The batch's chunks in one buffer, each message's start in it, and the messages
        grouped by the alignment of their start (computed once a batch)."""
        if self._flat is None:
            bufs, starts, base = [], [], 0
            for m, idx in self.parts:
                if not bufs or bufs[-1][0] is not m:
                    bufs.append((m, base))
                    base += len(m.raw)
                starts.append(m.start[idx] + bufs[-1][1])
            raw = b"".join(m.raw for m, _ in bufs) if len(bufs) > 1 else bufs[0][0].raw
            starts = np.concatenate(starts)
            order = np.argsort(starts % 8, kind="stable")
            bounds = np.searchsorted(starts[order] % 8, np.arange(9))
            self._flat = raw, starts, order, bounds
        return self._flat

    def column(self, rows, offset, dtype):
        """The value of ``dtype`` at byte ``offset`` of each message ``rows``: one gather a field.

        Values sit at any byte, so the messages are taken in groups of one alignment, each
        group read through a view of the buffer in ``dtype`` from that alignment on.
        """
        dtype = np.dtype(dtype)
        size = dtype.itemsize
        raw, starts, order, bounds = self._joined()
        every = len(rows) == self.n
        out = np.empty(len(rows), dtype=dtype)
        for g in range(8):
            sel = order[bounds[g] : bounds[g + 1]]
            if not every:
                sel = np.flatnonzero((starts[rows] % 8) == g)
            if not len(sel):
                continue
            r = (g + offset) % size
            view = np.frombuffer(raw, dtype=dtype, offset=r, count=(len(raw) - r) // size)
            at = (starts[sel] if every else starts[rows[sel]]) + offset
            out[sel] = view[(at - r) // size]
        return out


def _decompress(compression, data, size, crc):
    if compression == "zstd":
        import zstandard

        data = zstandard.decompress(data, size)
    elif compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(data)
    elif compression != "":
        raise FormatError(f"unknown chunk compression {compression!r}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch")
    return data


def _record_starts(data, buf):
    """Offsets of the records of a chunk: walked, and where lengths repeat, predicted and checked.

    Records of a fixed-layout log repeat with a short period (the same topics, the same
    sizes): after walking a few, the rest are predicted a period at a time and their length
    fields checked at once; from the first that differs, walking goes on.
    """
    end = len(data)
    pos = 0
    length_at = _U64.unpack_from
    out = []
    walk = _WALK
    while pos < end - 8:
        walked = []
        while pos < end - 8 and len(walked) < walk:
            walked.append(pos)
            pos += 9 + length_at(data, pos + 1)[0]
        out.append(np.array(walked, dtype=np.int64))
        if pos >= end - 8 or len(walked) < walk:
            break
        sizes = np.diff([*walked[-_WALK:], pos])
        period = next((p for p in range(1, _WALK // 2) if (sizes[p:] == sizes[:-p]).all()), None)
        if period is None:
            walk *= 4  # sizes that vary (JSON text): look again less often
            continue
        stride = int(sizes[-period:].sum())
        base = pos + np.concatenate([[0], np.cumsum(sizes[-period:])[:-1]])
        k = (end - pos) // stride
        if k < 1:
            continue
        pred = (base[None, :] + stride * np.arange(k)[:, None]).ravel()
        want = np.tile(sizes[-period:] - 9, k)
        got = buf[pred[:, None] + np.arange(1, 9)].copy().view("<u8").ravel()
        bad = np.flatnonzero(got != want.astype(np.uint64))
        good = int(bad[0]) if len(bad) else len(pred)
        out.append(pred[:good])
        pos = int(pred[good]) if good < len(pred) else int(pred[-1] + sizes[-1])
    if pos != end:
        raise ValueError("record runs past the end of its chunk")
    return np.concatenate(out) if out else np.empty(0, np.int64)


def _split_chunk(data):
    """Yield the chunk's Schema and Channel records and :class:`Messages` of the rest."""
    buf = np.frombuffer(data, dtype=np.uint8)
    starts = _record_starts(data, buf)
    ops = buf[starts]
    other = np.flatnonzero((ops == _OP_SCHEMA) | (ops == _OP_CHANNEL))
    edges = [0, *(int(i) for i in other), len(ops)]
    for k in range(len(edges) - 1):
        lo, hi = edges[k], edges[k + 1]
        if k:  # the schema or channel record at lo
            yield _small_record(ops[lo], data, int(starts[lo]))
            lo += 1
        sel = lo + np.flatnonzero(ops[lo:hi] == _OP_MESSAGE)
        if len(sel):
            s = starts[sel]
            length = buf[s[:, None] + np.arange(1, 9)].copy().view("<u8").ravel().astype(np.int64)
            channel = buf[s[:, None] + np.arange(9, 11)].copy().view("<u2").ravel()
            log_time = buf[s[:, None] + np.arange(15, 23)].copy().view("<u8").ravel().astype(np.int64)
            yield Messages(data, channel, log_time, s + 31, length - 22)


def _small_record(op, data, pos):
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Schema

    length = _HEAD.unpack_from(data, pos)[1]
    stream = ReadDataStream(BytesIO(data[pos + 9 : pos + 9 + length]))
    return Schema.read(stream) if op == _OP_SCHEMA else Channel.read(stream)


def _records(stream, limit):
    def read(n):
        got = stream.read(n)
        if len(got) < n:
            raise ValueError(f"file ends inside a record (wanted {n} bytes, got {len(got)})")
        return got

    magic = read(8)
    if magic != MAGIC:
        raise ValueError("no MCAP magic")
    crc = zlib.crc32(magic)
    while True:
        head = read(9)
        op, length = _HEAD.unpack(head)
        if length > limit:
            raise ValueError(f"record of {length} bytes is longer than the file")
        body = read(length)
        if op == _OP_DATA_END:
            want = struct.unpack_from("<I", body)[0]
            if want and want != crc:
                raise ValueError("data section CRC mismatch")
        crc = zlib.crc32(body, zlib.crc32(head, crc))
        if op == _OP_CHUNK:
            _start, _end, usize, ucrc, clen = _CHUNK.unpack_from(body)
            compression = body[32 : 32 + clen].decode()
            (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
            records = body[40 + clen : 40 + clen + rlen]
            yield from _split_chunk(_decompress(compression, records, usize, ucrc))
        elif op == _OP_MESSAGE:
            channel, log_time = struct.unpack_from("<H", body)[0], struct.unpack_from("<Q", body, 6)[0]
            one = np.array([log_time], dtype=np.uint64).astype(np.int64)
            size = np.array([length - 22], dtype=np.int64)
            yield Messages(body, np.array([channel]), one, np.array([22], dtype=np.int64), size)
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            yield _small_record(op, head + body, 0)
        elif op == _OP_FOOTER:
            read(8)
            return


def iter_records(stream, label, size=None):
    """Yield Schema and Channel records and :class:`Messages`, in file order."""
    limit = max(int(size), 64) if size else 1 << 30
    it = _records(stream, limit)
    n = 0
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except FormatError as exc:
            raise FormatError(exc.detail, path=label) from None
        except Exception as exc:  # the parser raises struct, zstd, Key, Unicode... errors
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            msg = msg if len(msg) <= 80 else msg[:77] + "..."
            after = f" after message {n}" if n else ""
            raise FormatError(f"damaged or truncated MCAP file{after} ({msg})", path=label) from None
        if isinstance(rec, Messages):
            n += len(rec.size)
        yield rec
