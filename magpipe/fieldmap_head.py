"""The head's physical model fitted with the field maps: per two-axis sensor its offsets, x/y
gain ratio, the angle between its axes and their common rotation, both tilts out of plane and
its position error.

Each channel reads ``offset + g u . R(theta)^T (F + M)(p)``: ``u`` its sensing axis (an
in-plane angle and a tilt, :mod:`magpipe.field.sensor_axes`), ``F`` the plain model (its
vertical component from Laplace's equation), ``M`` the sensor's maps of the world field,
``p`` the sensor's world point (the layout's position plus the position error, turned with
the platen).  Where the run turns, Gauss-Newton passes (:func:`fit_sensor_model`) linearize
the parameters and solve them with the maps in one sparse least squares
(:func:`magpipe.fieldmap_lsq.solve_maps_and_params`); a sensor stops where the next step
would no longer cut its held-out residual, and a last pass refits the maps alone at the
final parameters.

Above the magnets the field is a gradient, so ``F + M`` has no in-plane curl: a penalty holds
the maps to it (:func:`_curl_terms`, its weight chosen from :data:`CURL_CANDIDATES`).  Between
two passes along x the maps must guess how ``Bx`` changes across the track; the curl ties that
to how ``By`` changes along it, which every pass measures.  It also determines the axes' common
rotation, which a map free of it would absorb (a turned axis reads a turned field, and a
turned gradient has a curl).
"""

from __future__ import annotations

import numpy as np

from .field.basis import sensor_world_xy
from .field.bspline import grid_cells, residual_field_v
from .field.model import ResidualMap
from .fieldmap_lsq import (
    NormalEquations,
    curl_rows,
    curvature_penalty,
    design_rows_weighted,
    fold_sets,
    pose_batches,
    solve_maps_and_params,
)

__all__ = ["PHYS_ITER", "PHYS_GAIN", "SENSOR_PARAMS", "SensorModel", "fit_sensor_model"]


PHYS_ITER = 8  # Gauss-Newton passes of the sensor model with the maps, at most
PHYS_GAIN = 0.999  # a pass must cut the held-out residual by 0.1 % for another to follow
SENSOR_PARAMS = (
    "offset_x",
    "offset_y",
    "gain_ratio",
    "axis_angle",
    "tilt_x",
    "tilt_y",
    "position_x",
    "position_y",
    "axis_rotation",
)
# the weights of the maps' curl penalty (_curl_terms) tried per sensor and pass, relative to the
# mean data weight per coefficient (times 1 mm^2) as the smoothing is; the one with the least
# held-out residual between passes is kept.  On the superposed +-5 deg zigzag
# (benchmarks/calibration.py's zz5, 1 mm knots) the held-out score was 2.97 / 1.32 / 1.25 / 1.24
# mV at 0 / 10 / 100 / 1000; with 4 mm knots on a potential field the model's own terms hold
# (tests/test_sensor_model.py) it was 1.09 / 1.15 / 2.96 / 9.81 mV: coarse knots cannot be
# curl-free and fit the data
CURL_CANDIDATES = (0.0, 10.0, 100.0, 1000.0)


def _axis_derivs(axis, delta, tau):
    """u, du/d(delta), du/d(tau) (3,) of an in-plane axis (see magpipe.field.sensor_axes)."""
    phi = (0.0 if axis == "x" else np.pi / 2) + delta
    ct, st, cp, sp_ = np.cos(tau), np.sin(tau), np.cos(phi), np.sin(phi)
    return (
        np.array([ct * cp, ct * sp_, st]),
        np.array([-ct * sp_, ct * cp, 0.0]),
        np.array([-st * cp, -st * sp_, ct]),
    )


def _body(v, c, s):
    """World vectors (n, 3) in the platen frame at headings with cos c, sin s (n,)."""
    return np.column_stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]])


class SensorModel:
    """The physical parameters of one two-axis sensor (channels x then y): offsets, the
    gain ratio rho (ln g_x = rho / 2, ln g_y = -rho / 2), the axes' angle nu and their common
    rotation psi (delta_x = psi + nu / 2, delta_y = psi - nu / 2), tilts and the position
    error (body frame, mm)."""

    def __init__(self, offsets):
        self.p = np.zeros(len(SENSOR_PARAMS))
        self.p[0:2] = offsets
        self.curl_weight = 0.0  # the maps' curl penalty chosen (CURL_CANDIDATES)

    def channel(self, ai):
        sgn = 1.0 if ai == 0 else -1.0
        g = np.exp(sgn * self.p[2] / 2)
        return self.p[ai], g, self.p[8] + sgn * self.p[3] / 2, self.p[4 + ai], sgn


def _world(base, si, cz, qx, qy, rm):
    """World field (n, 3) of the base model (z by Laplace) plus the current map at world points."""
    from .field.basis import basis_matrix

    phi = basis_matrix(base.terms, 2 * np.pi / base.pitch_mm, qx, qy)
    f = np.column_stack([phi @ base.coef[si, 0], phi @ base.coef[si, 1], phi @ cz])
    if rm is not None:
        f[:, :2] += residual_field_v(rm, si, qx, qy)[0][:, :2]
    return f


