"""Raw MCAP Hall logs: readings on one topic, a reference perhaps on others, streamed in file order.

Messages are decoded from their own encoding (:mod:`magpipe.io.mcap_decode`: JSON, ROS 2 CDR
with a ``ros2msg`` or ``ros2idl`` schema, ROS 1, protobuf); one message of the readings topic
is one sample.

- Fields are reached by path (``data[0]``, ``pose.position.x``, the older ``v.0``); a mapping
  ``A_x=/hall:data[0]`` names the topic.  Unmapped channels and reference columns are found by
  name (exact, ignoring case, or as the last part of a path: ``hall.A_x``); without a topic
  (``--topic`` or in a mapping) the readings topic is the one whose fields are named like the
  layout's channels.
- Time: per topic a field (``--time-col [TOPIC:]FIELD``: a number in ``--time-unit``, or a
  stamp such as ``header.stamp``, ``sec`` + ``nanosec`` read as integer ns), else the first of
  ``t_s``, ``t``, ``time``, ``timestamp`` the topic has, else the message log time (ns).
- Reference fields from another topic are interpolated to the readings' times
  (:mod:`magpipe.io.ref_interp`, :mod:`magpipe.io.mcap_stream`); farther than
  ``max_ref_gap_s`` from the reference messages either side (default two sample intervals of
  the slower topic), NaN, counted in the notes.
- Messages are read in file order (bounded memory, no reliance on the summary a truncated file
  lacks); each topic's times must increase.  Other topics are skipped and counted.

In errors, "row N" is the N-th message of the readings topic and "column" the field.
"""

from __future__ import annotations

import numpy as np

from ..errors import FormatError, InputError
from .field_path import format_path, match_path, parse_path, split_topic
from .log import REFERENCE
from .mcap_decode import decoder_for
from .mcap_records import MAGIC, Messages, iter_records
from .mcap_stream import TopicMerge
from .timing import TIME_NAMES

__all__ = ["McapSource", "LOG_TIME", "MAGIC"]

