"""Raw MCAP Hall logs: one JSON message per sample, streamed in file order.

The accepted shape (``schemas/ingest-mcap.schema.json``): each message on a
channel whose ``message_encoding`` is ``"json"`` (of one topic, if a topic is
given) is one sample, a JSON object whose fields are numbers or null::

    {"t_s": 0.00125, "A_x": 0.412, "A_y": -0.135, ..., "x_mm": 12.5, "y_mm": 3.0}

- Time: a field (``t_s``, ``t``, ``time`` or ``timestamp``, or the one named by
  ``--time-col``, in ``--time-unit``); when the first message has none of
  those, the message's ``log_time`` (integer ns, ``--time-unit`` does not apply).
- Channels and reference columns: one field each, found by name or mapped
  (``--map A_x=ch0``).  Nested objects and arrays are reached by a dotted path
  (``--map A_x=hall.A_x``, ``--map A_x=v.0``).
- The first message must have every field that is used.  Later, null or an
  absent field is a missing reading (NaN, counted); a message with none of the
  channel fields is refused (it is probably from another topic).
- Messages are read in file order (bounded memory, no reliance on the summary
  section a truncated file lacks), and that order must be time order.
- Messages of other encodings are skipped and counted.  A damaged or
  truncated file is a one-line FormatError.

In errors, "row N" is the N-th JSON message and "column" the field.
"""

from __future__ import annotations

import json

import numpy as np

from ..errors import FormatError

__all__ = ["McapSource", "LOG_TIME", "MAGIC"]

MAGIC = b"\x89MCAP0\r\n"
LOG_TIME = "(log_time)"  # the pseudo-column of message log times, int64 ns
_MISSING = object()


def _flatten(obj, prefix=(), out=None):
    """Map dotted names to key paths for every leaf of a JSON object."""
    out = {} if out is None else out
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    for k, v in items:
        path = (*prefix, k)
        if isinstance(v, dict | list) and v:
            _flatten(v, path, out)
        else:
            out.setdefault(".".join(map(str, path)), path)
    return out


def _get(doc, path):
    for k in path:
        try:
            doc = doc[k]
        except (KeyError, IndexError, TypeError):
            return _MISSING
    return doc


