"""Readings of a full-basis model at many poses of one heading, as one matrix per channel.

At a fixed heading theta (a 2-DOF run holds it), every channel of a dense (full basis)
model is a bilinear form in the functions of the pose alone::

    h_c(X, Y) = off_c + g_X(X)^T M_c g_Y(Y)

with ``g_X = [1, cos(h k X), sin(h k X), ...]`` (the compact function list of
:mod:`magpipe.field.kernels`) and ``M_c = R_X(s)^T A_c R_Y(s)``: ``A_c`` mixes the world
components of the channel's sensor ``s`` as the channel reads them (its axis at theta, its
gain), and ``R_X(s)``, ``R_Y(s)`` rotate each harmonic's (cos, sin) pair by the sensor's
offset from the platen's origin.  Built once per heading, the matrices leave a pose with two
harmonic recursions and one pass over them: no per-sensor trigonometry and no channel
mixing.  Points that share Y (a UKF's points along X) share ``u = M g_Y`` too.

The numbers depend on the pose and heading alone, not on which poses came before, and agree
with the general kernel's to rounding (both tested).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .kernels import _cos_sin_near, predict_points

__all__ = ["heading_work", "predict_points_heading"]

# heading_work layout, with W = 2 hmax + 4 (a padded function list) and R = n_ch nlp:
#   [0, 8)          the matrices' key: valid, theta; u's key: valid, Y
#   [8, 8 + 4 W)    scratch of _build: the offset's x and y lists, two rows of A R_Y
#   then CHUNK lists g_X, CHUNK lists g_Y (one per pose of a chunk of poses)
#   then u (R: channel ci's row at ci nlp), then the matrices as nl rows of R (row b holds
#   every channel's column b: M_c[a, b] at row b, ci nlp + a; zero where a >= nl)
HEAD = 8
CHUNK = 8


@njit(cache=True)
def heading_work(n_ch, hmax):
    """Work array of :func:`predict_points_heading` for models of up to ``n_ch`` channels
    and harmonic ``hmax``."""
    w = 2 * hmax + 4
    return np.zeros(HEAD + (4 + 2 * CHUNK) * w + n_ch * w * (2 * hmax + 2))


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def _harmonic_list(c1, s1, terms, hmax, hw, base):
    """A dense model's function list [1, cos(h u), sin(h u), ...] (``terms[1:]``' order) at
    the angle u with cos u = c1, sin u = s1, into ``hw[base:]``: one recursion over h (by
    2 h when the harmonics are all odd).  Unsigned indices: a signed one costs a
    negative-index fix-up per access."""
    nl = terms[0, 1]
    odd = terms[0, 3] == 1
    ca, sa = c1, s1
    if odd:
        ca, sa = c1 * c1 - s1 * s1, 2.0 * c1 * s1
    b = np.uint64(base)
    one = np.uint64(1)
    hw[b] = 1.0
    c, s = c1, s1
    if nl == (hmax + 2 if odd else 2 * hmax + 1):  # every (odd) harmonic up to hmax
        for a in range(one, np.uint64(nl), np.uint64(2)):
            hw[b + a] = c
            hw[b + a + one] = s
            c, s = c * ca - s * sa, s * ca + c * sa
        return
    a = 1
    for h in range(1, hmax + 1, 2 if odd else 1):
        while a < nl and terms[1 + a, 0] == h:
            hw[b + np.uint64(a)] = c if terms[1 + a, 1] == 0 else s
            a += 1
        c, s = c * ca - s * sa, s * ca + c * sa


@njit(cache=True, error_model="numpy", fastmath=True)
def _build(th, sensor_xy, terms, coef, ch_sensor, ch_axis, k, hmax, gain, hw):
    """The channels' matrices at heading ``th`` into ``hw``."""
    nl = terms[0, 1]
    nlp = terms[0, 2]
    n_ch = ch_sensor.shape[0]
    w = 2 * hmax + 4
    lx = HEAD
    ly = HEAD + w
    t0r = HEAD + 2 * w
    t1r = HEAD + 3 * w
    r_all = n_ch * nlp
    bm = HEAD + (4 + 2 * CHUNK) * w + r_all
    c = np.cos(th)
    s = np.sin(th)
    for ci in range(n_ch):
        si = ch_sensor[ci]
        # the channel's mix of its sensor's world components (gain times axis, see kernels)
        w0 = gain[ci, 0] * c - gain[ci, 1] * s
        w1 = gain[ci, 0] * s + gain[ci, 1] * c
        w2 = gain[ci, 2]
        dx = sensor_xy[si, 0]
        dy = sensor_xy[si, 1]
        ox = c * dx - s * dy
        oy = s * dx + c * dy
        _harmonic_list(np.cos(k * ox), np.sin(k * ox), terms, hmax, hw, lx)
        _harmonic_list(np.cos(k * oy), np.sin(k * oy), terms, hmax, hw, ly)
        col = bm + ci * nlp  # M_c[a, b] at hw[col + b * r_all + a]
        a = 0
        while a < nl:
            two = a > 0  # rows come in (cos, sin) pairs after the constant
            for q in range(2 if two else 1):
                # row a + q of T = A R_Y, A the channel's mix of its sensor's components
                row = (a + q) * nlp
                t = t0r + q * w
                for b in range(nl):
                    rb = row + b
                    hw[t + b] = w0 * coef[si, 0, rb] + w1 * coef[si, 1, rb] + w2 * coef[si, 2, rb]
                for b in range(1, nl, 2):
                    co = hw[ly + b]
                    so = hw[ly + b + 1]
                    ta = hw[t + b]
                    tb = hw[t + b + 1]
                    hw[t + b] = ta * co + tb * so
                    hw[t + b + 1] = tb * co - ta * so
            if two:  # rows a, a + 1 of M = R_X^T T
                co = hw[lx + a]
                so = hw[lx + a + 1]
                for b in range(nl):
                    ta = hw[t0r + b]
                    tb = hw[t1r + b]
                    hw[col + b * r_all + a] = co * ta + so * tb
                    hw[col + b * r_all + a + 1] = co * tb - so * ta
                a += 2
            else:
                for b in range(nl):
                    hw[col + b * r_all] = hw[t0r + b]
                a += 1
        for b in range(nl):
            for a in range(nl, nlp):
                hw[col + b * r_all + a] = 0.0
    hw[0] = 1.0
    hw[1] = th
    hw[2] = 0.0


