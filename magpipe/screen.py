"""Screening of raw channels before a solver sees them: dead, stuck or saturated channels.

A real Hall reading carries noise, so a run of exactly repeated values longer than
``min_run`` samples means a channel that is dead, stuck or at its rail.  Those
readings are excluded (set to NaN, which every solver treats as missing) and
counted, so a warning can name the channel.
"""

from __future__ import annotations

import numpy as np

__all__ = ["StuckScreen"]


class StuckScreen:
    """Excludes runs of identical readings, batch after batch (runs may span batches).

    Parameters
    ----------
    channels : sequence of str
    min_run : int, the shortest run of identical readings taken as stuck
    """

    def __init__(self, channels, min_run=64):
        self.channels = tuple(channels)
        self.min_run = int(min_run)
        c = len(self.channels)
        self._last = np.full(c, np.nan)
        self._run = np.zeros(c, dtype=np.int64)
        self.excluded = np.zeros(c, dtype=np.int64)
        self.first_t = np.full(c, np.nan)
        self.value = np.full(c, np.nan)

    def apply(self, t_s, readings_v):
        """Return readings (N, C) with stuck runs set to NaN (a copy where changed)."""
        out = readings_v
        n = len(t_s)
        if n == 0:
            return out
        for c in range(readings_v.shape[1]):
            v = readings_v[:, c]
            same = np.empty(n, bool)
            same[0] = v[0] == self._last[c]
            same[1:] = v[1:] == v[:-1]
            if not same.any():  # no reading repeats (a live, noisy channel): nothing is stuck
                self._last[c] = v[-1]
                self._run[c] = 1
                continue
            # run length of identical values ending at each sample
            idx = np.arange(n)
            starts = np.where(~same, idx, -1)
            np.maximum.accumulate(starts, out=starts)
            run = idx - starts + 1
            carried = starts < 0  # the run began in an earlier batch
            run = np.where(carried, idx + 1 + self._run[c], run)
            stuck = run >= self.min_run
            if stuck.any():
                # exclude the whole run, back to its first sample in this batch
                first = np.where(carried, 0, starts)
                mask = np.zeros(n + 1, np.int64)
                for s, e in _segments(stuck):
                    mask[first[s]] += 1
                    mask[e] -= 1
                excl = np.cumsum(mask[:n]) > 0
                if out is readings_v:
                    out = readings_v.copy()
                out[excl, c] = np.nan
                if self.excluded[c] == 0:
                    i0 = int(np.flatnonzero(excl)[0])
                    self.first_t[c] = t_s[i0]
                    self.value[c] = v[i0]
                self.excluded[c] += int(excl.sum())
            self._last[c] = v[-1]
            self._run[c] = run[-1]
        return out

    def warnings(self):
        """One line per channel that was excluded."""
        return [
            f"channel {ch} is stuck at {self.value[i]:.6g} V (a dead or saturated sensor): "
            f"{self.excluded[i]} readings from t = {self.first_t[i]:.6g} s excluded"
            for i, ch in enumerate(self.channels)
            if self.excluded[i]
        ]


def _segments(mask):
    """(start, end) index pairs of the True runs of a bool array (end exclusive)."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)
