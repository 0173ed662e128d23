"""The per-sensor fit: batch least squares of each sensor's own Fourier field model.

The model is linear in its coefficients, so each sensor's coefficients (and its
channels' offsets) are one linear least-squares problem, solved by a streaming QR:
the triangular factor of ``[A | b]`` is updated batch by batch, so memory stays
bounded however long the log (Kawato & Kim's batch least squares, eq. 1, with the
rotation of two-axis sensors' body-frame readings taken into account).  Basis and
harmonics may be chosen by the held-out residual (:func:`select_basis`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .errors import ModelError
from .field.basis import basis_matrix, sensor_world_xy
from .field.model import FieldModel, make_terms, world_components
from .fit_data import (
    MAX_SAMPLES,
    FitResult,
    check_channels,
    first_batch,
    num_rows,
    pose_batches,
    residuals,
    subsample,
)
from .io.log import Log

__all__ = ["fit_per_sensor", "select_basis", "HARMONIC_CANDIDATES"]

COND_LIMIT = 1e8
# odd harmonics are what an ideal Halbach matrix has; even ones appear when the weak/strong
# remanence ratio is not 1/sqrt(2) or the magnets are imperfect (seen on the physical model)
HARMONIC_CANDIDATES = (
    (1,),
    (1, 3),
    (1, 5),
    (1, 3, 5),
    (1, 3, 5, 7),
    (1, 3, 5, 7, 9),
    (1, 2, 3, 5),
    (1, 2, 3, 4, 5, 7, 9),
    (1, 2, 3, 4, 5, 6, 7, 8, 9),
)
_AUTO_SAMPLES = 300_000
_HOLDOUT_BLOCKS = 5


def _sensor_design(poses, z_mm, sensor, terms, k, gap_mm, readings):
    """Design rows for one sensor: A (rows, p), b (rows,), NaN readings dropped.

    Parameter order: the sensor's channel offsets, then T coefficients per world component.
    """
    n = len(poses)
    pw = sensor_world_xy(poses, sensor.x_mm, sensor.y_mm)
    phi = basis_matrix(terms, k, pw[:, 0], pw[:, 1])
    if z_mm is not None:
        phi *= np.exp(-k * np.hypot(terms[:, 0], terms[:, 2])[None, :] * (z_mm - gap_mm)[:, None])
    comps = world_components(sensor.axes)
    n_ax, n_t = len(sensor.axes), len(terms)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    blocks_a, blocks_b = [], []
    for ai, axis in enumerate(sensor.axes):
        a = np.zeros((n, n_ax + n_t * len(comps)))
        a[:, ai] = 1.0
        for ci, j in enumerate(comps):
            if axis == "x":
                w = c if j == 0 else s
            elif axis == "y":
                w = -s if j == 0 else c
            else:
                w = 1.0
            a[:, n_ax + ci * n_t : n_ax + (ci + 1) * n_t] = phi * np.reshape(w, (-1, 1))
        ok = np.isfinite(readings[:, ai])
        blocks_a.append(a[ok])
        blocks_b.append(readings[ok, ai])
    return np.concatenate(blocks_a), np.concatenate(blocks_b)


class _QR:
    """Streaming triangular factor of [A | b]."""

    def __init__(self, p):
        self.r = np.zeros((0, p + 1))
        self.rows = 0

    def add(self, a, b):
        import scipy.linalg

        if not len(b):
            return
        stacked = np.vstack([self.r, np.column_stack([a, b])])
        self.r = scipy.linalg.qr(stacked, mode="r", overwrite_a=True, check_finite=False)[0]
        self.r = self.r[: min(self.r.shape)]
        self.rows += len(b)

    def solve(self):
        import scipy.linalg

        p = self.r.shape[1] - 1
        if self.rows <= p:
            return None, np.inf, None
        r = self.r[:p, :p]
        d = np.abs(np.diag(r))
        if d.min() == 0:
            return None, np.inf, None
        sv = np.linalg.svd(r, compute_uv=False)
        cond = sv[0] / sv[-1] if sv[-1] > 0 else np.inf
        x = scipy.linalg.solve_triangular(r, self.r[:p, p])
        rinv = scipy.linalg.solve_triangular(r, np.eye(p))
        unit_var = np.sum(rinv**2, axis=1)  # diag((R^T R)^-1)
        return x, cond, unit_var


def _fit_once(source, layout, basis, harmonics, gap_mm, path, select=None):
    """Fit one basis/harmonic set; ``select(lg) -> bool mask`` picks training rows."""
    terms = make_terms(basis, harmonics)
    k = 2 * np.pi / layout.pitch_mm
    qrs = [_QR(len(s.axes) + len(terms) * len(world_components(s.axes))) for s in layout.sensors]
    # design blocks of ~30 MB whatever the basis size
    p_max = max(q.r.shape[1] for q in qrs)
    batch_rows = int(np.clip(4e6 / p_max, 2000, 200_000))
    col = 0
    spans = [np.inf, -np.inf, np.inf, -np.inf]
    n_total = 0
    for lg, poses in pose_batches(source, batch_rows, select, path):
        z = lg.reference.get("z_mm")
        n_total += len(lg)
        spans = [
            min(spans[0], poses[:, 0].min()),
            max(spans[1], poses[:, 0].max()),
            min(spans[2], poses[:, 1].min()),
            max(spans[3], poses[:, 1].max()),
        ]
        col = 0
        for si, s in enumerate(layout.sensors):
            rd = lg.readings_v[:, col : col + len(s.axes)]
            a, b = _sensor_design(poses, z, s, terms, k, gap_mm, rd)
            qrs[si].add(a, b)
            col += len(s.axes)
    return terms, qrs, n_total, spans


def _assemble(layout, basis, harmonics, terms, qrs, gap_mm, path, spans):
    n_s, n_t = len(layout.sensors), len(terms)
    coef = np.zeros((n_s, 3, n_t))
    coef_std_unit = np.zeros((n_s, 3, n_t))
    offset = np.zeros(len(layout.channels))
    offset_std_unit = np.zeros(len(layout.channels))
    cond_all = 1.0
    col = 0
    for si, s in enumerate(layout.sensors):
        x, cond, unit_var = qrs[si].solve()
        if x is None or not np.isfinite(cond) or cond > COND_LIMIT:
            span_x, span_y = spans[1] - spans[0], spans[3] - spans[2]
            if min(span_x, span_y) < layout.pitch_mm:
                why = (
                    f": the reference covers {span_x:.1f} x {span_y:.1f} mm, less than one "
                    f"pitch ({layout.pitch_mm} mm) in each direction; record a run that covers "
                    "at least one pitch in x and y (a raster or zigzag)"
                )
            else:  # the extent is there: the samples lie too far apart for the highest harmonic
                h = max(harmonics)
                gap = layout.pitch_mm / (2 * h)
                why = (
                    f": it covers {span_x:.1f} x {span_y:.1f} mm, but harmonic {h} is only "
                    f"determined by samples less than about pitch/(2 x {h}) = {gap:.2g} mm apart "
                    "across a pitch, and lines further apart (a zigzag's legs, a coarse raster) "
                    f"leave it open; record lines at most {gap:.2g} mm apart (a raster) or fit "
                    "fewer harmonics (--harmonics auto keeps those the run determines)"
                )
            raise ModelError(
                f"the reference cannot determine the coefficients of sensor {s.id} ({basis} "
                f"basis, harmonics {','.join(map(str, harmonics))}; condition number {cond:.3g}){why}",
                path=path,
            )
        cond_all = max(cond_all, cond)
        n_ax = len(s.axes)
        offset[col : col + n_ax] = x[:n_ax]
        offset_std_unit[col : col + n_ax] = unit_var[:n_ax]
        for ci, j in enumerate(world_components(s.axes)):
            coef[si, j] = x[n_ax + ci * n_t : n_ax + (ci + 1) * n_t]
            coef_std_unit[si, j] = unit_var[n_ax + ci * n_t : n_ax + (ci + 1) * n_t]
        col += n_ax
    model = FieldModel(
        layout=layout,
        basis=basis,
        harmonics=tuple(harmonics),
        coef=coef,
        offset_v=offset,
        noise_v=np.full(len(layout.channels), 1e-3),
        gap_mm=gap_mm,
    )
    return model, coef_std_unit, offset_std_unit, cond_all


def _holdout_mask(t_s, t0, t1, held):
    block = np.minimum(
        ((t_s - t0) / max(t1 - t0, 1e-12) * _HOLDOUT_BLOCKS * 4).astype(int), _HOLDOUT_BLOCKS * 4 - 1
    )
    return (block % _HOLDOUT_BLOCKS == 2) == held


def select_basis(source, layout, basis, harmonics, gap_mm, path):
    """Choose basis and harmonics where they are ``auto``: the smallest model within 2 % of the
    best held-out residual on a subsample.  Returns (basis, harmonics, candidates)."""
    if basis != "auto" and harmonics != "auto":
        return basis, harmonics, []
    candidates = []
    bases = ("separable", "full") if basis == "auto" else (basis,)
    hsets = HARMONIC_CANDIDATES if harmonics == "auto" else (tuple(harmonics),)
    sub = subsample(source, _AUTO_SAMPLES)
    t0, t1 = sub.t_s[0], sub.t_s[-1]
    train = lambda lg: _holdout_mask(lg.t_s, t0, t1, False)  # noqa: E731
    test = lambda lg: _holdout_mask(lg.t_s, t0, t1, True)  # noqa: E731
    for b in bases:
        # smallest first: once the reference cannot determine a basis, a larger one of
        # the same kind cannot be determined either, so stop there
        for hs in sorted(hsets, key=lambda h: len(make_terms(b, h))):
            terms, qrs, n, spans = _fit_once(sub, layout, b, hs, gap_mm, path, select=train)
            try:
                model, *_ = _assemble(layout, b, hs, terms, qrs, gap_mm, path, spans)
            except ModelError:
                break
            ss_tr, n_tr = residuals(sub, model, select=train)
            ss_te, n_te = residuals(sub, model, select=test)
            candidates.append(
                {
                    "basis": b,
                    "harmonics": list(hs),
                    "terms": len(terms) + 1,
                    "train_rms_v": float(np.sqrt(ss_tr.sum() / n_tr.sum())),
                    "holdout_rms_v": float(np.sqrt(ss_te.sum() / n_te.sum())),
                }
            )
    if not candidates:
        raise ModelError("no candidate model could be fitted to the reference", path=path)
    best = min(c["holdout_rms_v"] for c in candidates)
    # parsimony: the smallest model within 2% of the best held-out residual
    chosen = min((c for c in candidates if c["holdout_rms_v"] <= 1.02 * best), key=lambda c: c["terms"])
    return chosen["basis"], tuple(chosen["harmonics"]), candidates


def fit_per_sensor(
    source, basis="separable", harmonics=(1, 5), *, gap_mm=None, path=None, max_samples=MAX_SAMPLES
):
    """Fit each sensor's field model to a log (a :class:`Log` or a log file path); see
    :func:`magpipe.fit.fit_log`.  Returns a :class:`FitResult`."""
    path = (
        path
        if path is not None
        else (getattr(source, "name", None) or str(source) if not isinstance(source, Log) else "<log>")
    )
    layout = first_batch(source, path).layout
    gap = float(layout.gap_mm if gap_mm is None else gap_mm)
    check_channels(source, layout, path)
    basis, harmonics, candidates = select_basis(source, layout, basis, harmonics, gap, path)
    n_rows = len(source) if isinstance(source, Log) else num_rows(source)
    subsampled = n_rows > max_samples
    if subsampled:
        source = subsample(source, max_samples)
    terms, qrs, n, spans = _fit_once(source, layout, basis, harmonics, gap, path)
    model, cu, ou, cond = _assemble(layout, basis, harmonics, terms, qrs, gap, path, spans)
    ss, cnt = residuals(source, model)
    rms = np.sqrt(ss / np.maximum(cnt, 1))
    noise = np.maximum(rms, 1e-9)
    # standard errors: each sensor's residual variance over its residual degrees of freedom
    sens_sigma2 = np.zeros(len(layout.sensors))
    sigma2 = np.zeros(len(model.channels))
    col = 0
    for si, s in enumerate(layout.sensors):
        n_ax = len(s.axes)
        p = n_ax + len(terms) * len(world_components(s.axes))
        sl = slice(col, col + n_ax)
        sens_sigma2[si] = ss[sl].sum() / max(cnt[sl].sum() - p, 1)
        sigma2[sl] = sens_sigma2[si]
        col += n_ax
    coef_std = np.sqrt(cu * sens_sigma2[:, None, None])
    offset_std = np.sqrt(ou * sigma2)
    residual_rms = dict(zip(layout.channels, map(float, rms), strict=True))
    fit_info = {
        "residual_rms_v": residual_rms,
        "condition_number": float(cond),
        "n_samples": int(n),
        "source": str(path),
        "reference_span_mm": {
            "x": [float(spans[0]), float(spans[1])],
            "y": [float(spans[2]), float(spans[3])],
        },
    }
    if candidates:
        fit_info["candidates"] = candidates
    if subsampled:
        fit_info["subsampled_from"] = int(n_rows)
    model = replace(model, noise_v=noise, fit_info=fit_info)
    return FitResult(model, coef_std, offset_std, residual_rms, float(cond), int(n), candidates)
