"""The canonical log format (``magpipe.log/1``, Parquet) every command after ingest reads.

Columns: ``t_s`` (float64 s, strictly increasing), one float64 column per channel
in volts (NaN = a missing reading), optional reference columns ``x_mm``, ``y_mm``,
``theta_rad`` (and ``z_mm``, the air gap).  The schema metadata holds the layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FormatError
from ..layout import Layout
from .table import TableWriter, iter_batches, open_table

__all__ = [
    "Log",
    "read_log",
    "iter_log",
    "log_batches",
    "concat_logs",
    "LogWriter",
    "write_log",
    "LOG_FORMAT",
    "REFERENCE",
]

LOG_FORMAT = "magpipe.log/1"
REFERENCE = ("x_mm", "y_mm", "theta_rad", "z_mm")


@dataclass
class Log:
    """A Hall log in memory.

    Attributes
    ----------
    t_s : ndarray (N,)
    readings_v : ndarray (N, C), channels in ``layout.channels`` order
    layout : Layout
    reference : dict of name -> ndarray (N,), the reference columns present
    meta : dict, the file's metadata document
    """

    t_s: np.ndarray
    readings_v: np.ndarray
    layout: Layout
    reference: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.t_s)

    @property
    def has_reference(self):
        return "x_mm" in self.reference and "y_mm" in self.reference

    def ref_pose(self):
        """Reference poses (N, 3): x_mm, y_mm, theta_rad (0 where absent)."""
        n = len(self.t_s)
        th = self.reference.get("theta_rad", np.zeros(n))
        return np.stack([self.reference["x_mm"], self.reference["y_mm"], th], axis=1)

    def slice(self, sl):
        return Log(
            self.t_s[sl],
            self.readings_v[sl],
            self.layout,
            {k: v[sl] for k, v in self.reference.items()},
            self.meta,
        )


def _open(path):
    pf, meta = open_table(path, LOG_FORMAT)
    try:
        layout = Layout.from_dict(meta["layout"], path=f"{path} (layout in metadata)")
    except KeyError:
        raise FormatError("log metadata has no layout", path=path) from None
    names = pf.schema_arrow.names
    for col in ("t_s", *layout.channels):
        if col not in names:
            raise FormatError(f"missing column {col}", path=path, column=col)
    refs = [r for r in REFERENCE if r in names]
    return pf, meta, layout, refs


def iter_log(path, batch_rows=1 << 20):
    """Yield :class:`Log` batches of a log file, checking time order across batches."""
    pf, meta, layout, refs = _open(path)
    cols = ["t_s", *layout.channels, *refs]
    last_t = -np.inf
    row0 = 0
    for b in iter_batches(pf, cols, path, batch_rows):
        t = b["t_s"]
        _check_time(t, last_t, row0, path)
        if len(t):
            last_t = t[-1]
        readings = np.column_stack([b[c] for c in layout.channels]) if layout.channels else None
        yield Log(t, readings, layout, {r: b[r] for r in refs}, meta)
        row0 += len(t)


def log_batches(source, batch_rows=1 << 20):
    """Yield :class:`Log` batches of a Log in memory (slices, none of an empty one) or of a
    log file (:func:`iter_log`)."""
    if isinstance(source, Log):
        for i in range(0, len(source), batch_rows):
            yield source.slice(slice(i, i + batch_rows))
    else:
        yield from iter_log(source, batch_rows)


def _check_time(t, last_t, row0, path):
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise FormatError(
            f"t_s must be finite; got {t[bad[0]]}", path=path, row=row0 + bad[0] + 1, column="t_s"
        )
    d = np.diff(np.concatenate([[last_t], t]))
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = bad[0]
        prev = last_t if i == 0 else t[i - 1]
        raise FormatError(
            f"t_s must increase; got {t[i]!r} after {prev!r}", path=path, row=row0 + i + 1, column="t_s"
        )


def read_log(path):
    """Read a whole log file into a :class:`Log`."""
    parts = list(iter_log(path))
    if not parts:
        pf, meta, layout, refs = _open(path)
        c = len(layout.channels)
        return Log(np.empty(0), np.empty((0, c)), layout, {r: np.empty(0) for r in refs}, meta)
    return concat_logs(parts)


def concat_logs(parts):
    """One :class:`Log` of the batches ``parts`` (at least one) of one log."""
    first = parts[0]
    return Log(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.readings_v for p in parts]),
        first.layout,
        {r: np.concatenate([p.reference[r] for p in parts]) for r in first.reference},
        first.meta,
    )


class LogWriter(TableWriter):
    """Stream :class:`Log`-shaped batches into a log file, atomically."""

    def __init__(self, path, layout, meta=None):
        super().__init__(path, {"format": LOG_FORMAT, "layout": layout.to_dict(), **(meta or {})})
        self.layout = layout

    def write_batch(self, t_s, readings_v, reference=None):
        cols = {"t_s": np.asarray(t_s, np.float64)}
        readings_v = np.asarray(readings_v, np.float64)
        for i, c in enumerate(self.layout.channels):
            cols[c] = readings_v[:, i]
        for k in REFERENCE:
            if reference and k in reference:
                cols[k] = np.asarray(reference[k], np.float64)
        self.write(cols)


def write_log(path, log_or_t, readings_v=None, layout=None, reference=None, meta=None):
    """Write a log (a :class:`Log`, or its arrays) to ``path`` atomically."""
    if isinstance(log_or_t, Log):
        lg = log_or_t
        t, readings_v, layout, reference = lg.t_s, lg.readings_v, lg.layout, lg.reference
        meta = {**{k: v for k, v in lg.meta.items() if k not in ("format", "layout")}, **(meta or {})}
    else:
        t = log_or_t
    with LogWriter(path, layout, meta) as w:
        w.write_batch(t, readings_v, reference)
