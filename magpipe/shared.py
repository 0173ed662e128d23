"""A physically shared field model: one field map of the array, gains, offsets, misalignments.

The per-sensor fit (:mod:`magpipe.fit`) gives every sensor a world field of its own.  All
sensors see one array, so this fits, over the same basis terms, for channel ``c`` (axis ``a``
of sensor ``s``) at the reference pose ``(X, Y, theta)``::

    v_c = o_c + g_c * u_a(theta + delta_s) . F(P_s),    P_s = (X, Y) + R(theta) (d_s + e_s)

``F = (Fx, Fy, Fz)`` is the array's world field (a Fourier series per component, V at unit
gain), ``o_c``, ``g_c`` the channel's offset and gain, ``delta_s`` the sensor's in-plane axis
misalignment and, with ``positions=True``, ``e_s`` the error of its body-frame position
``d_s``; ``u_x(phi) = (cos phi, sin phi, 0)``, ``u_y(phi) = (-sin phi, cos phi, 0)``,
``u_z = (0, 0, 1)`` as in the kernels.  Rows with a ``z_mm`` reference are scaled by each
term's gap decay, as in the per-sensor fit, so logs at several gaps fit together.

The readings are bilinear in (g, F): the fit is Gauss-Newton with Levenberg-Marquardt
damping on all parameters at once, started by the linear solve for F and o at g = 1,
delta = e = 0 (one variable-projection step).  Exact degeneracies of the readings are pinned
by gauge constraints, held by stepping in their null space:

* mean gain of the in-plane (x, y) channels = 1, and of the z channels = 1 (F takes the scale);
* mean misalignment of the in-plane sensors = 0 (F takes a common rotation of its components).

Two more are broken only by rotation (of the platen, or between the sensors' misalignments):
the ratio of the x to the y channels' mean gain, and (``positions=True``) the sensors' mean
position error.  Where the log fixes one worse than ``XY_RATIO_STD`` / ``SHIFT_STD_MM``
(1 sigma) it is pinned as well (mean x gain = mean y gain = 1; mean position error = 0), else
fitted; ``gauge`` in the result says which constraints hold.

The result is an ordinary :class:`FieldModel`, so every solver and kernel use it unchanged:
sensor ``s``'s world-field coefficients are ``F_s = diag(g_x, g_y, g_z) R(-delta_s) F(P + e_s)``
taken at theta = 0.  That is exact at every theta for a sensor whose x and y gains are equal
and whose position error is zero; otherwise the kernels' ``R(-theta) F_s`` is off by about
``|g_x - g_y| |theta| |F| + |grad F| |e| |theta|`` (0.35 mV at 5 deg for a 1 % gain difference
in a 0.4 V field).  ``fit_info["shared"]["residual_rms_v"]`` is the exact model's residual,
``fit_info["residual_rms_v"]`` the derived FieldModel's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import ModelError
from .field.basis import basis_matrix, sensor_world_xy
from .field.model import make_terms, world_components
from .field.shared_field import SharedField, mixing, shift_matrix
from .fit_data import (
    MAX_SAMPLES,
    FitResult,
    check_channels,
    check_reference,
    first_batch,
    num_rows,
    residuals,
    subsample,
)
from .fit_per_sensor import select_basis
from .io.log import Log, read_log
from .layout import AXES, load_layout

__all__ = ["SharedFitResult", "fit_shared", "transfer", "XY_RATIO_STD", "SHIFT_STD_MM"]

# a weak gauge is freed where the log fixes it better than pinning would (a mean of a few
# sensors' 1 % gains or tens of um position errors is off by about this much)
XY_RATIO_STD = 2e-3
SHIFT_STD_MM = 0.01
_WEAK_NAMES = {"xy_ratio": "x/y gain ratio", "shift": "sensors' mean position error (mm)"}
_BATCH_ROWS = 20_000
_WARM_SAMPLES = 200_000  # iterate on a strided subsample first, polish on all samples
_MAX_ITER = 50
_H_COND_LIMIT = 1e14  # of J^T J (the design's condition number squared)


@dataclass
class SharedFitResult(FitResult):
    """A :class:`FitResult` of a shared fit; ``shared`` holds its SharedField."""

    shared: SharedField | None = None

    def summary(self):
        info = self.model.fit_info["shared"]
        lines = [
            super().summary(),
            f"shared field map: {info['n_params']} parameters (a per-sensor fit has "
            f"{info['n_params_per_sensor']}), {info['iterations']} iterations, gauge: "
            + "; ".join(info["gauge"]),
        ]
        lines.append("gain: " + ", ".join(f"{c} {g:.5f}" for c, g in info["gain"].items()))
        if info["misalign_rad"]:
            lines.append(
                "misalignment: "
                + ", ".join(f"{s} {np.rad2deg(d):.3f} deg" for s, d in info["misalign_rad"].items())
            )
        if info["position_mm"]:
            lines.append(
                "position error: "
                + ", ".join(
                    f"{s} ({e[0] * 1e3:.1f}, {e[1] * 1e3:.1f}) um" for s, e in info["position_mm"].items()
                )
            )
        lines.append(
            "shared-model residual rms per channel: "
            + ", ".join(f"{c} {1e3 * v:.3f} mV" for c, v in info["residual_rms_v"].items())
        )
        return "\n".join(lines)


def _basis_grad(terms, k, px, py):
    """d basis / d Px and d Py (N, T) at world points."""
    m, sx, n, sy = terms.T
    flip_x = np.column_stack([m, 1 - sx, n, sy])
    flip_y = np.column_stack([m, sx, n, 1 - sy])
    fx = np.where(sx == 0, -1.0, 1.0) * m * k
    fy = np.where(sy == 0, -1.0, 1.0) * n * k
    return (basis_matrix(flip_x, k, px, py) * fx, basis_matrix(flip_y, k, px, py) * fy)


class _Problem:
    """Parameter layout of a shared fit: [F per fitted component | o | g | delta | e]."""

    def __init__(self, layout, terms, gap_mm, positions):
        self.layout, self.terms, self.gap = layout, terms, gap_mm
        self.k = 2 * np.pi / layout.pitch_mm
        self.positions = positions
        n_t, n_c, n_s = len(terms), len(layout.channels), len(layout.sensors)
        self.comps = sorted(set().union(*(world_components(s.axes) for s in layout.sensors)))
        p = 0
        self.a = {}
        for j in self.comps:
            self.a[j] = np.arange(p, p + n_t)
            p += n_t
        self.o = np.arange(p, p + n_c)
        self.g = np.arange(p + n_c, p + 2 * n_c)
        p += 2 * n_c
        self.inplane = [si for si, s in enumerate(layout.sensors) if {"x", "y"} & set(s.axes)]
        self.d = np.full(n_s, -1)
        self.d[self.inplane] = np.arange(p, p + len(self.inplane))
        p += len(self.inplane)
        self.e = np.arange(p, p + 2 * n_s).reshape(n_s, 2) if positions else None
        p += 2 * n_s if positions else 0
        self.n = p

    def start(self):
        x = np.zeros(self.n)
        x[self.g] = 1.0
        return x

    def unpack(self, x):
        a = np.zeros((3, len(self.terms)))
        for j, ix in self.a.items():
            a[j] = x[ix]
        delta = np.where(self.d >= 0, x[np.maximum(self.d, 0)], 0.0)
        e = x[self.e] if self.positions else np.zeros((len(self.layout.sensors), 2))
        return a, x[self.o], x[self.g], delta, e

    def gauge(self, pinned):
        """Constraint rows G (m, n) with G x = const, and their descriptions.

        ``pinned``: the weak gauges (see :meth:`weak`) held too.
        """
        ax = np.array(self.layout.channel_axis)
        rows, names = [], []

        def mean_row(ix, name):
            r = np.zeros(self.n)
            r[ix] = 1.0 / len(ix)
            rows.append(r)
            names.append(name)

        if "xy_ratio" in pinned:
            mean_row(self.g[ax == 0], "mean x-channel gain = 1")
            mean_row(self.g[ax == 1], "mean y-channel gain = 1")
        elif np.any(ax < 2):
            mean_row(self.g[ax < 2], "mean in-plane channel gain = 1")
        if np.any(ax == 2):
            mean_row(self.g[ax == 2], "mean z-channel gain = 1")
        if self.inplane:
            mean_row(self.d[self.inplane], "mean misalignment = 0")
        if "shift" in pinned:
            mean_row(self.e[:, 0], "mean position error x = 0")
            mean_row(self.e[:, 1], "mean position error y = 0")
        return np.array(rows).reshape(-1, self.n), names

    def weak(self):
        """Near-degeneracies that only rotation breaks: name -> (directions (k, n), tolerance).

        ``xy_ratio``: mean x-channel gain - mean y-channel gain; ``shift``: the sensors' mean
        position error (a common shift is a shift of the map but for its rotation).
        """
        ax = np.array(self.layout.channel_axis)
        out = {}
        if np.any(ax == 0) and np.any(ax == 1):
            v = np.zeros(self.n)
            v[self.g[ax == 0]] = 1.0 / np.sum(ax == 0)
            v[self.g[ax == 1]] = -1.0 / np.sum(ax == 1)
            out["xy_ratio"] = (v[None], XY_RATIO_STD)
        if self.positions:
            v = np.zeros((2, self.n))
            for b in (0, 1):
                v[b, self.e[:, b]] = 1.0 / len(self.e)
            out["shift"] = (v, SHIFT_STD_MM)
        return out


# per axis: the field weights u_a (and d u_a / d delta) as functions of (cos, sin) of
# theta + delta, and the map-block pairs (j, j2) of J^T J as products of those weights
_WEIGHTS = {
    "x": (lambda c, s: {0: c, 1: s}, lambda c, s: {0: -s, 1: c}),
    "y": (lambda c, s: {0: -s, 1: c}, lambda c, s: {0: -c, 1: -s}),
    "z": (lambda c, s: {2: 1.0}, lambda c, s: {}),
}
_PAIRS = {
    "x": ((0, 0, "cc", 1.0), (0, 1, "cs", 1.0), (1, 1, "ss", 1.0)),
    "y": ((0, 0, "ss", 1.0), (0, 1, "cs", -1.0), (1, 1, "cc", 1.0)),
    "z": ((2, 2, "11", 1.0),),
}


def _pass(data, prob, x):
    """Residual sum of squares per channel, counts, J^T J and J^T r over the data.

    The map block of J^T J (the bulk of the work) is built from three weighted Gram
    matrices of the basis per sensor, which its x and y channels share.
    """
    poses_all, rd_all, z_all = data
    a, o, g, delta, e = prob.unpack(x)
    n_c = len(prob.layout.channels)
    hh, bb = np.zeros((prob.n, prob.n)), np.zeros(prob.n)
    ss, cnt = np.zeros(n_c), np.zeros(n_c)
    hk = prob.k * np.hypot(prob.terms[:, 0], prob.terms[:, 2])
    for i0 in range(0, len(poses_all), _BATCH_ROWS):
        poses = poses_all[i0 : i0 + _BATCH_ROWS]
        rd = rd_all[i0 : i0 + _BATCH_ROWS]
        decay = None
        if z_all is not None:
            decay = np.exp(-hk[None, :] * (z_all[i0 : i0 + _BATCH_ROWS] - prob.gap)[:, None])
        c, sn = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        col = 0
        for si, s in enumerate(prob.layout.sensors):
            pw = sensor_world_xy(poses, s.x_mm + e[si, 0], s.y_mm + e[si, 1])
            phi = basis_matrix(prob.terms, prob.k, pw[:, 0], pw[:, 1])
            grads = _basis_grad(prob.terms, prob.k, pw[:, 0], pw[:, 1]) if prob.positions else None
            if decay is not None:
                phi = phi * decay
                if grads is not None:
                    grads = (grads[0] * decay, grads[1] * decay)
            f = phi @ a.T
            if grads is not None:  # the field's gradient (N, 3) along world x and y
                fgx, fgy = grads[0] @ a.T, grads[1] @ a.T
            ca, sa = np.cos(poses[:, 2] + delta[si]), np.sin(poses[:, 2] + delta[si])
            prods = {"cc": ca * ca, "cs": ca * sa, "ss": sa * sa, "11": np.ones(len(ca))}
            grams = {}
            for ai, axis in enumerate(s.axes):
                ch = col + ai
                w, wd = (fn(ca, sa) for fn in _WEIGHTS[axis])
                wf = sum(wj * f[:, j] for j, wj in w.items())
                r = rd[:, ch] - o[ch] - g[ch] * wf
                ok = np.isfinite(r)
                ss[ch] += np.sum(r[ok] ** 2)
                cnt[ch] += ok.sum()
                # the channel's other columns: offset, gain, misalignment, position
                cols = [prob.o[ch : ch + 1], prob.g[ch : ch + 1]]
                blocks = [np.ones((len(r), 1)), wf[:, None]]
                if prob.d[si] >= 0:
                    cols.append(prob.d[si : si + 1])
                    blocks.append(g[ch] * sum(wj * f[:, j] for j, wj in wd.items())[:, None])
                if grads is not None:
                    gx = sum(wj * fgx[:, j] for j, wj in w.items())
                    gy = sum(wj * fgy[:, j] for j, wj in w.items())
                    cols.append(prob.e[si])
                    blocks.append(g[ch] * np.column_stack([gx * c + gy * sn, -gx * sn + gy * c]))
                all_rows = ok.all()
                jn, ixn = np.hstack(blocks)[ok], np.concatenate(cols)
                ph, rk = (phi, r) if all_rows else (phi[ok], r[ok])
                for j, j2, kind, sign in _PAIRS[axis]:
                    if not all_rows:
                        gm = (ph * prods[kind][ok, None]).T @ ph
                    elif kind in grams:
                        gm = grams[kind]
                    else:
                        gm = grams[kind] = (phi * prods[kind][:, None]).T @ phi
                    hh[np.ix_(prob.a[j], prob.a[j2])] += sign * g[ch] ** 2 * gm
                    if j != j2:
                        hh[np.ix_(prob.a[j2], prob.a[j])] += sign * g[ch] ** 2 * gm.T
                for j, wj in w.items():
                    ja = ph * (g[ch] * np.broadcast_to(wj, ok.shape)[ok])[:, None]
                    cross = ja.T @ jn
                    hh[np.ix_(prob.a[j], ixn)] += cross
                    hh[np.ix_(ixn, prob.a[j])] += cross.T
                    bb[prob.a[j]] += ja.T @ rk
                hh[np.ix_(ixn, ixn)] += jn.T @ jn
                bb[ixn] += jn.T @ rk
            col += len(s.axes)
    return ss, cnt, hh, bb


def _null_space(gm, n):
    import scipy.linalg

    return scipy.linalg.null_space(gm) if len(gm) else np.eye(n)


def _reduced_cond(hz):
    d = np.sqrt(np.diag(hz))
    if np.any(d == 0):
        return np.inf
    ev = np.linalg.eigvalsh(hz / d[:, None] / d[None, :])
    return float(ev[-1] / ev[0]) if ev[0] > 0 else np.inf


def _lm(data, prob, x, gm, max_iter=_MAX_ITER, tol=1e-10):
    """Levenberg-Marquardt in the null space of the gauge rows ``gm``."""
    ss, cnt, hh, bb = _pass(data, prob, x)
    cost = ss.sum()
    z = _null_space(gm, prob.n)
    lam, it, converged = 1e-3, 0, False
    while it < max_iter:
        it += 1
        hz = z.T @ hh @ z
        try:
            step = z @ np.linalg.solve(hz + lam * np.diag(np.diag(hz)), z.T @ bb)
        except np.linalg.LinAlgError:
            lam *= 10
            continue
        new = _pass(data, prob, x + step)
        new_cost = new[0].sum()
        # converged when the cost no longer moves (up or down) by more than rounding
        converged = abs(cost - new_cost) <= tol * cost
        if new_cost <= cost:
            x, cost, (ss, cnt, hh, bb) = x + step, new_cost, new
            lam = max(lam / 10, 1e-9)
        else:
            lam *= 10
        if converged or lam > 1e10:
            break
    return x, ss, cnt, hh, it, converged


def _covariance(hh, gm, sigma2):
    """Covariance of the parameters (n, n) under the gauge rows, and the condition number
    of the normal matrix in their null space (the covariance is inf where that is singular)."""
    z = _null_space(gm, len(hh))
    hz = z.T @ hh @ z
    cond = _reduced_cond(hz)
    if not cond < _H_COND_LIMIT:
        return np.full((len(hh), len(hh)), np.inf), cond
    return z @ np.linalg.solve(hz, z.T) * sigma2, cond


def _load(source, max_samples, path):
    """The reference rows as arrays (poses (N, 3), readings (N, C), z_mm (N,) or None)."""
    if isinstance(source, Log):
        lg = source if len(source) <= max_samples else subsample(source, max_samples)
    else:
        lg = read_log(source) if num_rows(source) <= max_samples else subsample(source, max_samples)
    check_reference(lg, path)
    poses = lg.ref_pose()
    ok = np.all(np.isfinite(poses), axis=1)
    lg = lg.slice(ok)
    z = lg.reference.get("z_mm")
    return lg, (poses[ok], lg.readings_v, None if z is None else np.asarray(z, float))


def _strided(data, n_max):
    step = max(1, len(data[0]) // n_max)
    return tuple(None if a is None else a[::step] for a in data)


def fit_shared(
    source,
    basis="separable",
    harmonics=(1, 5),
    *,
    positions=True,
    gap_mm=None,
    path=None,
    max_samples=MAX_SAMPLES,
):
    """Return the shared fit of a log with reference poses (a :class:`SharedFitResult`):
    one field map of the array, each channel's gain and offset, each sensor's misalignment
    and position error.

    Each Gauss-Newton iteration costs about one per-sensor fit; it takes 5 to 20.

    Parameters
    ----------
    source : Log or log file path
    basis, harmonics : as :func:`magpipe.fit.fit_log` (``auto`` picks them with the
        per-sensor fit's held-out comparison)
    gap_mm : float, the gap the field map holds at (default: the layout's)
    max_samples : a longer log is fitted on an evenly strided subsample
    positions : also fit each sensor's body-frame position error, mm (without it a 0.1 mm
        placement error leaves mV of residual, as the map cannot place the sensor)

    Returns
    -------
    SharedFitResult, a FitResult whose model is an ordinary FieldModel derived from the
    shared field; ``model.fit_info["shared"]`` holds the field map, gains, offsets,
    misalignments, their standard errors, the gauge and the exact model's residuals.
    """
    path = path if path is not None else ("<log>" if isinstance(source, Log) else str(source))
    layout = first_batch(source, path).layout
    check_channels(source, layout, path)
    gap = float(layout.gap_mm if gap_mm is None else gap_mm)
    basis, harmonics, candidates = select_basis(source, layout, basis, harmonics, gap, path)
    harmonics = tuple(sorted(int(h) for h in harmonics))
    terms = make_terms(basis, harmonics)
    prob = _Problem(layout, terms, gap, positions)
    lg, data = _load(source, max_samples, path)
    warm = _strided(data, _WARM_SAMPLES)

    # start: the linear problem in F and o at unit gains, no misalignment
    x = prob.start()
    _, _, hh, bb = _pass(warm, prob, x)
    lin = np.concatenate([*prob.a.values(), prob.o])
    sub = hh[np.ix_(lin, lin)]
    if _reduced_cond(sub) > _H_COND_LIMIT:
        raise ModelError(
            "the reference cannot determine the shared field map (too little of "
            "the array covered); record a run that covers at least one pitch in "
            "x and y (a raster or zigzag)",
            path=path,
        )
    x[lin] = np.linalg.solve(sub, bb[lin])

    weak = prob.weak()
    gm, gauge = prob.gauge(pinned=set(weak))
    if len(warm[0]) < len(data[0]):
        x, *_ = _lm(warm, prob, x, gm)
    x, ss, cnt, hh, iters, converged = _lm(data, prob, x, gm)
    if weak:  # free the weak gauges the log determines (through rotation)
        gm_free, _ = prob.gauge(pinned=set())
        sigma2 = ss.sum() / max(cnt.sum() - prob.n + len(gm_free), 1)
        cov, cond = _covariance(hh, gm_free, sigma2)
        pinned = {
            name
            for name, (v, tol) in weak.items()
            if not cond < _H_COND_LIMIT or np.sqrt(np.einsum("ij,jk,ik->i", v, cov, v)).max() > tol
        }
        if len(pinned) < len(weak):
            gm, gauge = prob.gauge(pinned)
            x, ss, cnt, hh, more, converged = _lm(data, prob, x, gm)
            iters += more
        gauge = gauge + [
            f"(the log does not fix the {_WEAK_NAMES[n]} to {weak[n][1]:g})" for n in sorted(pinned)
        ]
    n_free = prob.n - len(gm)
    sigma2 = ss.sum() / max(cnt.sum() - n_free, 1)
    cov, cond = _covariance(hh, gm, sigma2)
    if not np.isfinite(cond) or cond > _H_COND_LIMIT:
        raise ModelError(
            f"the reference cannot determine the shared model (condition number "
            f"{np.sqrt(cond):.3g}); record a run that covers at least one pitch "
            "in x and y, with rotation if the sensors read x and y",
            path=path,
        )
    std = np.sqrt(np.maximum(np.diag(cov), 0))
    shared = _shared_field(prob, x, basis, harmonics)
    rms = np.sqrt(ss / np.maximum(cnt, 1))
    model = shared.field_model(layout, np.maximum(rms, 1e-9))
    d_ss, d_cnt = residuals(lg, model)
    d_rms = np.sqrt(d_ss / np.maximum(d_cnt, 1))
    model = replace(model, noise_v=np.maximum(d_rms, 1e-9))
    coef_std = _coef_std(prob, x, cov, basis, harmonics, layout)
    chans = layout.channels
    inplane_ids = [layout.sensors[si].id for si in prob.inplane]
    info = {
        **shared.to_dict(),
        "gain_std": dict(zip(chans, std[prob.g].tolist(), strict=True)),
        "offset_std_v": dict(zip(chans, std[prob.o].tolist(), strict=True)),
        "misalign_std_rad": dict(zip(inplane_ids, std[prob.d[prob.inplane]].tolist(), strict=True)),
        "position_std_mm": (
            {s.id: std[prob.e[si]].tolist() for si, s in enumerate(layout.sensors)} if positions else {}
        ),
        "coef_std_v": {AXES[j]: std[prob.a[j]].tolist() for j in prob.comps},
        "residual_rms_v": dict(zip(chans, rms.tolist(), strict=True)),
        "gauge": gauge,
        "n_params": int(n_free),
        "n_params_per_sensor": int(
            sum(len(s.axes) + len(terms) * len(world_components(s.axes)) for s in layout.sensors)
        ),
        "iterations": int(iters),
        "converged": bool(converged),
        "theta_ref_rad": 0.0,
    }
    span = [float(f(data[0][:, i])) for i in (0, 1) for f in (np.min, np.max)]
    fit_info = {
        "residual_rms_v": dict(zip(chans, d_rms.tolist(), strict=True)),
        "condition_number": float(np.sqrt(cond)),
        "n_samples": int(len(data[0])),
        "source": str(path),
        "reference_span_mm": {"x": span[:2], "y": span[2:]},
        "shared": info,
    }
    if candidates:
        fit_info["candidates"] = candidates
    model = replace(model, fit_info=fit_info)
    return SharedFitResult(
        model,
        coef_std,
        std[prob.o],
        fit_info["residual_rms_v"],
        float(np.sqrt(cond)),
        int(len(data[0])),
        candidates,
        shared,
    )


def _shared_field(prob, x, basis, harmonics):
    a, o, g, delta, e = prob.unpack(x)
    lay = prob.layout
    return SharedField(
        basis,
        tuple(harmonics),
        lay.pitch_mm,
        prob.gap,
        a,
        tuple(prob.comps),
        dict(zip(lay.channels, g.tolist(), strict=True)),
        dict(zip(lay.channels, o.tolist(), strict=True)),
        {lay.sensors[si].id: float(delta[si]) for si in prob.inplane},
        {s.id: tuple(e[si].tolist()) for si, s in enumerate(lay.sensors)} if prob.positions else {},
    )


def _coef_std(prob, x, cov, basis, harmonics, layout):
    """Standard errors (S, 3, T) of the derived per-sensor coefficients (linearized)."""
    sf = _shared_field(prob, x, basis, harmonics)
    n_t = len(prob.terms)
    jac = np.zeros((len(layout.sensors), 3, n_t, prob.n))
    for si, s in enumerate(layout.sensors):  # linear in the map: F_s = M_s S_s F
        mix = mixing(s, {a: sf.gain[f"{s.id}_{a}"] for a in s.axes}, sf.misalign_rad.get(s.id, 0))
        e = sf.position_mm.get(s.id, (0.0, 0.0))
        shift = shift_matrix(prob.terms, prob.k, *e) if np.any(e) else np.eye(n_t)
        for j in range(3):
            for i, ix in prob.a.items():
                jac[si, j][:, ix] = mix[j, i] * shift
    nonlinear = [*prob.g, *prob.d[prob.d >= 0]] + ([*prob.e.ravel()] if prob.positions else [])
    for i in nonlinear:
        xp, xm = x.copy(), x.copy()
        xp[i] += 1e-6
        xm[i] -= 1e-6
        jac[..., i] = (
            _derived_coef(prob, xp, basis, harmonics, layout)
            - _derived_coef(prob, xm, basis, harmonics, layout)
        ) / 2e-6
    jac = jac.reshape(-1, prob.n)
    var = np.einsum("ij,jk,ik->i", jac, cov, jac)
    return np.sqrt(np.maximum(var, 0)).reshape(len(layout.sensors), 3, n_t)


def _derived_coef(prob, x, basis, harmonics, layout):
    return _shared_field(prob, x, basis, harmonics).field_model(layout, np.ones(len(layout.channels))).coef


def transfer(model, layout, *, gain=None, offset_v=None, misalign_rad=None, noise_v=None):
    """Return a FieldModel for a new sensor layout over the same array, from a shared fit.

    A sensor keeps its id's calibration (gains, offsets, misalignment; a fitted position
    error only if it did not move); a new sensor reads the field map with gain 1, offset 0
    and no misalignment unless ``gain`` / ``offset_v`` (dict channel -> value) or
    ``misalign_rad`` (dict sensor id -> rad) say otherwise.  Noise: the channel's, else
    the mean of the model's.  A layout at another gap moves the field by the Laplace decay
    (like :func:`magpipe.layout_check.model_for_layout`).
    """
    sf = SharedField.from_model(model)
    layout = load_layout(layout)
    if abs(layout.pitch_mm - sf.pitch_mm) > 1e-9:
        raise ModelError(
            f"the layout's pitch is {layout.pitch_mm} mm; the shared field map is of a {sf.pitch_mm} mm array"
        )
    old = {s.id: s for s in model.layout.sensors}
    gains, offsets, deltas, pos = {}, {}, {}, {}
    for s in layout.sensors:
        missing = set(world_components(s.axes)) - set(sf.components)
        if missing:
            raise ModelError(
                f"sensor {s.id} reads {'/'.join(s.axes)} but the shared field map "
                f"has no {'/'.join(AXES[j] for j in sorted(missing))} component"
            )
        for a in s.axes:
            ch = f"{s.id}_{a}"
            gains[ch] = float((gain or {}).get(ch, sf.gain.get(ch, 1.0)))
            offsets[ch] = float((offset_v or {}).get(ch, sf.offset_v.get(ch, 0.0)))
        deltas[s.id] = float((misalign_rad or {}).get(s.id, sf.misalign_rad.get(s.id, 0.0)))
        o = old.get(s.id)
        if s.id in sf.position_mm and o is not None and (o.x_mm, o.y_mm) == (s.x_mm, s.y_mm):
            pos[s.id] = sf.position_mm[s.id]
    new = replace(sf, gain=gains, offset_v=offsets, misalign_rad=deltas, position_mm=pos)
    if noise_v is None:
        known = dict(zip(model.channels, model.noise_v, strict=True))
        noise_v = [known.get(c, float(np.mean(model.noise_v))) for c in layout.channels]
    out = new.field_model(layout, np.broadcast_to(np.asarray(noise_v, float), (len(layout.channels),)).copy())
    out = replace(out, fit_info={"shared": new.to_dict(), "transferred_from": model.fit_info.get("source")})
    return out.with_gap(layout.gap_mm)