class McapSource:
    """A raw MCAP log opened for streaming; reads ahead to the first JSON message.

    Parameters
    ----------
    label : str
        File name used in messages.
    stream : binary file object
        The MCAP bytes from the start (a file or a pipe).
    size : int, optional
        The file size when known: no record can be longer, which keeps a damaged
        length field from asking for gigabytes.
    topic : str, optional
        Only messages of this topic.
    """

    format = "mcap"

    def __init__(self, label, stream, size=None, topic=None):
        from mcap.reader import NonSeekingReader

        self.label = label
        self.topic = topic
        self.skipped = 0  # messages of other encodings
        self._topics = {}  # topic -> encoding seen
        self._n = 0
        limit = max(int(size), 64) if size else 1 << 30
        reader = NonSeekingReader(stream, validate_crcs=True, record_size_limit=limit)
        self._it = self._guard(reader.iter_messages(topics=topic, log_time_order=False))
        self._first = next(self._json_messages(), None)
        if self._first is None:
            seen = ", ".join(f"{t} ({e})" for t, e in self._topics.items()) or "none"
            where = f" on topic {topic}" if topic else ""
            raise FormatError(f"no JSON messages{where}; channels seen: {seen}", path=label)
        self._fields = _flatten(self._first[0])
        self.names = list(self._fields)

    def _guard(self, it):
        """Iterate the mcap reader, turning whatever a damaged file raises into FormatError."""
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:  # the mcap parser raises struct, zstd, Key, Unicode... errors
                msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                after = f" after message {self._n}" if self._n else ""
                raise FormatError(
                    f"damaged or truncated MCAP file{after} ({_clip(msg, 80)})", path=self.label
                ) from None
            yield item

    def _json_messages(self):
        for _schema, channel, message in self._it:
            self._topics.setdefault(channel.topic, channel.message_encoding)
            if channel.message_encoding.lower() != "json":
                self.skipped += 1
                continue
            self._n += 1
            try:
                doc = json.loads(message.data)
            except (ValueError, RecursionError) as exc:
                raise FormatError(
                    f"message is not JSON ({_clip(str(exc), 60)})", path=self.label, row=self._n
                ) from None
            if not isinstance(doc, dict):
                raise FormatError(
                    f"expected a JSON object per message; got {type(doc).__name__}",
                    path=self.label,
                    row=self._n,
                )
            yield doc, message.log_time, channel.topic

    @property
    def notes(self):
        """Lines for the summary: what was skipped."""
        n = self.skipped
        return (f"skipped {n} MCAP message{'s' if n != 1 else ''} not in JSON",) if n else ()

    def where(self, row):
        return ""

    def native_unit(self, name):
        return "ns" if name == LOG_TIME else None

    def batches(self, wanted, batch_rows=65536, required=()):
        """Yield ``(rows, {name: array})``: float64 per field, int64 ns for LOG_TIME.

        ``required`` fields must be present (not null) in every message (the
        time); every field of ``wanted`` must be in the first message.
        """
        wanted = list(dict.fromkeys(wanted))
        fields = [w for w in wanted if w != LOG_TIME]
        first = self._first[0]
        for f in fields:
            if _get(first, self._fields.get(f, (f,))) is _MISSING:
                raise FormatError(
                    f"no field {f} in the first JSON message (its fields: "
                    f"{_clip(', '.join(self.names), 120)})",
                    path=self.label,
                    row=1,
                    column=f,
                )
        paths = [self._fields[f] for f in fields]
        optional = [f not in required for f in fields]
        n_optional = sum(optional)
        batch_rows = max(1, int(batch_rows))

        def messages():
            yield self._first
            yield from self._json_messages()

        values = [[] for _ in fields]
        times = []
        row0 = 0
        n = 0
        for doc, log_time, topic in messages():
            n += 1
            absent = 0
            for j, path in enumerate(paths):
                v = doc.get(path[0], _MISSING) if len(path) == 1 else _get(doc, path)
                cls = v.__class__
                if cls is float or cls is int:
                    pass
                elif v is None or v is _MISSING:
                    if not optional[j]:
                        raise FormatError(
                            f"the time field {fields[j]} is {'null' if v is None else 'missing'}",
                            path=self.label,
                            row=row0 + n,
                            column=fields[j],
                        )
                    absent += v is _MISSING
                    v = None
                else:
                    raise FormatError(
                        f"expected a number or null; got {_clip(json.dumps(v))}",
                        path=self.label,
                        row=row0 + n,
                        column=fields[j],
                    )
                values[j].append(v)
            if n_optional and absent == n_optional:
                used = ", ".join(f for f, o in zip(fields, optional, strict=True) if o)
                raise FormatError(
                    f"message on topic {topic} has none of the fields {used}; "
                    "give the topic of the Hall samples",
                    path=self.label,
                    row=row0 + n,
                )
            times.append(log_time)
            if n == batch_rows:
                yield self._emit(row0, n, fields, values, times, wanted)
                row0 += n
                n = 0
                values = [[] for _ in fields]
                times = []
        if n:
            yield self._emit(row0, n, fields, values, times, wanted)

    def _emit(self, row0, n, fields, values, times, wanted):
        cols = {}
        for f, vals in zip(fields, values, strict=True):
            try:
                cols[f] = np.array(vals, dtype=np.float64)
            except OverflowError:
                i = next(i for i, v in enumerate(vals) if v is not None and abs(v) > 1e308)
                raise FormatError(
                    "number too large for float64", path=self.label, row=row0 + i + 1, column=f
                ) from None
        if LOG_TIME in wanted:
            try:
                cols[LOG_TIME] = np.array(times, dtype=np.int64)
            except OverflowError:  # log times past 2**63 ns: only a damaged file has them
                cols[LOG_TIME] = np.array(times, dtype=np.float64)
        return np.arange(row0 + 1, row0 + n + 1, dtype=np.int64), cols


def _clip(text, n=40):
    return text if len(text) <= n else text[: n - 3] + "..."