def _curl_terms(base, si, cz, origin, step, shape):
    """(C'C, C'f) of the curl penalty on one sensor's maps ``m``: above the magnets the field is
    a gradient, so the in-plane curl of the plain model ``F`` plus the maps is zero, and
    ``|C m + f|^2`` (``C`` the maps' curl, ``f`` the plain model's, V/mm) is penalized.  A
    pass along x measures dBy/dx, and so the cross-track dBx/dy the maps must interpolate
    between passes.  The sensor's common axis rotation must be fitted with it: a turned axis
    reads a turned field, whose curl is the field's divergence times the angle's sine."""
    c, px, py = curl_rows(origin, step, shape)
    f = _plain_curl(base, si, cz, px, py)
    return (c.T @ c).tocsc(), c.T @ f


def _plain_curl(base, si, cz, px, py, h=1e-3):
    """The in-plane curl ``dFy/dx - dFx/dy`` (V/mm) of a sensor's plain model at world points."""

    def comp(j, dx, dy):
        return _world(base, si, cz, px + dx, py + dy, None)[:, j]

    return (comp(1, h, 0) - comp(1, -h, 0) - comp(0, 0, h) + comp(0, 0, -h)) / (2 * h)


def _accumulate(
    source, base, step, origin, shape, coef, models, cz, which, path, fit_position, block_mm=None
):
    """Normal equations (two per sensor in ``which``) of the readings, linearized at the
    sensors' current parameters ``models`` and maps ``coef``: the maps' coefficients (whole)
    and the parameters' steps."""
    sensors = base.layout.sensors
    ch0 = np.cumsum([0] + [len(s.axes) for s in sensors])
    rm = ResidualMap(step, origin, coef, {})
    hstep = 1e-3
    n_folds = fold_sets(block_mm)[0]
    nes = {si: [NormalEquations(n_folds), NormalEquations(n_folds)] for si in which}
    for poses, readings, fold_of in pose_batches(source, path, block_mm, sensors):
        c, s_ = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        for si in which:
            sm, sen = models[si], sensors[si]
            q = sensor_world_xy(poses, sen.x_mm + sm.p[6], sen.y_mm + sm.p[7])
            *_, inside = grid_cells(q[:, 0], q[:, 1], origin[si], step, shape)
            w = _world(base, si, cz[si], q[:, 0], q[:, 1], rm)
            wf = _world(base, si, cz[si], q[:, 0], q[:, 1], None)
            # the position's column from the plain field's gradient: a map fitted at a low
            # smoothing is rough between the passes, and its gradient would feed that
            # roughness back into the position and the maps (A_x held out 19 mV on the
            # crossed +-5 deg zigzag); the maps are ~1 % of the field, and a last pass
            # refits them at the final position
            dwx = (
                _world(base, si, cz[si], q[:, 0] + hstep, q[:, 1], None)
                - _world(base, si, cz[si], q[:, 0] - hstep, q[:, 1], None)
            ) / (2 * hstep)
            dwy = (
                _world(base, si, cz[si], q[:, 0], q[:, 1] + hstep, None)
                - _world(base, si, cz[si], q[:, 0], q[:, 1] - hstep, None)
            ) / (2 * hstep)
            b, bf, bdx, bdy = (_body(v, c, s_) for v in (w, wf, dwx, dwy))
            for ai, axis in enumerate(sen.axes[:2]):
                o, g, delta, tau, sgn = sm.channel(ai)
                u, ud, ut = _axis_derivs(axis, delta, tau)
                gu = g * u
                hb = b @ gu
                y = readings[:, ch0[si] + ai] - o - bf @ gu
                extra = np.zeros((len(y), len(SENSOR_PARAMS)))
                extra[:, ai] = 1.0
                extra[:, 2] = sgn * 0.5 * hb
                extra[:, 3] = sgn * 0.5 * g * (b @ ud)
                extra[:, 4 + ai] = g * (b @ ut)
                extra[:, 8] = g * (b @ ud)
                if fit_position:
                    dhx, dhy = bdx @ gu, bdy @ gu
                    extra[:, 6] = dhx * c + dhy * s_
                    extra[:, 7] = -dhx * s_ + dhy * c
                fx = gu[0] * c - gu[1] * s_
                fy = gu[0] * s_ + gu[1] * c
                for fold in range(n_folds):
                    sel = inside & np.isfinite(y) & (fold_of == fold)
                    if sel.any():
                        a = design_rows_weighted(
                            q[sel, 0], q[sel, 1], origin[si], step, shape, [fx[sel], fy[sel]], extra[sel]
                        )
                        nes[si][ai].add(a, y[sel], fold)
    return nes


