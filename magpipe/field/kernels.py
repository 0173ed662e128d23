"""Numba kernels of the Fourier field model: readings and Jacobian at one pose.

No checks in here: shapes and dtypes are fixed by :class:`magpipe.field.model.FieldModel`,
which validates once and hands its arrays to every solver.

A model has, per sensor ``s`` and world field component ``j`` (x, y, z), a Fourier
series over the sensor's world position ``P = (X, Y) + R(theta) d_s``::

    F_sj(P) = sum_t coef[s, j, t] * trig(sx_t, m_t k Px) * trig(sy_t, n_t k Py)

with ``trig(0, .) = cos`` and ``trig(1, .) = sin``, ``k = 2 pi / pitch``.  A full
basis (every product) comes in its dense product form instead: ``terms[0] = (-1, L, 0, 0)``,
``terms[1:L+1]`` the compact function list ``(m, sx, m, sx)`` and ``coef[s, j]`` the
flattened L x L matrix C with ``F = f_x^T C f_y`` (regular loops, no index per term).  A channel
reads the body-frame component of its sensor's field plus an offset::

    x axis:  off + cos(theta) F_x + sin(theta) F_y
    y axis:  off - sin(theta) F_x + cos(theta) F_y
    z axis:  off + F_z

An optional residual map per sensor and component (a uniform cubic B-spline over
world X, Y) adds to ``F_sj`` where it is defined (calibrated field models).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["predict_ws", "predict_m", "workspace", "predict_many"]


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
    h_out,
    jac_out,
    outside,
    ws,
):
    """Fill ``h_out`` (C,) readings in V and ``jac_out`` (C, 3) dV/d(X mm, Y mm, theta rad).

    ``outside[s]`` is set to 1 where sensor s lies outside its residual map (map ignored
    there).  ``ws`` is a work array from :func:`workspace` (no allocation per call).
    """
    n_sensors = sensor_xy.shape[0]
    n_terms = terms.shape[0]
    X = pose[0]
    Y = pose[1]
    th = pose[2]
    F = ws[0]
    dFx = ws[1]
    dFy = ws[2]
    dPth = ws[3]
    tx = ws[4, 0]  # [cos(h kx) for h in 0..hmax] + [sin(h kx) ...]
    ty = ws[4, 1]
    tdx = ws[4, 2]
    tdy = ws[5, 0]
    tcx = tx[: hmax + 1]
    tsx = tx[hmax + 1 :]
    tcy = ty[: hmax + 1]
    tsy = ty[hmax + 1 :]
    rot = ws[6]
    cache = ws[7, 0]
    gx = ws[8, 0]
    gdx = ws[8, 1]
    gy = ws[8, 2]
    gdy = ws[8, 3]
    dense = terms[0, 0] < 0
    nl = terms[0, 1] if dense else 0
    F[:, :] = 0.0
    dFx[:, :] = 0.0
    dFy[:, :] = 0.0
    # what depends on theta alone is cached: solvers call this many times at one theta
    if cache[1] != 1.0 or cache[0] != th:
        c = np.cos(th)
        s = np.sin(th)
        cache[0] = th
        cache[1] = 1.0
        cache[2] = c
        cache[3] = s
        for si in range(n_sensors):
            dx = sensor_xy[si, 0]
            dy = sensor_xy[si, 1]
            ox = c * dx - s * dy
            oy = s * dx + c * dy
            rot[si, 0] = np.cos(k * ox)
            rot[si, 1] = np.sin(k * ox)
            rot[si, 2] = np.cos(k * oy)
            rot[si, 3] = np.sin(k * oy)
            rot[si, 4] = ox
            rot[si, 5] = oy
            dPth[si, 0] = -oy
            dPth[si, 1] = ox
            # world components this sensor needs: x/y channels mix Fx, Fy; z reads Fz
            j0 = 3
            j1 = -1
            for ci in range(ch_sensor.shape[0]):
                if ch_sensor[ci] == si:
                    lo = 0 if ch_axis[ci] < 2 else 2
                    hi = 1 if ch_axis[ci] < 2 else 2
                    j0 = min(j0, lo)
                    j1 = max(j1, hi)
            rot[si, 6] = j0
            rot[si, 7] = j1
    c = cache[2]
    s = cache[3]
    ckx = np.cos(k * X)
    skx = np.sin(k * X)
    cky = np.cos(k * Y)
    sky = np.sin(k * Y)
    use_map = map_coef.shape[2] > 0
    for si in range(n_sensors):
        j0 = int(rot[si, 6])
        j1 = int(rot[si, 7])
        px = X + rot[si, 4]
        py = Y + rot[si, 5]
        c1x = ckx * rot[si, 0] - skx * rot[si, 1]
        s1x = skx * rot[si, 0] + ckx * rot[si, 1]
        c1y = cky * rot[si, 2] - sky * rot[si, 3]
        s1y = sky * rot[si, 2] + cky * rot[si, 3]
        # tables over harmonics h: [cos(h kx) | sin(h kx)] and their d/dx
        tcx[0] = 1.0
        tsx[0] = 0.0
        tcy[0] = 1.0
        tsy[0] = 0.0
        tdx[0] = 0.0
        tdx[hmax + 1] = 0.0
        tdy[0] = 0.0
        tdy[hmax + 1] = 0.0
        for h in range(1, hmax + 1):
            cx = tcx[h - 1] * c1x - tsx[h - 1] * s1x
            sx_ = tsx[h - 1] * c1x + tcx[h - 1] * s1x
            cy = tcy[h - 1] * c1y - tsy[h - 1] * s1y
            sy_ = tsy[h - 1] * c1y + tcy[h - 1] * s1y
            tcx[h] = cx
            tsx[h] = sx_
            tcy[h] = cy
            tsy[h] = sy_
            hk = h * k
            tdx[h] = -hk * sx_
            tdx[hmax + 1 + h] = hk * cx
            tdy[h] = -hk * sy_
            tdy[hmax + 1 + h] = hk * cy
        if dense:
            # product form F = fx^T C fy over the compact function list (full basis)
            for a in range(nl):
                ia = terms[1 + a, 0] + terms[1 + a, 1] * (hmax + 1)
                gx[a] = tx[ia]
                gdx[a] = tdx[ia]
                gy[a] = ty[ia]
                gdy[a] = tdy[ia]
            for j in range(j0, j1 + 1):
                fj = 0.0
                fxj = 0.0
                fyj = 0.0
                for a in range(nl):
                    u = 0.0
                    w = 0.0
                    row = a * nl
                    for b in range(nl):
                        cc = coef[si, j, row + b]
                        u += cc * gy[b]
                        w += cc * gdy[b]
                    fj += gx[a] * u
                    fxj += gdx[a] * u
                    fyj += gx[a] * w
                F[si, j] += fj
                dFx[si, j] += fxj
                dFy[si, j] += fyj
        else:
            # all three components in registers (coefficients of unused ones are zero)
            f0 = f1 = f2 = 0.0
            x0 = x1 = x2 = 0.0
            y0 = y1 = y2 = 0.0
            h1 = hmax + 1
            for t in range(n_terms):
                ix = terms[t, 0] + terms[t, 1] * h1
                iy = terms[t, 2] + terms[t, 3] * h1
                fx = tx[ix]
                fy = ty[iy]
                phi = fx * fy
                phx = tdx[ix] * fy
                phy = fx * tdy[iy]
                a0 = coef[si, 0, t]
                a1 = coef[si, 1, t]
                a2 = coef[si, 2, t]
                f0 += a0 * phi
                f1 += a1 * phi
                f2 += a2 * phi
                x0 += a0 * phx
                x1 += a1 * phx
                x2 += a2 * phx
                y0 += a0 * phy
                y1 += a1 * phy
                y2 += a2 * phy
            F[si, 0] = f0
            F[si, 1] = f1
            F[si, 2] = f2
            dFx[si, 0] = x0
            dFx[si, 1] = x1
            dFx[si, 2] = x2
            dFy[si, 0] = y0
            dFy[si, 1] = y1
            dFy[si, 2] = y2
        outside[si] = 0
        if use_map:
            gu = (px - map_origin[si, 0]) / map_step
            gv = (py - map_origin[si, 1]) / map_step
            iu = int(np.floor(gu))
            iv = int(np.floor(gv))
            # spline support: coefficients iu..iu+3 cover [iu+1, iu+2) in knot units
            if iu < 0 or iv < 0 or iu + 3 >= map_shape[si, 0] or iv + 3 >= map_shape[si, 1]:
                outside[si] = 1
            else:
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
                            ax += cc * du[a] * wv[b]
                            ay += cc * wu[a] * dv[b]
                    F[si, j] += acc
                    dFx[si, j] += ax / map_step
                    dFy[si, j] += ay / map_step
    for ci in range(ch_sensor.shape[0]):
        si = ch_sensor[ci]
        ax = ch_axis[ci]
        gth_x = dFx[si, 0] * dPth[si, 0] + dFy[si, 0] * dPth[si, 1]
        gth_y = dFx[si, 1] * dPth[si, 0] + dFy[si, 1] * dPth[si, 1]
        if ax == 0:
            h_out[ci] = offset[ci] + c * F[si, 0] + s * F[si, 1]
            jac_out[ci, 0] = c * dFx[si, 0] + s * dFx[si, 1]
            jac_out[ci, 1] = c * dFy[si, 0] + s * dFy[si, 1]
            jac_out[ci, 2] = -s * F[si, 0] + c * F[si, 1] + c * gth_x + s * gth_y
        elif ax == 1:
            h_out[ci] = offset[ci] - s * F[si, 0] + c * F[si, 1]
            jac_out[ci, 0] = -s * dFx[si, 0] + c * dFx[si, 1]
            jac_out[ci, 1] = -s * dFy[si, 0] + c * dFy[si, 1]
            jac_out[ci, 2] = -c * F[si, 0] - s * F[si, 1] - s * gth_x + c * gth_y
        else:
            h_out[ci] = offset[ci] + F[si, 2]
            jac_out[ci, 0] = dFx[si, 2]
            jac_out[ci, 1] = dFy[si, 2]
            jac_out[ci, 2] = dFx[si, 2] * dPth[si, 0] + dFy[si, 2] * dPth[si, 1]


@njit(cache=True)
def workspace(n_sensors, hmax):
    """Work array for :func:`predict_ws` (one per thread of calls; holds a theta cache).

    Planes 0-8 are the kernel's; planes 9-11 are scratch for the solvers' small systems.
    """
    return np.zeros((12, max(n_sensors, 4), max(2 * hmax + 2, 8)))


@njit(cache=True, inline="always")  # a call through it costs nothing
def predict_m(pose, m, h_out, jac_out, outside, ws):
    """:func:`predict_ws` with the model as one ModelArrays tuple ``m``."""
    predict_ws(
        pose,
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
        h_out,
        jac_out,
        outside,
        ws,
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
            h_out[i],
            jac_out[i],
            outside[i],
            ws,
        )
