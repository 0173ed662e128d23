"""Decode ROS 2 CDR (and ROS 1) messages by byte layout: vectorized while the layout repeats.

A message's layout, the byte offset of every field, follows from its schema and the lengths
of its strings and sequences.  :func:`walk` reads one message and gives that layout (the
offsets of the numbers, the prefixes it read, the end).  Messages of the same size whose
length prefixes hold the same values have the same layout, so :func:`decode` walks one message,
checks the prefixes of a whole batch at once with numpy and reads every wanted field of the
batch as a column; the messages that differ get their own walk (a few layouts a batch, then one
walk per message: the per-message decoder).

CDR (XCDR1, as ROS 2 writes it): a 4-byte encapsulation header (byte 1: 1 little-endian,
0 big-endian), then fields aligned to their size (8 at most) from the end of the header;
strings and sequences start with a uint32 length.  ROS 1: little-endian, nothing aligned.
"""

from __future__ import annotations

import struct

import numpy as np

from ..errors import FormatError
from .ros_schema import PRIMITIVE_SIZES, STRING

__all__ = ["walk", "decode", "Layout"]

_CODES = {
    "bool": "u1", "byte": "u1", "char": "i1", "int8": "i1", "uint8": "u1", "int16": "i2",
    "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4", "int64": "i8", "uint64": "u8",
    "float64": "f8",
}  # fmt: skip
MAX_LAYOUTS = 8  # layouts tried a batch before the rest are walked one by one


class Layout:
    """Where one message's fields are.

    Attributes
    ----------
    scalars : dict
        Path (tuple) -> (offset, primitive) of every number.
    arrays : dict
        Path of an array of numbers -> (offset, primitive, length).
    strings : dict
        Path of each string -> its offset (for listing the fields).
    prefixes : list of (int, int)
        Offset and value of each uint32 length prefix read.
    size : int
        The message's size in bytes.
    order : str
        ``"<"`` or ``">"``.
    """

    def __init__(self, order, size):
        self.scalars, self.arrays, self.strings, self.prefixes = {}, {}, {}, []
        self.order, self.size = order, size

    def locate(self, path):
        """(offset, primitive) of the number at ``path``; None if not a number of this message."""
        hit = self.scalars.get(path)
        if hit is not None:
            return hit
        if path and isinstance(path[-1], int):
            arr = self.arrays.get(path[:-1])
            if arr is not None and path[-1] < arr[2]:
                return arr[0] + path[-1] * PRIMITIVE_SIZES[arr[1]], arr[1]
        return None


def walk(schema, data, ros1=False, name=None):
    """The :class:`Layout` of one message; FormatError when it is shorter than its schema says."""
    if ros1:
        order, origin = "<", 0
    else:
        if len(data) < 4:
            raise FormatError("CDR message shorter than its 4-byte header")
        kind = data[1]
        if data[0] != 0 or kind not in (0, 1):
            raise FormatError(
                f"CDR encapsulation {data[0]:#04x}{kind:02x} not supported (plain CDR only: 0x0000, 0x0001)"
            )
        order, origin = ("<" if kind == 1 else ">"), 4
    lay = Layout(order, len(data))
    u32 = struct.Struct(order + "I").unpack_from
    end = len(data)
    align = not ros1

    def need(pos, n):
        if pos + n > end:
            raise FormatError(f"message shorter than its schema {schema.root} says ({end} bytes)")

    def aligned(pos, size):
        if align and size > 1:
            pos += -(pos - origin) % size
        return pos

    def prefix(pos):
        pos = aligned(pos, 4)
        need(pos, 4)
        n = u32(data, pos)[0]
        lay.prefixes.append((pos, n))
        return pos + 4, n

    def value(pos, base, path):
        if base in PRIMITIVE_SIZES:
            size = PRIMITIVE_SIZES[base]
            pos = aligned(pos, size)
            need(pos, size)
            lay.scalars[path] = (pos, base)
            return pos + size
        if base == STRING:
            lay.strings[path] = pos
            pos, n = prefix(pos)
            need(pos, n)
            return pos + n
        for f in schema.fields(base):
            pos = member(pos, f, (*path, f.name))
        return pos

    def member(pos, f, path):
        if f.array is None:
            return value(pos, f.base, path)
        if f.array < 0:
            pos, n = prefix(pos)
        else:
            n = f.array
        if f.base in PRIMITIVE_SIZES:
            size = PRIMITIVE_SIZES[f.base]
            pos = aligned(pos, size) if n else pos
            need(pos, n * size)
            lay.arrays[path] = (pos, f.base, n)
            return pos + n * size
        for i in range(n):
            pos = value(pos, f.base, (*path, i))
        return pos

    pos = origin
    for f in schema.fields(name or schema.root):
        pos = member(pos, f, (f.name,))
    return lay


def decode(schema, batch, paths, ros1=False):
    """Columns of the numbers at ``paths`` over the messages of ``batch`` (a
    :class:`~magpipe.io.mcap_records.Batch`).

    Returns one array per path (the field's own dtype where every message has it, else
    float64 with NaN where a message lacks it: a sequence too short).  A message that does not
    decode raises FormatError with its index in the batch (``.index``).
    """
    n = len(batch)
    parts = [[] for _ in paths]  # (rows, values) per path
    lengths = batch.sizes
    todo = np.ones(n, dtype=bool)
    layouts = 0
    while todo.any():
        r0 = int(np.argmax(todo))
        data = batch.data(r0)
        try:
            lay = walk(schema, data, ros1)
        except FormatError as exc:
            exc.index = r0
            raise
        layouts += 1
        if layouts <= MAX_LAYOUTS:
            rows = np.flatnonzero(todo & (lengths == lengths[r0]))
        else:
            rows = np.array([r0])
        hits = [lay.locate(path) for path in paths]
        if len(rows) > 1:  # the same layout: the same header and length prefixes
            same = np.ones(len(rows), dtype=bool)
            if not ros1:
                same &= batch.column(rows, 0, ">u2") == (data[0] << 8 | data[1])
            for pos, value in lay.prefixes:
                same &= batch.column(rows, pos, lay.order + "u4") == value
            if not same.all():
                rows = rows[same]
        todo[rows] = False
        for j, h in enumerate(hits):
            col = None if h is None else batch.column(rows, h[0], lay.order + _CODES[h[1]])
            parts[j].append((rows, col))
    out = []
    for part in parts:
        if len(part) == 1 and part[0][1] is not None:
            out.append(part[0][1])
            continue
        col = np.full(n, np.nan)
        for rows, vals in part:
            if vals is not None:
                col[rows] = vals
        out.append(col)
    return out
