"""The data of a field fit: the reference rows it reads, checked and subsampled, a model's
residuals on them, and :class:`FitResult`, what the per-sensor and the shared fit return."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ModelError
from .field.model import FieldModel
from .io.log import Log, concat_logs, iter_log, log_batches

__all__ = [
    "MAX_SAMPLES",
    "FitResult",
    "first_batch",
    "check_reference",
    "check_channels",
    "pose_batches",
    "residuals",
    "subsample",
    "num_rows",
]

MAX_SAMPLES = 2_000_000  # a longer log is fitted on an evenly strided subsample of this many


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


def check_reference(lg, path, task="fit"):
    """Refuse a log without reference columns: ``task`` (fit, field calibration) needs them."""
    if not lg.has_reference:
        raise ModelError(
            f"{task} needs reference columns x_mm and y_mm (from an interferometer, "
            "an encoder or the simulator's truth)",
            path=path,
        )


def first_batch(source, path):
    """The first rows of a log with a reference, checked (ModelError on none)."""
    first = next(iter(log_batches(source, 1000)), None)
    if first is None or not len(first):
        raise ModelError("the log has no samples", path=path)
    check_reference(first, path)
    return first


def pose_batches(source, batch_rows, select=None, path=None):
    """Yield (batch, poses (n, 3)) of a log's rows with a finite reference pose, of those
    ``select(batch)`` picks (a mask or slice) if given; each batch is checked to have a
    reference first where ``path`` (for the message) is given."""
    for lg in log_batches(source, batch_rows):
        if path is not None:
            check_reference(lg, path)
        if select is not None:
            lg = lg.slice(select(lg))
        if not len(lg):
            continue
        poses = lg.ref_pose()
        ok = np.all(np.isfinite(poses), axis=1)
        yield lg.slice(ok), poses[ok]


def residuals(source, model, batch_rows=200_000, select=None):
    """Per-channel residual sum of squares and counts of a model on the reference."""
    c = len(model.channels)
    ss, cnt = np.zeros(c), np.zeros(c)
    for lg, poses in pose_batches(source, batch_rows, select):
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


def check_channels(source, layout, path):
    """Refuse a channel that is constant or empty over the reference run."""
    lo = np.full(len(layout.channels), np.inf)
    hi = np.full(len(layout.channels), -np.inf)
    for lg in log_batches(source, 500_000):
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


def subsample(source, n_max):
    """An evenly strided in-memory subsample of a log (for model selection)."""
    if isinstance(source, Log):
        step = max(1, len(source) // n_max)
        return source.slice(slice(None, None, step))
    n = num_rows(source)
    step = max(1, n // n_max)
    parts = [lg.slice(slice((-i0) % step, None, step)) for i0, lg in _offsets(iter_log(source, 500_000))]
    return concat_logs(parts)


def num_rows(path):
    import pyarrow.parquet as pq

    return pq.ParquetFile(str(path)).metadata.num_rows


def _offsets(batches):
    i0 = 0
    for lg in batches:
        yield i0, lg
        i0 += len(lg)
