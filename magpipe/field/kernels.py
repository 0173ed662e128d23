"""Numba kernels of the Fourier field model: readings and Jacobian at one pose.

No checks in here: shapes and dtypes are fixed by :class:`magpipe.field.model.FieldModel`,
which validates once and hands its arrays to every solver.

A model has, per sensor ``s`` and world field component ``j`` (x, y, z), a Fourier
series over the sensor's world position ``P = (X, Y) + R(theta) d_s``::

    F_sj(P) = sum_t coef[s, j, t] * trig(sx_t, m_t k Px) * trig(sy_t, n_t k Py)

with ``trig(0, .) = cos`` and ``trig(1, .) = sin``, ``k = 2 pi / pitch``.  A full
basis (every product) comes in its dense product form instead: ``terms[0] = (-1, L, Lp, 0)``,
``terms[1:L+1]`` the compact function list ``(m, sx, m, sx)`` and ``coef[s, j]`` the
flattened L x Lp matrix C with ``F = f_x^T C f_y`` (regular loops, no index per term; rows
padded with zeros to Lp, a multiple of 4, so that they vectorize without a remainder).  A channel
reads the body-frame component of its sensor's field, times its gain, plus an offset::

    off + g u . (cos(theta) F_x + sin(theta) F_y, -sin(theta) F_x + cos(theta) F_y, F_z)

``gain[c] = g u`` (C, 3) is the channel's gain times its sensing axis ``u`` in the platen
frame (:mod:`magpipe.field.sensor_axes`): ``(1, 0, 0)``, ``(0, 1, 0)``, ``(0, 0, 1)`` for
nominal x, y, z axes unless a field-map calibration fitted the head's gains and axis
errors, which make the readings depend on theta in a way no world-frame field can.

An optional residual map per sensor and component (a uniform cubic B-spline over
world X, Y) adds to ``F_sj`` where it is defined (calibrated field models); ``outside`` flags
a sensor beyond the fitted grid (``map_shape``), inside the taper band around it too, and in
a cell the calibration marked as a hole (a 4th plane of ``map_coef``, 1 there).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import jit  # noqa: F401  (numba's start-up without scipy.linalg)

__all__ = ["predict_ws", "predict_m", "predict_points", "workspace", "predict_many"]


@njit(cache=True, inline="always")
def _bspline3(u):
    """Uniform cubic B-spline weights and derivatives at fractional offset u in [0, 1)."""
    u2 = u * u
    u3 = u2 * u
    w0 = (1.0 - 3.0 * u + 3.0 * u2 - u3) / 6.0
    w1 = (4.0 - 6.0 * u2 + 3.0 * u3) / 6.0
    w2 = (1.0 + 3.0 * u + 3.0 * u2 - 3.0 * u3) / 6.0
    w3 = u3 / 6.0
    d0 = (-3.0 + 6.0 * u - 3.0 * u2) / 6.0
    d1 = (-12.0 * u + 9.0 * u2) / 6.0
    d2 = (3.0 + 6.0 * u - 9.0 * u2) / 6.0
    d3 = 3.0 * u2 / 6.0
    return w0, w1, w2, w3, d0, d1, d2, d3


@njit(cache=True, error_model="numpy", inline="always")
def _cos_sin_near(u, ws, row):
    """(cos u, sin u) as the angle sum of the nearest multiple g of 0.1 rad and u - g.

    cos g, sin g are cached in ``ws[7, row]``: solvers evaluate the model at nearby poses
    (iterations, sigma points, the next sample), so most calls find g there and take the
    Taylor series of u - g (to its 9th and 10th power, exact to rounding within 0.05 rad)
    instead of two calls of the libm functions.  The result depends on u alone, not on
    what was evaluated before (a run gives the same numbers in any batching).
    """
    g = np.floor(u * 10.0 + 0.5) * 0.1
    if ws[7, row, 3] != 1.0 or ws[7, row, 0] != g:
        ws[7, row, 0] = g
        ws[7, row, 1] = np.cos(g)
        ws[7, row, 2] = np.sin(g)
        ws[7, row, 3] = 1.0
    e = u - g
    e2 = e * e
    se = e * (1.0 - e2 / 6.0 * (1.0 - e2 / 20.0 * (1.0 - e2 / 42.0 * (1.0 - e2 / 72.0))))
    ce = 1.0 - e2 / 2.0 * (1.0 - e2 / 12.0 * (1.0 - e2 / 30.0 * (1.0 - e2 / 56.0 * (1.0 - e2 / 90.0))))
    c0 = ws[7, row, 1]
    s0 = ws[7, row, 2]
    return c0 * ce - s0 * se, s0 * ce + c0 * se


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def _field(
    X,
    Y,
    th,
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
    jac_out,
    outside,
    ws,
    want_jac,
):
    """The model at the pose (X mm, Y mm, th rad): :func:`predict_ws`; with ``want_jac``
    False, readings only (``jac_out`` untouched; the derivative tables and sums are skipped).
    Inlined into each caller with ``want_jac`` a constant, so each copy compiles to its own
    loop.  Scalars and whole arrays only: a view (``poses[i]``) would cost a reference count."""
    n_sensors = sensor_xy.shape[0]
    n_terms = terms.shape[0]
    # ws planes (indexed directly: a view per array would cost a reference count each call):
    # 0-2 F, dF/dX, dF/dY (sensor, component); 3 dP/dtheta; 4 [cos | sin](h k x), same in y,
    # their d/dx; 5 d/dy; 6 per-sensor rotation terms; 7 the theta cache (row 0) and the
    # reference angles of k X, k Y (rows 1, 2), the key of planes 12-14 (row 3); 8 dense
    # gathers; 12-14 the dense rows' products C[a] . f_y per component (readings only)
    h1 = hmax + 1
    dense = terms[0, 0] < 0
    nl = terms[0, 1] if dense else 0
    # what depends on theta alone is cached: solvers call this many times at one theta
    if ws[7, 0, 1] != 1.0 or ws[7, 0, 0] != th:
        c = np.cos(th)
        s = np.sin(th)
        ws[7, 0, 0] = th
        ws[7, 0, 1] = 1.0
        ws[7, 0, 2] = c
        ws[7, 0, 3] = s
        for si in range(n_sensors):
            dx = sensor_xy[si, 0]
            dy = sensor_xy[si, 1]
            ox = c * dx - s * dy
            oy = s * dx + c * dy
            ws[6, si, 0] = np.cos(k * ox)
            ws[6, si, 1] = np.sin(k * ox)
            ws[6, si, 2] = np.cos(k * oy)
            ws[6, si, 3] = np.sin(k * oy)
            ws[6, si, 4] = ox
            ws[6, si, 5] = oy
            ws[3, si, 0] = -oy
            ws[3, si, 1] = ox
            # world components this sensor's channels read: an in-plane share mixes Fx, Fy;
            # a vertical share (a z axis, or a tilted in-plane one) reads Fz
            j0 = 3
            j1 = -1
            for ci in range(ch_sensor.shape[0]):
                if ch_sensor[ci] == si:
                    if gain[ci, 0] != 0.0 or gain[ci, 1] != 0.0:
                        j0 = min(j0, 0)
                        j1 = max(j1, 1)
                    if gain[ci, 2] != 0.0:
                        j0 = min(j0, 2)
                        j1 = 2
            ws[6, si, 6] = j0
            ws[6, si, 7] = j1
    c = ws[7, 0, 2]
    s = ws[7, 0, 3]
    ckx, skx = _cos_sin_near(k * X, ws, 1)
    cky, sky = _cos_sin_near(k * Y, ws, 2)
    use_map = map_coef.shape[2] > 0
    # the row products u of the last readings-only call are valid at its Y and theta
    reuse_u = False
    if dense and not want_jac:
        reuse_u = ws[7, 3, 3] == 1.0 and ws[7, 3, 0] == Y and ws[7, 3, 1] == th
        ws[7, 3, 0] = Y
        ws[7, 3, 1] = th
        ws[7, 3, 3] = 1.0
    for si in range(n_sensors):
        j0 = int(ws[6, si, 6])
        j1 = int(ws[6, si, 7])
        px = X + ws[6, si, 4]
        py = Y + ws[6, si, 5]
        c1x = ckx * ws[6, si, 0] - skx * ws[6, si, 1]
        s1x = skx * ws[6, si, 0] + ckx * ws[6, si, 1]
        c1y = cky * ws[6, si, 2] - sky * ws[6, si, 3]
        s1y = sky * ws[6, si, 2] + cky * ws[6, si, 3]
        # tables over harmonics h: [cos(h kx) | sin(h kx)] and their d/dx
        ws[4, 0, 0] = 1.0
        ws[4, 0, h1] = 0.0
        ws[4, 1, 0] = 1.0
        ws[4, 1, h1] = 0.0
        if want_jac:
            ws[4, 2, 0] = 0.0
            ws[4, 2, h1] = 0.0
            ws[5, 0, 0] = 0.0
            ws[5, 0, h1] = 0.0
        # the recursion runs in registers (reading back the table would wait on its stores);
        # a full basis of odd harmonics only (terms[0, 3] == 1) steps by 2 h over odd h
        cx, sx_, cy, sy_ = c1x, s1x, c1y, s1y
        ca, sa, cb, sb = c1x, s1x, c1y, s1y
        step = 1
        if dense and terms[0, 3] == 1:
            ca, sa = c1x * c1x - s1x * s1x, 2.0 * c1x * s1x
            cb, sb = c1y * c1y - s1y * s1y, 2.0 * c1y * s1y
            step = 2
        for h in range(1, hmax + 1, step):
            ws[4, 0, h] = cx
            ws[4, 0, h1 + h] = sx_
            ws[4, 1, h] = cy
            ws[4, 1, h1 + h] = sy_
            if want_jac:
                hk = h * k
                ws[4, 2, h] = -hk * sx_
                ws[4, 2, h1 + h] = hk * cx
                ws[5, 0, h] = -hk * sy_
                ws[5, 0, h1 + h] = hk * cy
            cx, sx_ = cx * ca - sx_ * sa, sx_ * ca + cx * sa
            cy, sy_ = cy * cb - sy_ * sb, sy_ * cb + cy * sb
        if dense:
            # product form F = fx^T C fy over the compact function list (full basis)
            for a in range(nl):
                ia = terms[1 + a, 0] + terms[1 + a, 1] * (hmax + 1)
                ws[8, 0, a] = ws[4, 0, ia]
                ws[8, 2, a] = ws[4, 1, ia]
                if want_jac:
                    ws[8, 1, a] = ws[4, 2, ia]
                    ws[8, 3, a] = ws[5, 0, ia]
            nlp = terms[0, 2]
            for b in range(nl, nlp):
                ws[8, 2, b] = 0.0
                ws[8, 3, b] = 0.0
            for j in range(3):
                ws[0, si, j] = 0.0
                ws[1, si, j] = 0.0
                ws[2, si, j] = 0.0
            # two components a pass (they share the loads of f_y): per row a the dot products
            # u = C[a] . f_y (and C[a] . df_y), then F = sum f_x[a] u.  Readings-only calls
            # keep u (planes 12-14) for the next pose at the same Y and theta (predict_points)
            if not want_jac and reuse_u:
                for j in range(j0, j1 + 1):
                    fj = 0.0
                    for a in range(nl):
                        fj += ws[8, 0, a] * ws[12 + j, si, a]
                    ws[0, si, j] = fj
                j = j1 + 1
            else:
                j = j0
            while j <= j1:
                jb = j + 1 if j < j1 else j
                f0 = f1 = x0 = x1 = y0 = y1 = 0.0
                for a in range(nl):
                    base = a * nlp
                    u0 = u1 = w0 = w1 = 0.0
                    for b in range(nlp):
                        yb = ws[8, 2, b]
                        c0 = coef[si, j, base + b]
                        c1 = coef[si, jb, base + b]
                        u0 += c0 * yb
                        u1 += c1 * yb
                        if want_jac:
                            db = ws[8, 3, b]
                            w0 += c0 * db
                            w1 += c1 * db
                    fa = ws[8, 0, a]
                    f0 += fa * u0
                    f1 += fa * u1
                    if not want_jac:
                        ws[12 + j, si, a] = u0
                        ws[12 + jb, si, a] = u1
                    if want_jac:
                        da = ws[8, 1, a]
                        x0 += da * u0
                        x1 += da * u1
                        y0 += fa * w0
                        y1 += fa * w1
                ws[0, si, j] = f0
                ws[1, si, j] = x0
                ws[2, si, j] = y0
                ws[0, si, jb] = f1
                ws[1, si, jb] = x1
                ws[2, si, jb] = y1
                j += 2
        else:
            # all three components in registers (coefficients of unused ones are zero)
            f0 = f1 = f2 = 0.0
            x0 = x1 = x2 = 0.0
            y0 = y1 = y2 = 0.0
            for t in range(n_terms):
                ix = terms[t, 0] + terms[t, 1] * h1
                iy = terms[t, 2] + terms[t, 3] * h1
                fx = ws[4, 0, ix]
                fy = ws[4, 1, iy]
                phi = fx * fy
                a0 = coef[si, 0, t]
                a1 = coef[si, 1, t]
                a2 = coef[si, 2, t]
                f0 += a0 * phi
                f1 += a1 * phi
                f2 += a2 * phi
                if want_jac:
                    phx = ws[4, 2, ix] * fy
                    phy = fx * ws[5, 0, iy]
                    x0 += a0 * phx
                    x1 += a1 * phx
                    x2 += a2 * phx
                    y0 += a0 * phy
                    y1 += a1 * phy
                    y2 += a2 * phy
            ws[0, si, 0] = f0
            ws[0, si, 1] = f1
            ws[0, si, 2] = f2
            ws[1, si, 0] = x0
            ws[1, si, 1] = x1
            ws[1, si, 2] = x2
            ws[2, si, 0] = y0
            ws[2, si, 1] = y1
            ws[2, si, 2] = y2
        outside[si] = 0
        if use_map:
            gu = (px - map_origin[si, 0]) / map_step
            gv = (py - map_origin[si, 1]) / map_step
            iu = int(np.floor(gu))
            iv = int(np.floor(gv))
            # spline support: coefficients iu..iu+3 cover [iu+1, iu+2) in knot units; the
            # fitted grid (map_shape) sits centred in map_coef's, inside a taper band
            gx = map_coef.shape[2]
            gy = map_coef.shape[3]
            bx = (gx - map_shape[si, 0]) // 2
            by = (gy - map_shape[si, 1]) // 2
            if iu < bx or iv < by or iu + 3 >= bx + map_shape[si, 0] or iv + 3 >= by + map_shape[si, 1]:
                outside[si] = 1
            elif map_coef.shape[1] > 3 and map_coef[si, 3, iu, iv] > 0.5:
                outside[si] = 1  # a cell of the fitted grid too far from the run's samples
            if iu >= 0 and iv >= 0 and iu + 3 < gx and iv + 3 < gy:
                u0, u1, u2, u3, du0, du1, du2, du3 = _bspline3(gu - iu)
                v0, v1, v2, v3, dv0, dv1, dv2, dv3 = _bspline3(gv - iv)
                wu = (u0, u1, u2, u3)
                wv = (v0, v1, v2, v3)
                du = (du0, du1, du2, du3)
                dv = (dv0, dv1, dv2, dv3)
                for j in range(3):
                    acc = 0.0
                    ax = 0.0
                    ay = 0.0
                    for a in range(4):
                        for b in range(4):
                            cc = map_coef[si, j, iu + a, iv + b]
                            acc += cc * wu[a] * wv[b]
                            if want_jac:
                                ax += cc * du[a] * wv[b]
                                ay += cc * wu[a] * dv[b]
                    ws[0, si, j] += acc
                    if want_jac:
                        ws[1, si, j] += ax / map_step
                        ws[2, si, j] += ay / map_step
    for ci in range(ch_sensor.shape[0]):
        si = ch_sensor[ci]
        # the channel's gain times its sensing axis in the platen frame: (gx, gy, gz)
        gx = gain[ci, 0]
        gy = gain[ci, 1]
        gz = gain[ci, 2]
        # the reading's share of the world components: gx (c, s) + gy (-s, c) in-plane, gz Fz
        wx = gx * c - gy * s
        wy = gx * s + gy * c
        h_out[ci] = offset[ci] + wx * ws[0, si, 0] + wy * ws[0, si, 1] + gz * ws[0, si, 2]
        if not want_jac:
            continue
        gth_x = ws[1, si, 0] * ws[3, si, 0] + ws[2, si, 0] * ws[3, si, 1]
        gth_y = ws[1, si, 1] * ws[3, si, 0] + ws[2, si, 1] * ws[3, si, 1]
        gth_z = ws[1, si, 2] * ws[3, si, 0] + ws[2, si, 2] * ws[3, si, 1]
        jac_out[ci, 0] = wx * ws[1, si, 0] + wy * ws[1, si, 1] + gz * ws[1, si, 2]
        jac_out[ci, 1] = wx * ws[2, si, 0] + wy * ws[2, si, 1] + gz * ws[2, si, 2]
        # d(w)/d(theta) = (-wy, wx): the axis turns with the platen
        jac_out[ci, 2] = -wy * ws[0, si, 0] + wx * ws[0, si, 1] + wx * gth_x + wy * gth_y + gz * gth_z


@njit(cache=True, error_model="numpy", fastmath=True)
def predict_ws(
    pose,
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
    jac_out,
    outside,
    ws,
):
    """Fill ``h_out`` (C,) readings in V and ``jac_out`` (C, 3) dV/d(X mm, Y mm, theta rad).

    ``outside[s]`` is set to 1 where sensor s lies outside its residual map (map ignored
    there).  ``ws`` is a work array from :func:`workspace` (no allocation per call).
    """
    _field(
        pose[0],
        pose[1],
        pose[2],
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
        jac_out,
        outside,
        ws,
        True,
    )


@njit(cache=True, error_model="numpy", fastmath=True)
def predict_points(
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
):
    """Readings only (no Jacobian) at ``poses[:n_pts]`` (K, 3) into ``h_out[:n_pts]`` (K, C).

    One call for a set of nearby poses (a UKF's centre and sigma points): they share the
    theta cache where they share a heading, and the call's overhead.  The model comes as
    its arrays (not the ModelArrays tuple: passing a tuple of arrays to a call costs a
    reference count per array); ``h_row`` (C,) is a work array.
    """
    n_ch = h_out.shape[1]
    ws[7, 3, 3] = 0.0  # no row products from before this call: results depend on its poses alone
    for i in range(n_pts):
        _field(
            poses[i, 0],
            poses[i, 1],
            poses[i, 2],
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
            h_row,
            h_out,
            outside,
            ws,
            False,
        )
        for c in range(n_ch):
            h_out[i, c] = h_row[c]


@njit(cache=True)
def workspace(n_sensors, hmax):
    """Work array for :func:`predict_ws` (one per thread of calls; holds a theta cache).

    Planes 0-8 and 12-14 are the kernel's; planes 9-11 are scratch for the solvers' small
    systems.
    """
    return np.zeros((15, max(n_sensors, 4), max(2 * hmax + 4, 8)))


@njit(cache=True, error_model="numpy", fastmath=True)
def predict_m(pose, m, h_out, jac_out, outside, ws):
    """:func:`predict_ws` with the model as one ModelArrays tuple ``m``.

    The tuple is unpacked in here, not at the call site: taking an array out of a tuple
    costs a reference count (an atomic add and its matching subtract), which numba prunes
    inside a function without calls but not around a call; at every model evaluation
    that was a third of a solver's time.
    """
    _field(
        pose[0],
        pose[1],
        pose[2],
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
        m[5],
        m[6],
        m[7],
        m[8],
        m[9],
        m[10],
        m[11],
        m[12],
        h_out,
        jac_out,
        outside,
        ws,
        True,
    )


@njit(cache=True)
def predict_many(
    poses,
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
    jac_out,
    outside,
):
    """Vectorized :func:`predict_ws` over poses (N, 3) into h_out (N, C), jac_out (N, C, 3)."""
    ws = workspace(sensor_xy.shape[0], hmax)
    for i in range(poses.shape[0]):
        predict_ws(
            poses[i],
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
            h_out[i],
            jac_out[i],
            outside[i],
            ws,
        )
