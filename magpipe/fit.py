"""Batch least-squares fit of the Fourier field model against reference positions.

The model is linear in its coefficients, so each sensor's coefficients (and its
channels' offsets) are one linear least-squares problem, solved by a streaming QR:
the triangular factor of ``[A | b]`` is updated batch by batch, so memory stays
bounded however long the log (Kawato & Kim's batch least squares, eq. 1, with the
rotation of two-axis sensors' body-frame readings taken into account).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ModelError
from .field.basis import basis_matrix, sensor_world_xy
from .field.model import FieldModel, _world_components, make_terms
from .io.log import Log, iter_log

__all__ = ["FitResult", "fit", "fit_log", "HARMONIC_CANDIDATES"]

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


@dataclass
class FitResult:
    """What :func:`fit` gives back: the model and its statistics.

    Attributes
    ----------
    model : FieldModel
    coef_std : ndarray (S, 3, T), standard error of each coefficient, V
    offset_std : ndarray (C,), standard error of each channel offset, V
    residual_rms_v : dict channel -> V
    condition_number : float, of the worst sensor's design
    candidates : list of dict, the held-out comparison when basis/harmonics were ``auto``
    """

    model: FieldModel
    coef_std: np.ndarray
    offset_std: np.ndarray
    residual_rms_v: dict
    condition_number: float
    n_samples: int
    candidates: list = field(default_factory=list)

    def summary(self):
        m = self.model
        lines = [
            f"fitted {m.basis} basis, harmonics {','.join(map(str, m.harmonics))}: "
            f"{len(m.terms) + 1} terms a channel, {self.n_samples} samples, "
            f"condition number {self.condition_number:.3g}"
        ]
        for c in self.candidates:
            mark = "*" if (c["basis"], tuple(c["harmonics"])) == (m.basis, m.harmonics) else " "
            lines.append(
                f" {mark} candidate {c['basis']:9s} h={','.join(map(str, c['harmonics'])):10s}"
                f" held-out rms {1e3 * c['holdout_rms_v']:.3f} mV"
                f"  train rms {1e3 * c['train_rms_v']:.3f} mV"
            )
        lines.append(
            "residual rms per channel: "
            + ", ".join(f"{ch} {1e3 * v:.3f} mV" for ch, v in self.residual_rms_v.items())
        )
        lines.append("symmetry: " + m.lattice().describe())
        return "\n".join(lines)


def _sensor_design(poses, z_mm, sensor, terms, k, gap_mm, readings):
    """Design rows for one sensor: A (rows, p), b (rows,), NaN readings dropped.

    Parameter order: the sensor's channel offsets, then T coefficients per world component.
    """
    n = len(poses)
    pw = sensor_world_xy(poses, sensor.x_mm, sensor.y_mm)
    phi = basis_matrix(terms, k, pw[:, 0], pw[:, 1])
    if z_mm is not None:
        phi *= np.exp(-k * np.hypot(terms[:, 0], terms[:, 2])[None, :] * (z_mm - gap_mm)[:, None])
    comps = _world_components(sensor.axes)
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


def _ref_batches(source, batch_rows):
    if isinstance(source, Log):
        for i in range(0, max(len(source), 1), batch_rows):
            yield source.slice(slice(i, i + batch_rows))
    else:
        yield from iter_log(source, batch_rows)


def _check_reference(lg, path):
    if not lg.has_reference:
        raise ModelError(
            "fit needs reference columns x_mm and y_mm (from an interferometer, "
            "an encoder or the simulator's truth)",
            path=path,
        )


def _fit_once(source, layout, basis, harmonics, gap_mm, path, select=None):
    """Fit one basis/harmonic set; ``select(lg) -> bool mask`` picks training rows."""
    terms = make_terms(basis, harmonics)
    k = 2 * np.pi / layout.pitch_mm
    qrs = [_QR(len(s.axes) + len(terms) * len(_world_components(s.axes))) for s in layout.sensors]
    # design blocks of ~30 MB whatever the basis size
    p_max = max(q.r.shape[1] for q in qrs)
    batch_rows = int(np.clip(4e6 / p_max, 2000, 200_000))
    col = 0
    spans = [np.inf, -np.inf, np.inf, -np.inf]
    n_total = 0
    for lg in _ref_batches(source, batch_rows):
        _check_reference(lg, path)
        if select is not None:
            lg = lg.slice(select(lg))
        if not len(lg):
            continue
        poses = lg.ref_pose()
        ok = np.all(np.isfinite(poses), axis=1)
        lg, poses = lg.slice(ok), poses[ok]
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
        for ci, j in enumerate(_world_components(s.axes)):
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


def _residuals(source, model, batch_rows=200_000, select=None):
    """Per-channel residual sum of squares and counts of a model on the reference."""
    c = len(model.channels)
    ss, cnt = np.zeros(c), np.zeros(c)
    for lg in _ref_batches(source, batch_rows):
        if select is not None:
            lg = lg.slice(select(lg))
        if not len(lg):
            continue
        poses = lg.ref_pose()
        ok = np.all(np.isfinite(poses), axis=1)
        lg, poses = lg.slice(ok), poses[ok]
        m = model
        z = lg.reference.get("z_mm")
        if z is not None and len(z) and np.ptp(z) == 0:
            m = model.with_gap(float(z[0]))
            z = None
        if z is not None and len(z):
            # per-sample gaps: evaluate in groups of equal gap
            for gz in np.unique(z):
                sel = z == gz
                h, _ = model.with_gap(float(gz)).predict(*poses[sel].T)
                r = lg.readings_v[sel] - h
                fin = np.isfinite(r)
                ss += np.where(fin, r, 0.0).__pow__(2).sum(0)
                cnt += fin.sum(0)
            continue
        h, _ = m.predict(*poses.T)
        r = lg.readings_v - h
        fin = np.isfinite(r)
        ss += np.where(fin, r, 0.0).__pow__(2).sum(0)
        cnt += fin.sum(0)
    return ss, cnt


def _check_channels(source, layout, path):
    """Refuse a channel that is constant or empty over the reference run."""
    lo = np.full(len(layout.channels), np.inf)
    hi = np.full(len(layout.channels), -np.inf)
    for lg in _ref_batches(source, 500_000):
        if len(lg):
            lo = np.fmin(lo, np.nanmin(np.where(np.isfinite(lg.readings_v), lg.readings_v, np.inf), axis=0))
            hi = np.fmax(hi, np.nanmax(np.where(np.isfinite(lg.readings_v), lg.readings_v, -np.inf), axis=0))
    for ch, a, b in zip(layout.channels, lo, hi, strict=True):
        if not np.isfinite(a):
            raise ModelError(f"channel {ch} has no readings", path=path, column=ch)
        if b - a < 1e-9:
            raise ModelError(
                f"channel {ch} is constant ({a:.6g} V): a dead or stuck sensor cannot be fitted",
                path=path,
                column=ch,
            )


def _subsample(source, n_max):
    """An evenly strided in-memory subsample of a log (for model selection)."""
    if isinstance(source, Log):
        step = max(1, len(source) // n_max)
        return source.slice(slice(None, None, step))
    import pyarrow.parquet as pq

    n = pq.ParquetFile(str(source)).metadata.num_rows
    step = max(1, n // n_max)
    parts = [lg.slice(slice((-i0) % step, None, step)) for i0, lg in _offsets(iter_log(source, 500_000))]
    first = parts[0]
    return Log(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.readings_v for p in parts]),
        first.layout,
        {r: np.concatenate([p.reference[r] for p in parts]) for r in first.reference},
        first.meta,
    )


def _num_rows(path):
    import pyarrow.parquet as pq

    return pq.ParquetFile(str(path)).metadata.num_rows


def _offsets(batches):
    i0 = 0
    for lg in batches:
        yield i0, lg
        i0 += len(lg)


def _holdout_mask(t_s, t0, t1, held):
    block = np.minimum(
        ((t_s - t0) / max(t1 - t0, 1e-12) * _HOLDOUT_BLOCKS * 4).astype(int), _HOLDOUT_BLOCKS * 4 - 1
    )
    return (block % _HOLDOUT_BLOCKS == 2) == held


def fit_log(
    source,
    basis="separable",
    harmonics=(1, 5),
    *,
    gap_mm=None,
    path=None,
    max_samples=2_000_000,
    shared=False,
):
    """Fit the field model to a log (a :class:`Log` or a log file path).

    Parameters
    ----------
    source : Log or path
    basis : ``separable``, ``full`` or ``auto`` (chosen by held-out residual)
    harmonics : sequence of int, or ``auto`` (chosen by held-out residual)
    gap_mm : float, the air gap the coefficients hold at (default: the layout's)
    max_samples : a longer log is fitted on an evenly strided subsample of this many
        samples (the coefficients are fixed long before; the fit cost grows with N p^2)
    shared : fit one field map of the array with per-channel gain and offset and per-sensor
        misalignment instead (see :func:`magpipe.shared.fit_shared`)

    Returns
    -------
    FitResult
    """
    if shared:
        from .shared import fit_shared

        return fit_shared(source, basis, harmonics, gap_mm=gap_mm, path=path, max_samples=max_samples)
    path = (
        path
        if path is not None
        else (getattr(source, "name", None) or str(source) if not isinstance(source, Log) else "<log>")
    )
    first = next(iter(_ref_batches(source, 1000)), None)
    if first is None or not len(first):
        raise ModelError("the log has no samples", path=path)
    _check_reference(first, path)
    layout = first.layout
    gap = float(layout.gap_mm if gap_mm is None else gap_mm)
    _check_channels(source, layout, path)
    candidates = []
    if basis == "auto" or harmonics == "auto":
        bases = ("separable", "full") if basis == "auto" else (basis,)
        hsets = HARMONIC_CANDIDATES if harmonics == "auto" else (tuple(harmonics),)
        sub = _subsample(source, _AUTO_SAMPLES)
        t0, t1 = sub.t_s[0], sub.t_s[-1]
        train = lambda lg: _holdout_mask(lg.t_s, t0, t1, False)  # noqa: E731
        test = lambda lg: _holdout_mask(lg.t_s, t0, t1, True)  # noqa: E731
        for b in bases:
            # smallest first: once the reference cannot determine a basis, a larger one of
            # the same kind cannot be determined either, so stop there
            for hs in sorted(hsets, key=lambda h: len(make_terms(b, h))):
                terms, qrs, n, spans = _fit_once(sub, layout, b, hs, gap, path, select=train)
                try:
                    model, *_ = _assemble(layout, b, hs, terms, qrs, gap, path, spans)
                except ModelError:
                    break
                ss_tr, n_tr = _residuals(sub, model, select=train)
                ss_te, n_te = _residuals(sub, model, select=test)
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
        basis, harmonics = chosen["basis"], tuple(chosen["harmonics"])
    n_rows = len(source) if isinstance(source, Log) else _num_rows(source)
    subsampled = n_rows > max_samples
    if subsampled:
        source = _subsample(source, max_samples)
    terms, qrs, n, spans = _fit_once(source, layout, basis, harmonics, gap, path)
    model, cu, ou, cond = _assemble(layout, basis, harmonics, terms, qrs, gap, path, spans)
    ss, cnt = _residuals(source, model)
    rms = np.sqrt(ss / np.maximum(cnt, 1))
    noise = np.maximum(rms, 1e-9)
    # standard errors: each sensor's residual variance over its residual degrees of freedom
    sens_sigma2 = np.zeros(len(layout.sensors))
    sigma2 = np.zeros(len(model.channels))
    col = 0
    for si, s in enumerate(layout.sensors):
        n_ax = len(s.axes)
        p = n_ax + len(terms) * len(_world_components(s.axes))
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
    from dataclasses import replace

    model = replace(model, noise_v=noise, fit_info=fit_info)
    return FitResult(model, coef_std, offset_std, residual_rms, float(cond), int(n), candidates)


def fit(log_path, output=None, basis="separable", harmonics=(1, 5), *, gap_mm=None, shared=False):
    """Fit a log file and (optionally) write the model JSON; return the FitResult."""
    from .atomic import check_not_input

    check_not_input(output, [log_path])
    result = fit_log(log_path, basis, harmonics, gap_mm=gap_mm, path=str(log_path), shared=shared)
    if output is not None:
        result.model.save(output)
    return result
