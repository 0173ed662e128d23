"""The report's metrics: trajectory and reference matched by time, the accuracy of a run
against its reference (per-axis statistics, resolution at standstill, period slips, the
Cramer-Rao bound and the efficiency RMSE / bound) and what a run says of itself (residuals,
covariance-based precision, NIS consistency).  Errors are estimate - reference, in um and urad.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError
from .flags import F_OUTSIDE_MAP

__all__ = ["match_times", "standstill_segments", "accuracy", "consistency", "AXIS_UNIT", "INSIDE_MAPS"]

KALMAN_SOLVERS = ("ekf", "ukf")  # their NIS is an innovation statistic: E = channels
INSIDE_MAPS = "valid samples with every sensor inside its field map (flag 8 clear)"
AXIS_SCALE = {"x": 1e3, "y": 1e3, "theta": 1e6}  # mm -> um, rad -> urad
AXIS_UNIT = {"x": "um", "y": "um", "theta": "urad"}
LEVER_MM = 100.0  # turns an angular rate into a speed for the standstill test


def match_times(t_s, ref_t_s, path="<trajectory>", ref_path="<reference>"):
    """Index (N,) of the reference sample at each trajectory time; InputError if one has none.

    Times match within 1 ns (plus 1e-12 relative), i.e. the trajectory was estimated from
    this log or from a part of it.
    """
    t = np.asarray(t_s, float)
    r = np.asarray(ref_t_s, float)
    if len(r) == 0:
        raise InputError("the reference log has no samples", path=ref_path)
    if len(t) == len(r) and np.array_equal(t, r):
        return np.arange(len(t))
    right = np.clip(np.searchsorted(r, t), 0, len(r) - 1)
    left = np.maximum(right - 1, 0)
    j = np.where(np.abs(r[left] - t) <= np.abs(r[right] - t), left, right)
    tol = 1e-9 + 1e-12 * np.abs(t)
    bad = np.flatnonzero(~(np.abs(r[j] - t) <= tol))
    if bad.size:
        i = bad[0]
        raise InputError(
            f"{bad.size} of {len(t)} trajectory samples have no reference sample at the same "
            f"t_s (first at t_s={t[i]!r}; nearest reference t_s={r[j[i]]!r}); the reference "
            f"log spans {r[0]!r}..{r[-1]!r} s: was the trajectory estimated from {ref_path}?",
            path=path,
        )
    return j


def standstill_segments(t_s, x_mm, y_mm, theta_rad=None, speed_mm_s=0.2, min_samples=50):
    """Segments ``(start, stop)`` (sample index slices) where the reference rests.

    A segment is a run of consecutive samples between which the speed (translation,
    and rotation times a 100 mm lever) stays below ``speed_mm_s``, at least
    ``min_samples`` samples long.
    """
    t = np.asarray(t_s, float)
    if len(t) < 2:
        return []
    dt = np.diff(t)
    v = np.hypot(np.diff(x_mm), np.diff(y_mm)) / dt
    if theta_rad is not None:
        v = np.maximum(v, np.abs(np.diff(theta_rad)) * LEVER_MM / dt)
    still = np.concatenate([[False], v < speed_mm_s, [False]])
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    segs = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):  # intervals a..b-1 -> samples a..b
        if b - a + 1 >= min_samples:
            segs.append((int(a), int(b + 1)))
    return segs


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _stats(e):
    """RMSE, mean, max |e|, p95 and p99 of |e| of a 1-D error array (finite values)."""
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {k: None for k in ("rmse", "mean", "max", "p95", "p99")}
    a = np.abs(e)
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "max": float(a.max()),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
    }


def _pooled_std(e, valid, segs):
    """Pooled std within segments (each segment's own mean removed), valid samples only."""
    ss, dof = 0.0, 0
    for a, b in segs:
        s = e[a:b][valid[a:b] & np.isfinite(e[a:b])]
        if s.size >= 2:
            ss += float(np.sum((s - s.mean()) ** 2))
            dof += s.size - 1
    return math.sqrt(ss / dof) if dof else None


def _slip_events(mask):
    """Count the runs of True in a 1-D bool array."""
    return int(np.count_nonzero(np.diff(np.concatenate([[0], mask.astype(np.int8)])) == 1))


# per-sample bounds are pooled in bins of 1/1000 of a decade for the max at the bound
_LOG_STD_LO, _LOG_STD_STEP, _LOG_STD_BINS = -9.0, 1e-3, 12_000


def _floors(hist):
    """(median, p95) of the max at the bound from a histogram over log10 std (see
    :func:`magpipe.crlb.max_at_bound`); NaN for an empty one."""
    from .crlb import max_at_bound

    k = np.flatnonzero(hist)
    centre = 10.0 ** (_LOG_STD_LO + (k + 0.5) * _LOG_STD_STEP)
    return tuple(max_at_bound(centre, q, counts=hist[k]) for q in (0.5, 0.95))


def _crlb_rms(model, x, y, th, dof, channels_ok, err, subsets=(), chunk=100_000):
    """RMS over samples of the Cramer-Rao std (x, y mm, theta rad), over all and over subsets,
    the largest error in units of its own sample's std, and the max at the bound.

    Parameters
    ----------
    model, dof, channels_ok : as :func:`magpipe.crlb.crlb_std`
    x, y, th : (N,) poses (mm, rad)
    err : (N, dof) errors (mm, rad)
    subsets : (N,) bool masks to aggregate over as well
    chunk : samples per bound evaluation (bounds the memory)

    Returns
    -------
    (rms, max_sigmas, floors) : lists over all samples, then one per subset (NaN where
        empty): (dof,) arrays, and (dof, 2) arrays of the median and p95 of the largest
        ``|e|`` an estimator at the bound would show over those samples
    """
    from .crlb import crlb_std

    masks = [np.ones(len(x), bool), *subsets]
    ss = np.zeros((len(masks), dof))
    zmax = np.full((len(masks), dof), np.nan)
    hist = np.zeros((len(masks), dof, _LOG_STD_BINS), np.int64)
    for i in range(0, len(x), chunk):
        sl = slice(i, i + chunk)
        std = crlb_std(
            model, x[sl], y[sl], th[sl], dof, channels_ok=None if channels_ok is None else channels_ok[sl]
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.abs(err[sl]) / std
        z[~np.isfinite(z)] = np.nan  # no bound where the channels left cannot fix the pose
        with np.errstate(divide="ignore", invalid="ignore"):
            b = np.floor((np.log10(std) - _LOG_STD_LO) / _LOG_STD_STEP)
        b = np.where(np.isfinite(b), np.clip(b, 0, _LOG_STD_BINS - 1), -1).astype(np.int64)
        for k, m in enumerate(masks):
            ss[k] += np.sum(std[m[sl]] ** 2, axis=0)
            for a in range(dof):
                bk = b[m[sl], a]
                hist[k, a] += np.bincount(bk[bk >= 0], minlength=_LOG_STD_BINS)
            if m[sl].any() and np.isfinite(z[m[sl]]).any():
                zmax[k] = np.fmax(zmax[k], np.nanmax(z[m[sl]], axis=0))
    counts = [int(m.sum()) for m in masks]
    rms = [np.sqrt(s / n) if n else np.full(dof, np.nan) for s, n in zip(ss, counts, strict=True)]
    floors = [np.array([_floors(h) for h in hk]) for hk in hist]
    return rms, list(zmax), floors


def _axis_metrics(ax, e, sel, segs, bound, max_sigmas=None, floor=None):
    """Error statistics of one axis over the samples ``sel``, with their bound and efficiency.

    Parameters
    ----------
    ax : ``x``, ``y`` or ``theta``
    e : (N,) errors in um / urad
    sel : (N,) bool, the samples the statistics cover
    segs : standstill segments ``(start, stop)`` for the resolution
    bound : RMS Cramer-Rao std over ``sel`` in mm / rad, or None without a model
    max_sigmas : the largest ``|e| / std`` over ``sel`` (each sample's own bound), or None
    floor : (median, p95) in mm / rad of the largest ``|e|`` an estimator at the bound would
        show over ``sel``, or None

    Returns
    -------
    dict : unit, rmse, mean, max, p95, p99, resolution, crlb_rms, efficiency, max_sigmas,
        max_at_bound, max_at_bound_p95
    """
    m = {"unit": AXIS_UNIT[ax], **_stats(e[sel]), "resolution": _pooled_std(e, sel, segs)}
    b = None if bound is None else float(bound * AXIS_SCALE[ax])
    m["crlb_rms"] = b
    m["efficiency"] = m["rmse"] / b if b and m["rmse"] is not None and math.isfinite(b) else None
    z = None if max_sigmas is None else float(max_sigmas)
    m["max_sigmas"] = z if z is not None and math.isfinite(z) else None
    floor = (None, None) if floor is None else floor
    for key, v in zip(("max_at_bound", "max_at_bound_p95"), floor, strict=True):
        v = None if v is None else float(v * AXIS_SCALE[ax])
        m[key] = v if v is not None and math.isfinite(v) else None
    return m


def _inside_maps(err, valid, inside, axes, segs, bound, max_sigmas, floors):
    """The accuracy over the valid samples inside the field maps: ``accuracy["inside_maps"]``.

    Parameters
    ----------
    err : dict of (N,) errors per axis
    valid, inside : (N,) bool; ``inside`` is a subset of ``valid``
    axes : the axes of the run
    segs : standstill segments for the resolution
    bound : (dof,) RMS Cramer-Rao std over ``inside`` (mm, rad), or None without a model
    max_sigmas : (dof,) the largest error over ``inside`` in its sample's std, or None
    floors : (dof, 2) the max at the bound over ``inside`` (median, p95), or None

    Returns
    -------
    dict : subset (what it is), samples, share (of the valid samples) and one block per axis
    """
    n_valid = int(valid.sum())
    doc = {
        "subset": INSIDE_MAPS,
        "samples": int(inside.sum()),
        "share": int(inside.sum()) / n_valid,
    }
    for k, ax in enumerate(axes):
        doc[ax] = _axis_metrics(
            ax,
            err[ax],
            inside,
            segs,
            *((None, None, None) if bound is None else (bound[k], max_sigmas[k], floors[k])),
        )
    return doc


def accuracy(run, ref, ref_path, model, pitch_mm, speed_mm_s, min_samples):
    c, idx = run.cols, run.ref_idx
    rx, ry = ref["x_mm"][idx], ref["y_mm"][idx]
    rth = ref["theta_rad"][idx] if "theta_rad" in ref else np.zeros(len(idx))
    err = {
        "x": (c["x_mm"] - rx) * 1e3,
        "y": (c["y_mm"] - ry) * 1e3,
        "theta": _wrap(c["theta_rad"] - rth) * 1e6,
    }
    run.err = err
    valid = c["valid"]
    segs = standstill_segments(ref["t_s"][idx], rx, ry, rth, speed_mm_s, min_samples)
    axes = ("x", "y", "theta") if run.dof == 3 else ("x", "y")
    outside = valid & ((c["flags"] & F_OUTSIDE_MAP) != 0)
    inside = valid & ~outside if outside.any() else None  # the subset exists where a sample is outside
    bound = bound_in = z_all = z_in = f_all = f_in = None
    if model is not None and valid.any():
        ok = ref.get("channels_ok")
        e_mm = np.column_stack([err[ax][valid] / (AXIS_SCALE[ax]) for ax in axes])
        (bound, *rest), (z_all, *z_rest), (f_all, *f_rest) = _crlb_rms(
            model,
            rx[valid],
            ry[valid],
            rth[valid],
            run.dof,
            None if ok is None else ok[idx][valid],
            e_mm,
            subsets=() if inside is None else (inside[valid],),
        )
        bound_in = rest[0] if rest else None
        z_in = z_rest[0] if z_rest else None
        f_in = f_rest[0] if f_rest else None
    acc = {
        "reference": str(ref_path),
        "matched_samples": int(len(idx)),
        "standstill": {
            "segments": len(segs),
            "samples": int(sum(b - a for a, b in segs)),
            "speed_below_mm_s": speed_mm_s,
            "min_samples": min_samples,
        },
        "slips": None,
    }
    any_slip = np.zeros(len(idx), bool)
    for k, ax in enumerate(axes):
        e = err[ax]
        m = _axis_metrics(
            ax, e, valid, segs, *((None, None, None) if bound is None else (bound[k], z_all[k], f_all[k]))
        )
        if ax != "theta":
            slip = valid & (np.abs(e) > pitch_mm / 2 * 1e3)
            any_slip |= slip
            m["slip_samples"] = int(slip.sum())
            m["slip_events"] = _slip_events(slip[valid])
        acc[ax] = m
    acc["slips"] = {
        "samples": int(any_slip.sum()),
        "events": _slip_events(any_slip[valid]),
        "half_pitch_mm": pitch_mm / 2,
    }
    if inside is not None:
        acc["inside_maps"] = _inside_maps(err, valid, inside, axes, segs, bound_in, z_in, f_in)
    return acc


def consistency(run):
    c, meta = run.cols, run.meta
    valid = c["valid"]
    layout = meta.get("layout") or {}
    n_ch = sum(len(s.get("axes", [])) for s in layout.get("sensors", [])) or None
    res = c["residual_rms_v"][np.isfinite(c["residual_rms_v"])]
    it = c["iterations"]
    prec = {}
    for ax, col in (("x", "std_x_mm"), ("y", "std_y_mm"), ("theta", "std_theta_rad")):
        if ax == "theta" and run.dof != 3:
            continue
        s = c[col][valid & np.isfinite(c[col])]
        prec[ax] = {
            "unit": AXIS_UNIT[ax],
            "std_rms": float(np.sqrt(np.mean(s**2)) * AXIS_SCALE[ax]) if s.size else None,
        }
    nis = c["nis"][valid & np.isfinite(c["nis"])]
    kalman = run.solver in KALMAN_SOLVERS
    expected = None if n_ch is None else (n_ch if kalman else n_ch - run.dof)
    nis_mean = float(nis.mean()) if nis.size else None
    stats = meta.get("stats") or {}
    thr = None
    if stats.get("elapsed_s") is not None:
        thr = {
            "samples": stats.get("samples"),
            "elapsed_s": stats.get("elapsed_s"),
            "samples_per_s": stats.get("samples_per_s"),
        }
    return {
        "residual_rms_v": {
            "mean": float(res.mean()) if res.size else None,
            "p95": float(np.percentile(res, 95)) if res.size else None,
        },
        "iterations": {
            "mean": float(it.mean()) if it.size else None,
            "max": int(it.max()) if it.size else None,
        },
        "noise_v": meta.get("noise_v") or {},
        "precision": prec,
        "nis": {
            "mean": nis_mean,
            "expected": expected,
            "channels": n_ch,
            "statistic": "innovation (channels)" if kalman else "residual (channels - dof)",
            "ratio": nis_mean / expected if nis_mean is not None and expected else None,
        },
        "throughput": thr,
        "events": stats.get("events") or {},
        "rejected": stats.get("rejected") or {},
    }
