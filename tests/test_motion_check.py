"""estimate's check of the filters' motion (``_MotionCheck``): the estimated acceleration's 99th
percentile from 20 ms second differences, centred every 2.5 ms at high rates."""

from __future__ import annotations

import numpy as np
import pytest

from magpipe.estimate import _MotionCheck


def _cols(rate_hz, seed=1):
    t = np.arange(0.0, 2.0, 1.0 / rate_hz)
    amp, w = 5.0, 2 * np.pi * 3.0  # mm, rad/s: up to 1.78 m/s^2
    rng = np.random.default_rng(seed)
    n = len(t)
    return {
        "t_s": t,
        "valid": np.ones(n, bool),
        "x_mm": amp * np.sin(w * t) + rng.normal(0, 1e-4, n),
        "y_mm": 0.5 * amp * np.cos(w * t) + rng.normal(0, 1e-4, n),
        "std_x_mm": np.full(n, 3e-4),
        "std_y_mm": np.full(n, 4e-4),
    }, np.hypot(amp * w * w * np.sin(w * t), 0.5 * amp * w * w * np.cos(w * t))


@pytest.mark.parametrize("rate_hz", [10_000.0, 300.0])
def test_the_acceleration_found_is_the_motions(rate_hz):
    cols, acc = _cols(rate_hz)
    strided = _MotionCheck()
    strided.add(cols)
    every = _MotionCheck()
    every.STRIDE_DIV = 10**9  # every centre
    every.add(cols)
    # the 20 ms difference reads (w tau)^2 / 12 = 1.2 % low; the noise adds 0.6 mm/s^2
    assert strided.p99 == pytest.approx(np.percentile(acc, 99), rel=0.02)
    assert strided.p99 == pytest.approx(every.p99, rel=0.005)
    assert strided.std == pytest.approx(5e-4)
    assert strided.dt == pytest.approx(1.0 / rate_hz)


def test_invalid_rows_are_left_out():
    cols, acc = _cols(10_000.0)
    cols["x_mm"][5000:5100] += 3.0  # a jump of 3 mm on invalid rows
    cols["valid"][5000:5100] = False
    m = _MotionCheck()
    m.add(cols)
    assert m.p99 == pytest.approx(np.percentile(acc, 99), rel=0.02)
    cols["valid"][:] = True  # the jump counted: thousands of mm/s^2
    m = _MotionCheck()
    m.add(cols)
    assert m.p99 > 3 * np.percentile(acc, 99)
