"""A reference on its own topic, interpolated to the readings' times as both stream in.

Linear between the two reference messages around a reading; ``theta_rad`` on the circle (the
shorter way round, continuing the earlier message's branch).  A reading farther than the gap
from either reference message around it (inside a dropout), or outside the reference's time
span, gets NaN: the reference is not interpolated across a gap.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

__all__ = ["RefTrack"]


class RefTrack:
    """The reference samples of one topic buffered for interpolation.

    Parameters
    ----------
    names : list of str
        The reference columns this topic gives (``x_mm``, ``theta_rad``...).
    label, topic : str
        For messages.
    """

    def __init__(self, names, label, topic):
        self.names, self.label, self.topic = list(names), label, topic
        self.t_s = np.empty(0)
        self.values = {k: np.empty(0) for k in self.names}
        self.seen = 0  # messages added so far

    @property
    def last_t(self):
        return self.t_s[-1] if len(self.t_s) else -math.inf

    def add(self, t_s, values, time_name):
        """Append messages (times in s from the log's origin, increasing)."""
        if not len(t_s):
            return
        prev = np.concatenate([self.t_s[-1:], t_s])
        bad = np.flatnonzero(np.diff(prev) <= 0) if len(prev) > 1 else []
        if len(bad):
            i = int(bad[0])
            row = self.seen + i + (1 if len(self.t_s) else 2)  # 1-based, of the later message
            raise InputError(
                f"topic {self.topic} message {row}: {time_name} must increase to interpolate the "
                f"reference; got {float(prev[i + 1])!r} s after {float(prev[i])!r} s "
                "(from the first reading)",
                path=self.label,
            )
        self.seen += len(t_s)
        self.t_s = np.concatenate([self.t_s, t_s])
        for k in self.names:
            self.values[k] = np.concatenate([self.values[k], np.asarray(values[k], np.float64)])

    def median_interval(self):
        return float(np.median(np.diff(self.t_s))) if len(self.t_s) > 1 else math.nan

    def at(self, t_s, gap_s):
        """({name: values at t_s}, mask of the readings left without reference)."""
        tr = self.t_s
        n = len(tr)
        if n == 0:
            return {k: np.full(len(t_s), np.nan) for k in self.names}, np.ones(len(t_s), bool)
        idx = np.searchsorted(tr, t_s, side="right")
        i0 = np.clip(idx - 1, 0, n - 1)
        i1 = np.clip(idx, 0, n - 1)
        t0, t1 = tr[i0], tr[i1]
        span = t1 - t0
        frac = np.divide(t_s - t0, span, out=np.zeros(len(t_s)), where=span > 0)
        far = np.where(t_s == t0, 0.0, np.maximum(t_s - t0, t1 - t_s))  # from the messages either side
        lost = (t_s < tr[0]) | (t_s > tr[-1]) | ~(far <= gap_s)
        out = {}
        for k in self.names:
            v = self.values[k]
            d = v[i1] - v[i0]
            if k == "theta_rad":
                d = (d + np.pi) % (2 * np.pi) - np.pi
            val = v[i0] + frac * d
            val[lost] = np.nan
            out[k] = val
        return out, lost

    def trim(self, t_s):
        """Forget the samples no reading from ``t_s`` on needs (keep the one before it)."""
        keep = max(int(np.searchsorted(self.t_s, t_s, side="right")) - 1, 0)
        if keep:
            self.t_s = self.t_s[keep:]
            self.values = {k: v[keep:] for k, v in self.values.items()}
