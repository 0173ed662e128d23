"""The report as a plain-text table: a row per metric, a column per run."""

from __future__ import annotations

import numpy as np

from .report_metrics import AXIS_UNIT, INSIDE_MAPS

__all__ = ["format_table"]


def _num(v, unit=""):
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{v:,d}"
    a = abs(v)
    s = (
        f"{v:,.0f}"
        if a >= 1e4
        else f"{v:.1f}"
        if a >= 100
        else f"{v:.2f}"
        if a >= 1
        else f"{v:.3f}"
        if a >= 0.01
        else f"{v:.3g}"
    )
    return s + unit


def _get(d, *keys):
    for k in keys:
        if d is None:
            return None
        d = d.get(k)
    return d


_AXIS_ROWS = (
    ("rmse", "RMSE"),
    ("mean", "mean"),
    ("max", "max |e|"),
    ("p95", "p95 |e|"),
    ("p99", "p99 |e|"),
    ("resolution", "resolution"),
    ("crlb_rms", "CRLB rms"),
)


def _axis_rows(blocks, axes):
    """Table rows of per-axis accuracy statistics.

    Parameters
    ----------
    blocks : per run, a dict holding one block per axis (``accuracy`` or its
        ``inside_maps``), or None where the run has none
    axes : the axes to show

    Returns
    -------
    list of (name, cells)
    """
    rows = []
    for ax in axes:
        u = AXIS_UNIT[ax]
        for key, name in _AXIS_ROWS:
            rows.append((f"  {ax} {name} [{u}]", [_num(_get(b, ax, key)) for b in blocks]))
        rows.append((f"  {ax} RMSE / CRLB", [_num(_get(b, ax, "efficiency")) for b in blocks]))
        rows.append((f"  {ax} max |e| / own CRLB", [_num(_get(b, ax, "max_sigmas")) for b in blocks]))
        for key, name in (("max_at_bound", "median"), ("max_at_bound_p95", "p95")):
            rows.append((f"  {ax} max |e| at CRLB, {name} [{u}]", [_num(_get(b, ax, key)) for b in blocks]))
    return rows


def _inside_rows(runs, axes):
    """Table rows of the accuracy inside the field maps; none when no run has samples outside."""
    blocks = [_get(r, "accuracy", "inside_maps") for r in runs]
    if all(b is None for b in blocks):
        return []
    share = [None if b is None else f"{100 * b['share']:.2f} %" for b in blocks]
    return [
        (f"accuracy inside the field maps: {INSIDE_MAPS}", None),
        ("  share of the valid samples", ["-" if s is None else s for s in share]),
        *_axis_rows(blocks, axes),
    ]


def format_table(summary):
    """The summary as a plain-text table: a row per metric, a column per run."""
    runs = summary["runs"]
    rows = [
        ("", [r["label"] for r in runs]),
        ("solver", [r["solver"] for r in runs]),
        ("samples", [_num(r["samples"]) for r in runs]),
        ("valid", [f"{100 * r['valid_share']:.2f} %" for r in runs]),
    ]
    if summary["has_reference"]:
        rows.append(("accuracy (estimate - reference)", None))
        axes = ("x", "y", "theta") if any(r["dof"] == 3 for r in runs) else ("x", "y")
        rows += _axis_rows([r["accuracy"] for r in runs], axes)
        rows.append(
            ("  standstill segments", [_num(_get(r, "accuracy", "standstill", "segments")) for r in runs])
        )
        rows.append(
            (
                "  period slips (samples/events)",
                [
                    f"{_get(r, 'accuracy', 'slips', 'samples')}/{_get(r, 'accuracy', 'slips', 'events')}"
                    for r in runs
                ],
            )
        )
        rows += _inside_rows(runs, axes)
    rows.append(("consistency", None))
    rows.append(("  residual mean [mV]", [_num(_ms(_get(r, "residual_rms_v", "mean"))) for r in runs]))
    rows.append(("  residual p95 [mV]", [_num(_ms(_get(r, "residual_rms_v", "p95"))) for r in runs]))
    rows.append(
        (
            "  iterations mean/max",
            [f"{_num(_get(r, 'iterations', 'mean'))}/{_num(_get(r, 'iterations', 'max'))}" for r in runs],
        )
    )
    for ax in ("x", "y", "theta"):
        if any(ax in r["precision"] for r in runs):
            rows.append(
                (
                    f"  {ax} precision (cov) [{AXIS_UNIT[ax]}]",
                    [_num(_get(r, "precision", ax, "std_rms")) for r in runs],
                )
            )
    rows.append(
        (
            "  NIS mean/expected",
            [f"{_num(_get(r, 'nis', 'mean'))}/{_num(_get(r, 'nis', 'expected'))}" for r in runs],
        )
    )
    rows.append(("  NIS ratio", [_num(_get(r, "nis", "ratio")) for r in runs]))
    rows.append(
        (
            "  noise mean [mV]",
            [_num(_ms(np.mean(list(r["noise_v"].values()))) if r["noise_v"] else None) for r in runs],
        )
    )
    rows.append(("  throughput [samples/s]", [_num(_get(r, "throughput", "samples_per_s")) for r in runs]))
    for group in ("events", "rejected"):
        names = sorted({k for r in runs for k, v in r[group].items() if v})
        for k in names:
            rows.append(
                (
                    f"  {group[:-1] if group == 'events' else 'rejected'} {k}",
                    [_num(r[group].get(k)) for r in runs],
                )
            )
    w0 = max(len(name) for name, cells in rows if cells is not None)  # a heading may overhang
    widths = [max(len(str(cells[i])) for _, cells in rows if cells is not None) for i in range(len(runs))]
    lines = []
    for name, cells in rows:
        if cells is None:
            lines.append(name)
            continue
        lines.append(
            name.ljust(w0) + "".join("  " + str(c).rjust(w) for c, w in zip(cells, widths, strict=True))
        )
    for note in summary["notes"]:
        lines.append(f"note: {note}")
    gate = summary["gate"]
    if gate is not None:
        lines.append(
            f"gate: {gate['metric']} of x and y <= {gate['threshold_um']:g} um: "
            + ("passed" if gate["passed"] else "FAILED")
        )
    return "\n".join(lines)


def _ms(v):
    return None if v is None else float(v) * 1e3