def fit_sensor_model(
    source,
    base,
    step,
    origin,
    shape,
    coef0,
    smooth,
    weights,
    phys,
    path,
    auto_smooth=True,
    fit_position=False,
    block_mm=None,
    final_smooth=None,
    curl_weights=CURL_CANDIDATES,
):
    """Gauss-Newton of each two-axis sensor's physical model (``phys``: sensor indices)
    together with its maps, from the plain maps ``coef0``; returns (coef, models, normals of
    the last pass, the last pass's solutions (the choices' training rows, all rows, the noise's
    training rows), the passes' parameters).

    A sensor stops at the pass whose step would no longer cut its held-out residual (by
    :data:`PHYS_GAIN`; every 5th sample held out), staying where the step before led; a last
    pass refits the maps alone at the final parameters, smoothed by ``final_smooth`` (the
    maps' own choice, whole stretches of track held out; default ``smooth``).  Each pass,
    and the last pass again at its own smoothing, first picks per sensor the curl penalty's
    weight from ``curl_weights`` by the held-out residual with whole stretches of track held
    out (where the curl helps: between passes); at weight 0 the axes' common rotation is not
    fitted (the maps would absorb it)."""
    from .field.sensor_axes import laplace_z

    lay = base.layout
    sensors = lay.sensors
    k = 2 * np.pi / base.pitch_mm
    ch0 = np.cumsum([0] + [len(s.axes) for s in sensors])
    cz = {si: laplace_z(base.terms, base.coef[si, 0], base.coef[si, 1], k) for si in phys}
    models = {si: SensorModel(base.offset_v[ch0[si] : ch0[si] + 2]) for si in phys}
    coef = coef0.copy()
    n_map = shape[0] * shape[1] * 2
    pen = curvature_penalty(shape[0], shape[1], 2)
    fitted = np.array([True] * 6 + [fit_position] * 2 + [True])
    curl = {si: _curl_terms(base, si, cz[si], origin[si], step, shape) for si in phys if any(curl_weights)}
    history = []
    n_folds, train, test, train_n, test_n = fold_sets(block_mm)
    every = tuple(range(n_folds))
    final_smooth = smooth if final_smooth is None else final_smooth
    best, done = {}, set()  # best: sensor -> the held-out score its last step predicted

    def solve(nes_s, si, folds, free, sm=smooth, kappa=None):
        wts = weights[ch0[si] : ch0[si] + 2]
        kappa = models[si].curl_weight if kappa is None else kappa
        if kappa == 0:  # the common rotation is the maps' without the curl
            free = free & (np.arange(len(SENSOR_PARAMS)) != 8)
        cu = None if kappa == 0 else (*curl[si], kappa)
        return solve_maps_and_params(nes_s, wts, pen, sm[sensors[si].id], folds, n_map, free, cu)

    def held_out(nes_s, si, c, folds):
        wts = weights[ch0[si] : ch0[si] + 2]
        return sum(ne.ss(c, folds) * w for ne, w in zip(nes_s, wts, strict=True))

    for _ in range(PHYS_ITER):
        todo = [si for si in phys if si not in done]
        if not todo:
            break
        nes = _accumulate(
            source, base, step, origin, shape, coef, models, cz, todo, path, fit_position, block_mm
        )
        for si in todo:
            if len(curl_weights) > 1:
                models[si].curl_weight = min(
                    curl_weights,
                    key=lambda kp: held_out(nes[si], si, solve(nes[si], si, train, fitted, kappa=kp), test),
                )
            else:
                models[si].curl_weight = curl_weights[0]
            # the held-out residual of this pass's step (a solve on the training rows; every
            # 5th sample held out, as the head's smoothing was chosen)
            score = held_out(nes[si], si, solve(nes[si], si, train_n, fitted), test_n)
            if si in best and score >= PHYS_GAIN * best[si]:
                done.add(si)  # this step would not help: stay where the last one led
                continue
            best[si] = score
            sol = solve(nes[si], si, every, fitted)
            grid = sol[:n_map].reshape(shape[0], shape[1], 2)
            coef[si, 0], coef[si, 1] = grid[:, :, 0], grid[:, :, 1]
            models[si].p = models[si].p + sol[n_map:]
        history.append({sensors[si].id: models[si].p.tolist() for si in phys})
    # the maps alone at the final parameters (a step's maps were fitted before its move)
    nes = _accumulate(source, base, step, origin, shape, coef, models, cz, phys, path, fit_position, block_mm)
    sols = {}
    none = np.zeros(len(SENSOR_PARAMS), bool)
    for si in phys:
        if len(curl_weights) > 1:  # the curl's weight again, at the maps' own smoothing
            models[si].curl_weight = min(
                curl_weights,
                key=lambda kp: held_out(nes[si], si, solve(nes[si], si, train, none, final_smooth, kp), test),
            )
        c_tr, sol = (
            solve(nes[si], si, train, none, final_smooth),
            solve(nes[si], si, every, none, final_smooth),
        )
        c_n = c_tr if train_n == train else solve(nes[si], si, train_n, none, final_smooth)
        sols[si] = (c_tr, sol, c_n)
        grid = sol[:n_map].reshape(shape[0], shape[1], 2)
        coef[si, 0], coef[si, 1] = grid[:, :, 0], grid[:, :, 1]
    return coef, models, nes, sols, history