@njit(cache=True, error_model="numpy", fastmath=True)
def _points_heading(
    poses, n_pts, sensor_xy, terms, coef, offset, ch_sensor, ch_axis, k, hmax, gain, h_out, outside, ws, hw
):
    """The readings at ``poses[:n_pts]`` through the per-heading matrices in ``hw``."""
    nl = terms[0, 1]
    nlp = terms[0, 2]
    n_ch = ch_sensor.shape[0]
    w = 2 * hmax + 4
    gx0 = HEAD + 4 * w
    gy0 = gx0 + CHUNK * w
    r_all = n_ch * nlp
    uu = np.uint64(gy0 + CHUNK * w)
    bu = uu + np.uint64(r_all)
    ru = np.uint64(r_all)
    nlu = np.uint64(nl)
    nlpu = np.uint64(nlp)
    for si in range(sensor_xy.shape[0]):
        outside[si] = 0
    for i0 in range(0, n_pts, CHUNK):
        i1 = min(n_pts, i0 + CHUNK)
        # the poses' function lists first: independent recursions the CPU overlaps
        for i in range(i0, i1):
            o = gx0 + (i - i0) * w
            ckx, skx = _cos_sin_near(k * poses[i, 0], ws, 1)
            _harmonic_list(ckx, skx, terms, hmax, hw, o)
            for a in range(nl, nlp):
                hw[o + a] = 0.0  # padding (u is zero there)
            if i == i0 or poses[i, 1] != poses[i - 1, 1]:
                cky, sky = _cos_sin_near(k * poses[i, 1], ws, 2)
                _harmonic_list(cky, sky, terms, hmax, hw, gy0 + (i - i0) * w)
        last_y = i0
        for i in range(i0, i1):
            Y = poses[i, 1]
            th = poses[i, 2]
            if hw[0] != 1.0 or hw[1] != th:
                _build(th, sensor_xy, terms, coef, ch_sensor, ch_axis, k, hmax, gain, hw)
            if i == i0 or Y != poses[i - 1, 1]:
                last_y = i
            if hw[2] != 1.0 or hw[3] != Y:
                # u = M g_Y for every channel at once (g_Y[0] = 1)
                gy = np.uint64(gy0 + (last_y - i0) * w)
                for r in range(ru):
                    hw[uu + r] = hw[bu + r]
                for b in range(np.uint64(1), nlu):
                    yb = hw[gy + b]
                    o = bu + b * ru
                    for r in range(ru):
                        hw[uu + r] += yb * hw[o + r]
                hw[2] = 1.0
                hw[3] = Y
            gx = np.uint64(gx0 + (i - i0) * w)
            for ci in range(n_ch):
                acc = offset[ci]
                base = uu + np.uint64(ci * nlp)
                for a in range(nlpu):
                    acc += hw[gx + a] * hw[base + a]
                h_out[i, ci] = acc


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def predict_points_heading(
    poses,
    n_pts,
    sensor_xy,
    terms,
    coef,
    offset,
    ch_sensor,
    ch_axis,
    k,
    hmax,
    map_coef,
    map_origin,
    map_step,
    map_shape,
    gain,
    h_out,
    h_row,
    outside,
    ws,
    hw,
):
    """:func:`magpipe.field.kernels.predict_points`, through the per-heading matrices when
    ``hw`` is a :func:`heading_work` array and the model is dense without a residual map;
    with an empty ``hw`` (poses of many headings: a 3-DOF run) or another model, the
    general kernel.  Inlined into its caller: only the choice, not a call more per call."""
    if hw.shape[0] == 0 or terms[0, 0] >= 0 or map_coef.shape[2] > 0:
        predict_points(
            poses,
            n_pts,
            sensor_xy,
            terms,
            coef,
            offset,
            ch_sensor,
            ch_axis,
            k,
            hmax,
            map_coef,
            map_origin,
            map_step,
            map_shape,
            gain,
            h_out,
            h_row,
            outside,
            ws,
        )
    else:
        _points_heading(
            poses,
            n_pts,
            sensor_xy,
            terms,
            coef,
            offset,
            ch_sensor,
            ch_axis,
            k,
            hmax,
            gain,
            h_out,
            outside,
            ws,
            hw,
        )
