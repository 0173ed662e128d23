"""Report plots as PNGs (matplotlib's Agg canvas, imported lazily; no pyplot state).

With a reference: ``trajectory.png`` (estimate over reference, mm), ``error_time.png``
(error against time, um; a row per run, symlog axes), ``error_map.png`` (mean |error|
binned over the plane, um; a panel per run, one log colour scale) and ``error_hist.png``
(error histograms, um; a row per run, samples beyond the range drawn counted in the legend).
Without one: ``trajectory.png`` and ``residual_time.png`` (residual rms and NIS against time).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "write_plots",
    "write_bound_map",
    "PLOT_NAMES",
    "error_time_figure",
    "error_map_figure",
    "error_hist_figure",
]

PLOT_NAMES = ("trajectory.png", "error_time.png", "error_map.png", "error_hist.png")
_MAX_LINE_POINTS = 20_000  # lines are thinned for drawing; histograms and maps use all samples
_MAP_BINS = 40


def _figure(w=8.0, h=6.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _thin(n):
    return slice(None, None, max(1, int(np.ceil(n / _MAX_LINE_POINTS))))


def _save(fig, folder, name, out):
    from .atomic import atomic_path

    path = Path(folder) / name
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    out.append(str(path))


def write_plots(folder, runs, log=None):
    """Write the report's PNGs into ``folder`` (created if missing); return their paths.

    ``runs`` are :class:`magpipe.report.RunData` (``err`` and ``ref_idx`` set when
    ``log``, the reference :class:`magpipe.io.log.Log`, is given).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError("--plots expects a folder; this is a file", path=folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    _trajectory(folder, runs, log, out)
    if log is None:
        _residuals(folder, runs, out)
        return out
    _save(error_time_figure(runs), folder, "error_time.png", out)
    _save(error_map_figure(runs, log), folder, "error_map.png", out)
    _save(error_hist_figure(runs), folder, "error_hist.png", out)
    return out


def _trajectory(folder, runs, log, out):
    fig = _figure()
    ax = fig.add_subplot()
    if log is not None:
        s = _thin(len(log.t_s))
        ax.plot(
            log.reference["x_mm"][s], log.reference["y_mm"][s], color="0.6", lw=3, label="reference", zorder=1
        )
    for r in runs:
        v = r.cols["valid"]
        s = _thin(int(v.sum()))
        ax.plot(
            r.cols["x_mm"][v][s],
            r.cols["y_mm"][v][s],
            ".",
            ms=2,
            label=f"estimate {r.label} ({r.solver}; {int(v.sum())} valid samples)",
            zorder=2,
        )
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(
        "Trajectory: estimate over reference" if log is not None else "Trajectory (estimate; no reference)"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small", markerscale=4)
    _save(fig, folder, "trajectory.png", out)


def _bulk(values):
    """(centre, half-width) of the bulk of ``values``: the median and 6 robust sigmas (from the
    interquartile range), so that a few slips of millimetres do not set the scale."""
    v = values[np.isfinite(values)]
    if not v.size:
        return 0.0, 1.0
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return float(med), max(6 * float(q3 - q1) / 1.349, 1e-3)


def _linthresh(values):
    """Where a symlog axis turns logarithmic: the bulk of the errors stays linear, spikes shrink."""
    med, half = _bulk(values)
    return abs(med) + half


def error_time_figure(runs):
    """The error-against-time figure: one row of panels per run (x, y[, theta]), symlog axes."""
    axes_names = ["x", "y"] + (["theta"] if any(r.dof == 3 for r in runs) else [])
    n = len(runs)
    fig = _figure(4.2 * len(axes_names) + 0.6, 2.4 * n + 0.8)
    axs = fig.subplots(n, len(axes_names), sharex=True, squeeze=False)
    for row, r in zip(axs, runs, strict=True):
        v = r.cols["valid"]
        s = _thin(int(v.sum()))
        for a, name in zip(row, axes_names, strict=True):
            unit = "µrad" if name == "theta" else "µm"
            if name == "theta" and r.dof != 3:
                a.text(0.5, 0.5, "dof 2: theta held", ha="center", transform=a.transAxes)
                a.set_yticks([])
                continue
            e = r.err[name][v]
            lin = _linthresh(e)
            a.plot(r.cols["t_s"][v][s], e[s], lw=0.8, color="C0")
            a.set_yscale("symlog", linthresh=lin)
            a.axhline(0.0, color="k", lw=0.5)
            a.grid(alpha=0.3)
            a.set_ylabel(f"error {name} ({unit})")
            a.set_title(f"{r.label}: {name} (linear within ±{lin:.3g} {unit})", fontsize="medium")
    for a in axs[-1]:
        a.set_xlabel("t (s)")
    fig.suptitle(
        "Position error (estimate − reference) against time, valid samples; one row per run\n"
        "each axis linear over the bulk of its errors (median ± 6 robust σ), logarithmic beyond"
    )
    return fig


def error_map_figure(runs, log):
    """The error map: one panel per run, one logarithmic colour scale shared by all."""
    from matplotlib.colors import LogNorm

    n = len(runs)
    fig = _figure(5.5 * n + 1.5, 5.0)
    axs = fig.subplots(1, n, squeeze=False)[0]
    rx_all, ry_all = log.reference["x_mm"], log.reference["y_mm"]
    lo = np.array([np.nanmin(rx_all), np.nanmin(ry_all)])
    hi = np.array([np.nanmax(rx_all), np.nanmax(ry_all)])
    cell = max(float(np.max(hi - lo)), 1e-3) * 1.02 / _MAP_BINS  # square cells
    bins = []
    for k in range(2):
        nb = max(1, int(np.ceil((hi[k] - lo[k]) * 1.02 / cell)))
        mid = 0.5 * (lo[k] + hi[k])
        bins.append(mid + (np.arange(nb + 1) - nb / 2) * cell)
    maps = []
    for r in runs:
        v = r.cols["valid"]
        rx, ry = rx_all[r.ref_idx][v], ry_all[r.ref_idx][v]
        mag = np.hypot(r.err["x"][v], r.err["y"][v])
        ok = np.isfinite(mag)
        s, _, _ = np.histogram2d(rx[ok], ry[ok], bins=bins, weights=mag[ok])
        c, _, _ = np.histogram2d(rx[ok], ry[ok], bins=bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            maps.append(np.where(c > 0, s / c, np.nan))
    cells = np.concatenate([m[np.isfinite(m) & (m > 0)] for m in maps]) if maps else np.zeros(0)
    vmin, vmax = (float(cells.min()), float(cells.max())) if cells.size else (1.0, 10.0)
    norm = LogNorm(vmin=vmin, vmax=max(vmax, vmin * 1.0001))
    im = None
    for a, r, m in zip(axs, runs, maps, strict=True):
        im = a.pcolormesh(
            bins[0], bins[1], np.ma.masked_invalid(m.T), cmap="viridis", norm=norm, shading="flat"
        )
        a.set_xlabel("reference x (mm)")
        a.set_ylabel("reference y (mm)")
        a.set_aspect("equal", adjustable="box")
        a.set_title(f"{r.label}: median cell {np.nanmedian(m):.3g} µm" if np.isfinite(m).any() else r.label)
    fig.colorbar(im, ax=list(axs), label="mean |error| in the cell (µm, log scale, same for every panel)")
    fig.suptitle(
        f"Error map: valid samples binned over reference x, y ({cell:.2g} mm cells; empty cells blank)"
    )
    return fig


def error_hist_figure(runs):
    """Error histograms: one row per run (x, y), each over the run's own range; what falls
    outside that range is counted and said."""
    axes_names = ["x", "y"]
    n = len(runs)
    fig = _figure(10.0, 3.0 * n + 0.8)
    axs = fig.subplots(n, 2, squeeze=False)
    for row, r in zip(axs, runs, strict=True):
        for a, name in zip(row, axes_names, strict=True):
            v = r.err[name][r.cols["valid"]]
            v = v[np.isfinite(v)]
            a.set_xlabel(f"error {name} (µm)")
            a.set_ylabel("valid samples per bin")
            a.grid(alpha=0.3)
            if v.size == 0:
                a.text(0.5, 0.5, "no valid samples", ha="center", transform=a.transAxes)
                a.set_title(f"{r.label}: {name}", fontsize="medium")
                continue
            med, half = _bulk(v)  # slips of millimetres would squash the rest into one bin
            lo, hi = max(float(v.min()), med - half), min(float(v.max()), med + half)
            if hi <= lo:
                lo, hi = lo - 1.0, hi + 1.0
            outside = int(np.sum((v < lo) | (v > hi)))
            a.hist(
                v, bins=60, range=(lo, hi), histtype="stepfilled", alpha=0.7, label=f"{v.size} valid samples"
            )
            if outside:
                a.plot([], [], " ", label=f"{outside} beyond [{lo:.3g}, {hi:.3g}] µm (slips?), not drawn")
            a.legend(loc="upper right", fontsize="small")
            a.set_title(f"{r.label}: {name}, bins of {(hi - lo) / 60:.3g} µm", fontsize="medium")
    fig.suptitle(
        "Error distribution (estimate − reference), valid samples; one row per run\n"
        "each over the bulk of its own errors (median ± 6 robust σ); samples beyond are counted"
    )
    return fig


def _residuals(folder, runs, out):
    fig = _figure(9.0, 6.0)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    for r in runs:
        s = _thin(len(r.cols["t_s"]))
        a1.plot(r.cols["t_s"][s], r.cols["residual_rms_v"][s] * 1e3, lw=0.8, label=r.label)
        a2.plot(r.cols["t_s"][s], r.cols["nis"][s], lw=0.8, label=r.label)
    a1.set_ylabel("residual rms (mV)")
    a2.set_ylabel("NIS")
    a2.set_xlabel("t (s)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    a1.legend(loc="upper right", fontsize="small")
    fig.suptitle("Residuals and NIS against time (no reference: accuracy needs one)")
    _save(fig, folder, "residual_time.png", out)


def write_bound_map(folder, result):
    """Write ``bound_map.png`` of a :class:`magpipe.layout_check.LayoutCheckResult`; its path.

    Panels over one pitch (theta = 0 slice for dof 3): the x and y Cramer-Rao bound (um)
    and the distance of each pose's nearest look-alike (sigma), ambiguous poses marked.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError("--plots expects a folder; this is a file", path=folder)
    folder.mkdir(parents=True, exist_ok=True)
    mp = result.maps
    k = int(np.argmin(np.abs(mp["theta_rad"])))
    gx, gy = mp["x_mm"], mp["y_mm"]
    step = gx[1] - gx[0] if len(gx) > 1 else 1.0
    ex = np.append(gx, gx[-1] + step) - step / 2
    ey = np.append(gy, gy[-1] + step) - step / 2
    fig = _figure(16.0, 5.0)
    axs = fig.subplots(1, 3)
    for a, j, name in ((axs[0], 0, "x"), (axs[1], 1, "y")):
        v = mp["std"][:, :, k, j] * 1e3
        im = a.pcolormesh(ex, ey, np.ma.masked_invalid(v.T), cmap="viridis", shading="flat")
        fig.colorbar(im, ax=a, label=f"CRLB std {name} (µm)")
        a.set_title(f"Cramér-Rao bound on {name}")
    d = mp["distance_sigma"][:, :, k]
    im = axs[2].pcolormesh(
        ex, ey, np.ma.masked_invalid(np.where(np.isfinite(d), d, np.nan).T), cmap="magma", shading="flat"
    )
    fig.colorbar(im, ax=axs[2], label="nearest look-alike (σ, noise-weighted)")
    thr = result.ambiguity["threshold_sigma"]
    axs[2].set_title(f"Ambiguity margin (< {thr:g} σ is ambiguous)")
    amb = mp["ambiguous"].reshape(len(gx), len(gy), -1)[:, :, k]
    ii, jj = np.nonzero(amb)
    if ii.size:
        axs[2].plot(gx[ii], gy[jj], "o", mfc="none", mec="cyan", ms=6, label="ambiguous")
        axs[2].legend(loc="upper right", fontsize="small")
    w = result.worst_pose
    on_slice = abs(w["theta_rad"] - mp["theta_rad"][k]) < 1e-12
    for a in axs:
        if on_slice:
            a.plot([w["x_mm"]], [w["y_mm"]], "x", color="red", ms=10, mew=2)
        a.set_xlabel("x (mm)")
        a.set_ylabel("y (mm)")
        a.set_aspect("equal", adjustable="box")
    th = "" if result.dof == 2 else f", θ = {np.rad2deg(mp['theta_rad'][k]):.1f}°"
    where = (
        "× = worst bound"
        if on_slice
        else f"worst bound at θ = {np.rad2deg(w['theta_rad']):.1f}°, ({w['x_mm']:.1f}, {w['y_mm']:.1f}) mm"
    )
    fig.suptitle(f"Layout {result.layout} over one pitch (dof {result.dof}{th}); {where}")
    out = []
    _save(fig, folder, "bound_map.png", out)
    return out[0]
