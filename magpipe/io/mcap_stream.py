"""The topics of an MCAP log merged as they stream: readings in batches, reference interpolated.

Messages are routed to their topic's pending batch as the chunks come; when the readings topic
has a batch, every pending batch is decoded (:func:`decode_columns`), the reference messages
join their :class:`~magpipe.io.ref_interp.RefTrack` and the readings that reference messages
have come for (a reading waits for the one after it, at most two batches) are emitted with the
reference interpolated to their times.

Accessors say what a column is: ``("log",)`` the log time (int64 ns), ``("num", path)`` a
number, ``("stamp", sec_path, nsec_path)`` a stamp (int64 ns).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import FormatError
from .field_path import format_path
from .mcap_decode import JsonDecoder
from .mcap_records import Batch
from .ref_interp import RefTrack
from .timing import TIME_UNITS

__all__ = ["TopicMerge", "decode_columns"]

NS = ("log", "stamp")  # accessors of times in integer ns


def decode_columns(top, batch, accs, row0, required=(), label=None, readings=True):
    """Columns of ``accs`` over the messages of ``batch``: float64 numbers, int64 ns times.

    A message that does not decode is one FormatError naming the file and the row (the
    readings topic) or the topic and message (another).
    """
    paths = [p for a in accs for p in a[1:]]
    try:
        if isinstance(top.decoder, JsonDecoder):
            cols = top.decoder.columns(batch, paths, [a[1] for a in accs if a in required and a[0] == "num"])
        else:
            cols = top.decoder.columns(batch, paths)
    except FormatError as exc:
        raise _row_error(top, exc, row0, accs, label, readings) from None
    out, k = [], 0
    for a in accs:
        if a[0] == "log":
            out.append(batch.log_time)
        elif a[0] == "stamp":
            out.append(_stamp_ns(cols[k], cols[k + 1]))
            k += 2
        else:
            out.append(cols[k] if a in required else cols[k].astype(np.float64, copy=False))
            k += 1
    return out


def _stamp_ns(s, ns):
    """sec + nanosec in int64 ns; JSON numbers come as float64, exact below 2**53."""
    if all(c.dtype.kind in "iu" or (np.isfinite(c).all() and (c == np.trunc(c)).all()) for c in (s, ns)):
        return s.astype(np.int64) * 1_000_000_000 + ns.astype(np.int64)
    return s * 1e9 + ns


def _row_error(top, exc, row0, accs, label, readings):
    index = getattr(exc, "index", None)
    steps = getattr(exc, "path_steps", None)
    column = None if steps is None else format_path(steps)
    if readings:
        detail = exc.detail
        if detail == "none":
            used = [format_path(a[1]) for a in accs if a[0] == "num" and a is not accs[0]]
            detail = (
                f"message on topic {top.name} has none of the fields {', '.join(used)}; "
                "give the topic of the Hall samples"
            )
        row = None if index is None else row0 + index + 1
        return FormatError(detail, path=label, row=row, column=column)
    at = "" if index is None else f" message {row0 + index + 1}"
    return FormatError(f"topic {top.name}{at}: {exc.detail}", path=label, column=column)


class TopicMerge:
    """The readings topic and the reference topics of one ingest, merged as messages arrive.

    Parameters
    ----------
    label : str
        The file, for messages.
    topics : dict
        Topic name -> its topic (``.ids`` channel ids, ``.decoder``).
    readings : str
        The readings topic.
    columns : dict
        Output key -> accessor, of the readings topic.
    required : list
        Accessors that every message must have (the time).
    tracks : dict
        Reference topic -> (reference names, their accessors).
    ref_keys : dict
        Reference name -> output key.
    times : dict
        Topic -> (time accessor, time name).
    time_unit : str
        Unit of a time that is a plain number.
    gap_s : float or None
        Largest distance to the reference messages either side; None: two sample intervals
        of the slower topic, from the first batch.
    batch_rows : int
        Readings a batch.

    Attributes
    ----------
    skipped : int
        Messages of other topics.
    ref_lost : int
        Readings left without reference.
    """

    def __init__(self, label, topics, readings, columns, required, tracks, ref_keys, times, time_unit,
                 gap_s, batch_rows):  # fmt: skip
        self.label, self.topics, self.rname = label, topics, readings
        self.keys, self.accs = list(columns), list(columns.values())
        self.required, self.ref_keys, self.times = required, ref_keys, times
        self.time_unit, self.gap_s, self.batch_rows = time_unit, gap_s, batch_rows
        self.racc = times[readings][0]
        if self.racc not in self.accs:
            self.accs.append(self.racc)
        self.tracks = {name: (RefTrack(refs, label, name), accs) for name, (refs, accs) in tracks.items()}
        self.ids = {name: np.array(sorted(topics[name].ids)) for name in topics}
        self.pending = {name: Batch() for name in topics}
        self.done = dict.fromkeys(topics, 0)
        self.held = None  # decoded readings waiting for their reference: (rows, columns, t_rel_s)
        self.origin = None  # (raw time of the first reading, its divisor to seconds)
        self.early = []  # reference messages decoded before the first reading
        self.skipped = self.ref_lost = 0

    def route(self, msgs):
        """Add a chunk's messages to their topics' pending batches; the readings pending."""
        used = 0
        for name, cids in self.ids.items():
            idx = np.flatnonzero(np.isin(msgs.channel, cids))
            self.pending[name].add(msgs, idx)
            used += len(idx)
        self.skipped += len(msgs.size) - used
        return len(self.pending[self.rname])

    def flush(self, final):
        """Decode what is pending; yield the readings that can go, reference interpolated."""
        self._decode_readings()
        self._decode_refs()
        out = self._emit(final)
        if out is not None:
            yield out

    def _take(self, name):
        batch = self.pending[name]
        self.pending[name] = Batch()
        row0 = self.done[name]
        self.done[name] += len(batch)
        return batch, row0

    def _rel_s(self, raw, acc):
        """Seconds from the first reading, exact for integer times of the same unit."""
        origin, odiv = self.origin
        div = 1e9 if acc[0] in NS else float(TIME_UNITS[self.time_unit])
        if raw.dtype.kind in "iu" and isinstance(origin, int) and odiv == div:
            return (raw - origin) / div
        return raw / div - origin / odiv

    def _decode_readings(self):
        batch, row0 = self._take(self.rname)
        if not len(batch):
            return
        top = self.topics[self.rname]
        cols = decode_columns(top, batch, self.accs, row0, self.required, self.label)
        t = cols[self.accs.index(self.racc)]
        if self.origin is None:
            first = int(t[0]) if t.dtype.kind in "iu" else float(t[0])
            div = 1e9 if self.racc[0] in NS else float(TIME_UNITS[self.time_unit])
            self.origin = (first, div)
            for name, traw, vals in self.early:
                self._add_ref(name, traw, vals)
            self.early = []
        rows = np.arange(row0 + 1, row0 + len(batch) + 1, dtype=np.int64)
        part = (rows, dict(zip(self.keys, cols[: len(self.keys)], strict=True)), self._rel_s(t, self.racc))
        self.held = part if self.held is None else _cat(self.held, part)

    def _decode_refs(self):
        for name, (_track, accs) in self.tracks.items():
            batch, row0 = self._take(name)
            if not len(batch):
                continue
            tacc = self.times[name][0]
            cols = decode_columns(self.topics[name], batch, [tacc, *accs], row0, (), self.label, False)
            if self.origin is None:  # before the first reading: kept raw until its time is known
                self.early.append((name, cols[0], cols[1:]))
            else:
                self._add_ref(name, cols[0], cols[1:])

    def _add_ref(self, name, traw, vals):
        track = self.tracks[name][0]
        tacc, tname = self.times[name]
        track.add(self._rel_s(traw, tacc), dict(zip(track.names, vals, strict=True)), tname)

    def _emit(self, final):
        if self.held is None:
            return None
        rows, cols, trel = self.held
        n = len(rows)
        if self.tracks and not final:  # readings wait for the reference messages after them
            last = min(tr.last_t for tr, _ in self.tracks.values())
            n = int(np.searchsorted(trel, last, side="right"))
            n = max(n, len(rows) - 2 * self.batch_rows)  # not forever: a reference that stopped
        if n == 0:
            return None
        out = {k: v[:n] for k, v in cols.items()}
        if self.tracks:
            gap = self._gap(trel)
            for track, _ in self.tracks.values():
                vals, lost = track.at(trel[:n], gap)
                self.ref_lost += int(lost.sum())
                out.update({self.ref_keys[ref]: v for ref, v in vals.items()})
                track.trim(trel[n] if n < len(rows) else trel[n - 1])
        self.held = None if n == len(rows) else (rows[n:], {k: v[n:] for k, v in cols.items()}, trel[n:])
        return rows[:n], out

    def _gap(self, trel):
        if self.gap_s is None:
            d = np.diff(trel)
            slow = max(
                [float(np.median(d)) if len(d) else 0.0]
                + [tr.median_interval() for tr, _ in self.tracks.values()]
            )
            self.gap_s = 2 * slow if math.isfinite(slow) else math.inf
        return self.gap_s


def _cat(a, b):
    return (
        np.concatenate([a[0], b[0]]),
        {k: np.concatenate([a[1][k], b[1][k]]) for k in a[1]},
        np.concatenate([a[2], b[2]]),
    )
