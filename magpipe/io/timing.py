"""Sample times of a raw log: seconds from raw units, epoch offsets, interval statistics."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["seconds", "epoch_offset", "shift", "Timing", "EPOCH_MIN_S", "TIME_NAMES", "TIME_UNITS"]

TIME_NAMES = ("t_s", "t", "time", "timestamp")  # a time column or field found by name
TIME_UNITS = {"s": 1, "ms": 10**3, "us": 10**6, "µs": 10**6, "μs": 10**6, "ns": 10**9}


def seconds(t, div):
    """Times in seconds (float64) from values in units of 1/div s; integers split exactly."""
    if t.dtype.kind in "iu":
        if div == 1:
            return t.astype(np.float64)
        q, r = np.divmod(t, div)
        return q.astype(np.float64) + r.astype(np.float64) / div
    t = t.astype(np.float64, copy=False)
    return t / div if div != 1 else t


EPOCH_MIN_S = 1e6  # a first time this large (11.6 days) is an epoch timestamp, not a run's clock


def epoch_offset(traw, div):
    """Whole seconds to subtract from raw times (units 1/div s) whose first value is an epoch."""
    first = traw[0]
    if not np.isfinite(first) or abs(first) < EPOCH_MIN_S * div:
        return None
    if traw.dtype.kind in "iu":
        return int(first) // div
    return math.floor(float(first) / div)


def shift(traw, offset, div):
    """Raw times minus ``offset`` seconds, exactly for integer times."""
    if not offset:
        return traw
    if traw.dtype.kind == "u":  # unsigned would wrap below the offset and pass the order check
        traw = traw.astype(np.int64) if traw.max() < 2**63 else traw.astype(np.float64)
    if traw.dtype.kind in "iu":
        return traw - np.int64(offset * div)
    return traw - float(offset) * div


class Timing:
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