LOG_TIME = "(log_time)"  # the pseudo-column of message log times, int64 ns
_STAMPS = (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos"))
# message data read ahead to find each topic's first message: at least 4 MB (a topic whose
# channel is first written later than that is not seen), at most 64 MB
_AHEAD_MIN_BYTES, _AHEAD_BYTES = 4 << 20, 64 << 20


class _Topic:
    """A topic in use: its channels, decoder, first message and the fields it has."""

    def __init__(self, name, encoding, schema):
        self.name, self.encoding, self.schema = name, encoding, schema
        self.ids, self.first, self.decoder, self._paths = set(), None, None, None

    @property
    def schema_text(self):
        s = self.schema
        return f"{s.name} ({s.encoding})" if s is not None and s.name else "none"

    def paths(self, label):
        if self._paths is None:
            try:
                self._paths = self.decoder.paths(self.first)
            except FormatError as exc:
                raise FormatError(f"topic {self.name} message 1: {exc.detail}", path=label) from None
        return self._paths

    def listing(self, label, limit=200):
        parts, arrays = [], {}
        for p, kind in self.paths(label).items():
            if p and isinstance(p[-1], int) and kind == "number":
                head = format_path(p[:-1])
                if head in arrays:
                    arrays[head][1] = p[-1]
                    continue
                arrays[head] = [len(parts), p[-1]]
                parts.append(None)
                continue
            parts.append(format_path(p) + (" (string)" if kind == "string" else ""))
        for head, (i, last) in arrays.items():
            parts[i] = f"{head}[0]" if last == 0 else f"{head}[0..{last}]"
        text = ", ".join(parts)
        return text if len(text) <= limit else text[: limit - 3] + "..."


class McapSource:
    """A raw MCAP log opened for streaming; reads ahead to each topic's first message.

    Parameters
    ----------
    label : str
        File name used in messages.
    stream : binary file object
        The MCAP bytes from the start (a file or a pipe).
    size : int, optional
        The file size when known: no record can be longer.
    topic : str, optional
        The readings topic.
    """

    format = "mcap"

    def __init__(self, label, stream, size=None, topic=None):
        self.label, self.topic = label, topic
        self.max_ref_gap_s = None
        self._it = iter_records(stream, label, size)
        self._schemas, self._channels, self._topics = {}, {}, {}
        self._ahead, self._merge = [], None
        self._read_ahead()

    # -- reading -------------------------------------------------------------------------------

    def _note(self, rec):
        if isinstance(rec, Messages):
            return
        if hasattr(rec, "topic"):
            self._channels[rec.id] = rec
            top = self._topics.get(rec.topic)
            if top is None:
                top = self._topics[rec.topic] = _Topic(
                    rec.topic, rec.message_encoding, self._schemas.get(rec.schema_id)
                )
            top.ids.add(rec.id)
        else:
            self._schemas[rec.id] = rec

    def _read_ahead(self):
        have = 0
        for rec in self._it:
            self._ahead.append(rec)
            self._note(rec)
            if isinstance(rec, Messages):
                chans, first = np.unique(rec.channel, return_index=True)
                for ch, i in zip(chans.tolist(), first.tolist(), strict=True):
                    top = self._topics.get(getattr(self._channels.get(ch), "topic", None))
                    if top is not None and top.first is None:
                        top.first = rec.raw[rec.start[i] : rec.start[i] + rec.size[i]]
                have += int(rec.size.sum())
                ready = all(t.first is not None for t in self._topics.values())
                if (ready and have > _AHEAD_MIN_BYTES) or have > _AHEAD_BYTES:
                    break

    def _records(self):
        while self._ahead:
            yield self._ahead.pop(0)
        for rec in self._it:
            self._note(rec)
            yield rec

    # -- planning ------------------------------------------------------------------------------

    def _seen(self):
        return ", ".join(f"{t.name} ({t.encoding})" for t in self._topics.values()) or "none"

    def _use(self, name):
        """The topic ``name`` with its decoder; one line when it is absent or undecodable."""
        top = self._topics.get(name)
        if top is None or top.first is None:
            raise FormatError(f"no messages on topic {name}; topics: {self._seen()}", path=self.label)
        if top.decoder is None:
            try:
                top.decoder = decoder_for(top.encoding, top.schema)
            except FormatError as exc:
                raise FormatError(f"topic {name}: {exc.detail}", path=self.label) from None
            if top.decoder is None:
                raise FormatError(
                    f"topic {name}: cannot decode messages of encoding {top.encoding!r} with schema "
                    f"{top.schema_text}; magpipe reads json, cdr (ros2msg, ros2idl), ros1 (ros1msg) "
                    "and protobuf",
                    path=self.label,
                )
        return top

    def _readings_topic(self, layout, explicit):
        named = {split_topic(v)[0] for k, v in explicit.items() if k in layout.channels}
        named.discard(None)
        if len(named) > 1:
            raise InputError(
                f"channels mapped from several topics ({', '.join(sorted(named))}); "
                "the readings come from one topic",
                path=self.label,
            )
        if named and self.topic is not None and self.topic not in named:
            raise InputError(
                f"--topic {self.topic} and the channels' --map (topic {named.pop()}) disagree; give one",
                path=self.label,
            )
        if named:
            return named.pop()
        if self.topic is not None:
            return self.topic
        usable = [t for t in self._topics.values() if t.first is not None]
        fits = []
        for t in usable:
            try:
                paths = self._use(t.name).paths(self.label)
            except FormatError:
                continue
            if all(ch in explicit or match_path(ch, paths) for ch in layout.channels):
                fits.append(t.name)
        if len(fits) == 1:
            return fits[0]
        if len(usable) == 1:
            return usable[0].name
        if not usable:
            raise FormatError(f"no messages; topics: {self._seen()}", path=self.label)
        what = "several topics have" if fits else "no topic has"
        raise InputError(
            f"{what} fields named like the channels of layout {layout.name} "
            f"({', '.join(layout.channels)}); topics: {self._seen()}; give the topic, "
            f"e.g. --map {layout.channels[0]}=TOPIC:FIELD",
            path=self.label,
        )

    def _field(self, top, text, why, column):
        """The numeric path of ``text`` in topic ``top``; one line naming what exists if none."""
        paths = top.paths(self.label)
        path = match_path(text, paths)
        if path is None:
            raise InputError(
                f"topic {top.name} has no field {text}{why}; its fields: {top.listing(self.label)}",
                path=self.label,
                column=column,
            )
        if paths[path] != "number":
            raise InputError(
                f"field {format_path(path)} of topic {top.name} is {paths[path]}; expected a number{why}",
                path=self.label,
                column=column,
            )
        return path

    def _time(self, top, field, unit):
        """("log",) | ("stamp", sec, nsec) | ("num", path) for the topic's time."""
        paths = top.paths(self.label)
        if field is None:
            for name in TIME_NAMES:
                p = match_path(name, paths)
                if p is not None and paths[p] == "number":
                    return ("num", p), format_path(p)
            return ("log",), "log_time"
        if field == "log_time" and match_path(field, paths) is None:
            return ("log",), "log_time"
        base = parse_path(field, "--time-col")
        for s, ns in _STAMPS:
            sp = match_path(format_path((*base, s)), paths)
            if sp is not None and sp[:-1] + (ns,) in paths:
                return ("stamp", sp, sp[:-1] + (ns,)), format_path(sp[:-1])
        p = self._field(top, field, " (--time-col)", field)
        return ("num", p), format_path(p)

    def _named_elsewhere(self, name, rname):
        """(topic, path) of the one other topic with a number field called ``name``, else None."""
        hits = []
        for t in self._topics.values():
            if t.name == rname or t.first is None:
                continue
            try:
                paths = self._use(t.name).paths(self.label)
            except FormatError:
                continue
            p = match_path(name, paths)
            if p is not None and paths[p] == "number":
                hits.append((t, p))
        return hits[0] if len(hits) == 1 else None

    def plan(self, layout, explicit, time_cols, time_unit):
        """(time key, time name, channel keys, {reference: key}) of the readings and reference."""
        rname = self.readings_topic = self._readings_topic(layout, explicit)
        readings = self._use(rname)
        self._time_unit = time_unit
        times = {}
        for tc in [time_cols] if isinstance(time_cols, str) else list(time_cols or ()):
            t, f = split_topic(tc)
            times[t] = f
        specs = {}  # key -> (topic, accessor)

        def key_of(top, path, column, why):
            p = self._field(top, path, why, column)
            key = format_path(p) if top is readings else f"{top.name}:{format_path(p)}"
            specs[key] = (top.name, ("num", p))
            return key

        channels = []
        for ch in layout.channels:
            if ch in explicit:
                text = split_topic(explicit[ch])[1]
                channels.append(key_of(readings, text, text, f" (from --map {ch}={explicit[ch]})"))
            else:
                p = match_path(ch, readings.paths(self.label))
                if p is None:
                    raise InputError(
                        f"missing channel field {ch} (layout {layout.name}); the fields of topic "
                        f"{rname} are {readings.listing(self.label, 160)}; map one with "
                        f"--map {ch}=FIELD",
                        path=self.label,
                        column=ch,
                    )
                channels.append(key_of(readings, format_path(p), ch, ""))
        reference, self._tracks, self._ref_keys = {}, {}, {}
        for ref in REFERENCE:
            if ref in explicit:
                tname, text = split_topic(explicit[ref])
                top = self._use(tname) if tname else readings
                reference[ref] = key_of(top, text, text, f" (from --map {ref}={explicit[ref]})")
                if top is not readings:
                    self._tracks.setdefault(top.name, []).append(ref)
                    self._ref_keys[ref] = reference[ref]
            else:
                p = match_path(ref, readings.paths(self.label))
                if p is not None and format_path(p) not in channels:
                    reference[ref] = key_of(readings, format_path(p), ref, "")
                elif p is None and (found := self._named_elsewhere(ref, rname)) is not None:
                    top, p = found  # a reference topic whose fields are named x_mm, y_mm...
                    reference[ref] = key_of(top, format_path(p), ref, "")
                    self._tracks.setdefault(top.name, []).append(ref)
                    self._ref_keys[ref] = reference[ref]
        for t in times:
            if t is not None and t != rname and t not in self._tracks:
                raise InputError(f"--time-col {t}:{times[t]}: topic {t} is not read", path=self.label)
        self._specs, self._readings = specs, readings
        self._time_acc = {}
        for name in [rname, *self._tracks]:
            acc, tname = self._time(self._topics[name], times.get(name, times.get(None)), time_unit)
            self._time_acc[name] = (acc, tname)
        acc, tname = self._time_acc[rname]
        tkey = LOG_TIME if acc[0] == "log" else tname
        specs[tkey] = (rname, acc)
        return tkey, tname, channels, reference

    def native_unit(self, name):
        acc = self._specs.get(name, (None, ("num",)))[1]
        return "ns" if acc[0] in ("log", "stamp") else None

    def where(self, row):
        return ""

    @property
    def notes(self):
        m = self._merge
        if m is None:
            return ()
        lines = []
        if m.skipped:
            lines.append(f"skipped {m.skipped} MCAP message{'s' if m.skipped != 1 else ''} of other topics")
        for name, refs in self._tracks.items():
            gap = "" if m.gap_s is None else f"{1e3 * m.gap_s:.6g} ms"
            lines.append(
                f"reference {', '.join(refs)} from {name}, interpolated to the readings' times: "
                f"{m.ref_lost} sample{'s' if m.ref_lost != 1 else ''} farther than {gap} "
                "from the reference messages either side (or outside their span) left without (NaN)"
            )
        return tuple(lines)

    # -- streaming -----------------------------------------------------------------------------

    def batches(self, wanted, batch_rows=65536, required=()):
        """Yield ``(rows, {key: array})`` of the readings topic, reference interpolated."""
        rname = self._readings.name
        wanted = list(dict.fromkeys(wanted))
        keys = [k for k in wanted if self._specs[k][0] == rname]
        tracks = {
            name: (refs, [self._specs[k][1] for k in wanted if self._specs[k][0] == name])
            for name, refs in self._tracks.items()
        }
        self._merge = merge = TopicMerge(
            self.label,
            {name: self._topics[name] for name in [rname, *tracks]},
            rname,
            {k: self._specs[k][1] for k in keys},
            [self._specs[k][1] for k in required],
            tracks,
            self._ref_keys,
            self._time_acc,
            self._time_unit,
            self.max_ref_gap_s,
            batch_rows,
        )
        for rec in self._records():
            if isinstance(rec, Messages) and merge.route(rec) >= batch_rows:
                yield from merge.flush(final=False)
        yield from merge.flush(final=True)
