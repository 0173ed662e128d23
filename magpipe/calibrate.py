"""calibrate: the entry points of calibration and applying a table to trajectory files.

A 2D error table from a run with a reference (:mod:`magpipe.lut_build`) or from field maps
(:mod:`magpipe.caltable_maps`), or field maps added to a model (:mod:`magpipe.fieldmap`);
:func:`apply_cal` corrects a trajectory file with a table (:mod:`magpipe.caltable`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .caltable import CAL_FORMAT, F_OUTSIDE_TABLE, FILL_RULES, OUTSIDE_POLICIES, CalTable, load_caltable
from .errors import FormatError, InputError
from .lut_build import BATCH_ROWS, DEFAULT_MIN_COUNT, build_lut

__all__ = [
    "CalTable",  # the table and its loader live in magpipe.caltable; here for old imports
    "CalResult",
    "ApplyResult",
    "build_lut",
    "calibrate",
    "calibrate_from_maps",
    "apply_cal",
    "load_caltable",
    "CAL_FORMAT",
    "F_OUTSIDE_TABLE",
    "KINDS",
    "FILL_RULES",
    "OUTSIDE_POLICIES",
]

KINDS = ("lut", "field")


# -- entry points --------------------------------------------------------------------


@dataclass
class CalResult:
    """What :func:`calibrate` did with ``kind="lut"``: the table and where it went."""

    table: CalTable
    output: str | None

    def summary(self):
        m = self.table.meta
        g, st = m["grid"], m["stats"]
        step = g["step_mm"][0]
        lines = [
            f"lut: {g['shape'][0]} x {g['shape'][1]} cells of {step:.4g} mm"
            + (" folded into one pitch" if g["periodic"] else "")
            + f", {st['samples']} valid samples, {st['cells'] - st['cells_empty']} cells "
            f"with >= {m['min_count']} samples, {st['cells_empty']} empty"
            + (
                f" ({st['cells_filled']} filled from the nearest)"
                if st["cells_filled"]
                else " (outside the table)"
            )
            + (f" -> {self.output}" if self.output else "")
        ]
        if "error_rms" not in st:  # from field maps: no run's samples
            lines[0] = (
                lines[0]
                .replace(f"{st['samples']} valid samples", "computed from field maps")
                .replace(f"with >= {m['min_count']} samples", "on the maps")
            )
            return "\n".join(
                lines
                + [
                    f"  {q}: the model's error on the maps' readings, rms {st['table_rms'][q]:.3g} "
                    + ("urad" if q == "theta" else "um")
                    for q in m["quantities"]
                ]
            )
        for q in m["quantities"]:
            u = "urad" if q == "theta" else "um"
            lines.append(
                f"  {q}: error rms {st['error_rms'][q]:.3g} {u}, tabulated "
                f"{st['table_rms'][q]:.3g} {u}, spread within cells "
                f"{st['spread_rms'][q]:.3g} {u}"
            )
        return "\n".join(lines)


def calibrate(
    trajectory,
    reference,
    output,
    *,
    kind="lut",
    cell_mm=1.0,
    periodic=False,
    min_count=None,
    fill="none",
    outside="invalid",
    model=None,
    map_step_mm=None,
    smooth="auto",
    surface="cells",
):
    """Build a calibration and write it: a table (``lut``) or a field-mapped model (``field``).

    ``lut`` needs ``trajectory`` (estimated from ``reference``) and writes a Parquet table;
    ``field`` needs ``model`` and fits residual maps on the ``reference`` log (the
    trajectory is not used), writing a model JSON.  Returns a :class:`CalResult` or a
    :class:`magpipe.fieldmap.FieldCalResult`.
    """
    from .atomic import check_not_input

    if kind not in KINDS:
        raise InputError(f"kind must be one of {', '.join(KINDS)}; got {kind!r}")
    if kind == "field":
        from .fieldmap import DEFAULT_MIN_COUNT as MAP_MIN
        from .fieldmap import DEFAULT_STEP_MM, calibrate_field

        if model is None:
            raise InputError("field calibration needs the model to map (--model)")
        return calibrate_field(
            reference,
            model,
            output,
            step_mm=DEFAULT_STEP_MM if map_step_mm is None else map_step_mm,
            smooth=smooth,
            min_count=MAP_MIN if min_count is None else min_count,
        )
    if trajectory is None:
        raise InputError("a calibration table needs the trajectory estimated from the reference log")
    check_not_input(output, [trajectory, reference])
    table = build_lut(
        trajectory,
        reference,
        cell_mm=cell_mm,
        periodic=periodic,
        min_count=DEFAULT_MIN_COUNT if min_count is None else min_count,
        fill=fill,
        outside=outside,
        surface=surface,
    )
    if output is not None:
        table.save(output)
    return CalResult(table, None if output is None else str(output))


def calibrate_from_maps(maps, model, output, *, cell_mm=0.25, dof=2, fill="none", outside="invalid"):
    """Write the table of ``model``'s error on the readings of field maps ``maps`` (model JSON
    paths or FieldModels; :mod:`magpipe.caltable_maps`); returns a :class:`CalResult`."""
    from .atomic import check_not_input
    from .caltable_maps import table_from_maps
    from .field.model import load_model

    if fill not in FILL_RULES:
        raise InputError(f"fill must be one of {', '.join(FILL_RULES)}; got {fill!r}")
    if outside not in OUTSIDE_POLICIES:
        raise InputError(f"outside policy must be one of {', '.join(OUTSIDE_POLICIES)}; got {outside!r}")
    paths = [p for p in (maps, model) if not hasattr(p, "layout")]
    check_not_input(output, paths)
    maps = maps if hasattr(maps, "layout") else load_model(maps)
    model = model if hasattr(model, "layout") else load_model(model)
    table = table_from_maps(maps, model, cell_mm=cell_mm, dof=dof, fill=fill, outside=outside)
    if output is not None:
        table.save(output)
    return CalResult(table, None if output is None else str(output))


@dataclass
class ApplyResult:
    """What :func:`apply_cal` did: samples, how many were corrected, outside the table."""

    output: str
    samples: int
    corrected: int
    outside: int
    invalidated: int
    valid: int

    def summary(self):
        return (
            f"applied the table to {self.samples} samples: {self.corrected} corrected, "
            f"{self.outside} outside the table ({self.invalidated} marked invalid), "
            f"{self.valid} valid -> {self.output}"
        )


def apply_cal(trajectory, caltable, output, *, outside=None, force=False):
    """Apply a calibration table to a trajectory file; write the corrected one (atomic).

    Parameters
    ----------
    trajectory : path of a ``magpipe.trajectory/1`` file
    caltable : path of a ``magpipe.caltable/1`` file
    output : path of the trajectory to write
    outside : ``invalid`` or ``clamp`` (default: the table's policy)
    force : apply to a run of another model or layout, or an already corrected one
    """
    from .atomic import check_not_input
    from .io.table import TableWriter, iter_batches, open_table
    from .io.trajectory import TRAJ_FORMAT

    check_not_input(output, [trajectory, caltable])
    pf, meta = open_table(trajectory, TRAJ_FORMAT)
    cal = load_caltable(caltable, outside=outside, force=force)
    cal.check_trajectory(meta, trajectory, caltable)
    for c in ("x_mm", "y_mm", "valid", "flags"):
        if c not in pf.schema_arrow.names:
            raise FormatError(f"missing column {c}", path=trajectory, column=c)
    n = corrected = off = invalidated = valid = 0
    header = {k: v for k, v in meta.items() if k != "caltable"}
    with TableWriter(output, header) as w:
        for b in iter_batches(pf, pf.schema_arrow.names, trajectory, BATCH_ROWS):
            out, applied = cal._apply(b)
            hit = (out["flags"] & F_OUTSIDE_TABLE) > 0
            was = np.asarray(b["valid"], bool)
            n += len(hit)
            off += int(hit.sum())
            corrected += int(applied.sum())
            invalidated += int((was & ~out["valid"]).sum())
            valid += int(out["valid"].sum())
            w.write(out)
        w.footer = {
            "caltable": {
                **cal.describe(caltable),
                "applied": {"samples": n, "corrected": corrected, "outside": off, "invalidated": invalidated},
            }
        }
    return ApplyResult(str(output), n, corrected, off, invalidated, valid)
