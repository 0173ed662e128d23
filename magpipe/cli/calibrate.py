"""The ``calibrate`` and ``apply-cal`` commands: thin layers over magpipe.calibrate and magpipe.fieldmap."""

from __future__ import annotations

import click

from .command import command
from .options import (
    FILE,
    POSITIVE,
    choice_option,
    file_option,
    output_option,
    positive_or_auto,
    say,
    value_option,
)


def _map_step(ctx, param, value):
    return positive_or_auto(value, "a number of mm")


@command()
@click.argument("traj", required=False, type=FILE)
@file_option(
    "--reference",
    default=None,
    help="The log (with reference columns) the trajectory was estimated from (not with --surface maps).",
)
@choice_option(
    "--kind",
    ["lut", "field"],
    "lut: a 2D table of the position error; field: residual maps of the field added to --model.",
)
@value_option("--cell-mm", 1.0, POSITIVE, "lut: cell size, mm.")
@click.option("--periodic", is_flag=True, help="lut: fold the positions into one pitch.")
@click.option(
    "--min-count",
    type=click.IntRange(1),
    default=None,
    help="Fewest samples in a cell for it to count (lut: valid samples per cell, "
    "default 5; field: samples of a sensor per map cell, default 2).",
)
@choice_option(
    "--fill",
    ["none", "nearest"],
    "lut: empty cells stay outside the table (none) or take the nearest "
    "non-empty cell's value (nearest, marked filled).",
)
@choice_option(
    "--outside",
    ["invalid", "clamp"],
    "lut: the table's policy beyond its edges (invalid: valid=false; clamp: the "
    "edge value); both set flag 64.",
)
@choice_option(
    "--surface",
    ["cells", "spline", "maps"],
    "lut: each cell holds its samples' mean error (cells), or a smoothing cubic B-spline "
    "over all samples, knots one cell apart, at the cell centres (spline: fills between "
    "a run's passes), or the --model's error on the readings of field maps (maps: needs "
    "--maps, no run; a cell a quarter of the gap or less).",
)
@file_option(
    "--model",
    "model_path",
    default=None,
    help="field: the model JSON to add residual maps to; lut --surface maps: the model the runs "
    "are estimated with.",
)
@file_option(
    "--maps",
    "maps_path",
    default=None,
    help="lut --surface maps: a model with field maps (calibrate --kind field) to compute the table from.",
)
@click.option(
    "--dof",
    type=click.IntRange(2, 3),
    default=2,
    show_default=True,
    help="lut --surface maps: the runs' degrees of freedom.",
)
@click.option(
    "--map-step-mm",
    default="auto",
    callback=_map_step,
    show_default=True,
    help="field: knot spacing of the cubic B-spline maps, mm, or auto (from the gap down to "
    "the run's line spacing, chosen by held-out residual).",
)
@click.option(
    "--smooth",
    default="auto",
    show_default=True,
    help="field: curvature penalty weight (relative to the data), or auto (chosen by held-out residual).",
)
@output_option("lut: table Parquet to write; field: model JSON to write.")
def calibrate(
    traj,
    reference,
    kind,
    cell_mm,
    periodic,
    min_count,
    fill,
    outside,
    surface,
    model_path,
    maps_path,
    dof,
    map_step_mm,
    smooth,
    output,
):
    """Build a calibration from a run with a reference: a 2D error table or field maps.

    \b
    lut:   magpipe calibrate TRAJ.parquet --reference LOG.parquet -o CAL.parquet
    field: magpipe calibrate --reference LOG.parquet --kind field --model M.json -o M2.json
    maps:  magpipe calibrate --surface maps --maps M2.json --model M.json --cell-mm 0.25 -o CAL.parquet
    """
    from ..atomic import check_outputs
    from ..calibrate import calibrate as run

    if surface == "maps":
        if kind != "lut" or maps_path is None or model_path is None:
            raise click.UsageError(
                "calibrate --surface maps makes a table (--kind lut) from --maps and --model"
            )
        if traj is not None or reference is not None:
            raise click.UsageError("calibrate --surface maps takes no run: the maps are its data")
        from ..calibrate import calibrate_from_maps

        check_outputs({output: ".parquet"})
        say(
            calibrate_from_maps(
                maps_path, model_path, output, cell_mm=cell_mm, dof=dof, fill=fill, outside=outside
            ).summary()
        )
        return
    if reference is None:
        raise click.UsageError("calibrate needs --reference, the log with reference positions")
    if kind == "lut" and traj is None:
        raise click.UsageError(
            "calibrate --kind lut needs TRAJ, the trajectory estimated from the reference log"
        )
    if kind == "field" and model_path is None:
        raise click.UsageError("calibrate --kind field needs --model, the model to map")
    check_outputs({output: ".parquet" if kind == "lut" else ".json"})
    res = run(
        traj,
        reference,
        output,
        kind=kind,
        cell_mm=cell_mm,
        periodic=periodic,
        min_count=min_count,
        fill=fill,
        outside=outside,
        surface=surface,
        model=model_path,
        map_step_mm=map_step_mm,
        smooth=positive_or_auto(smooth),
    )
    if kind == "field" and traj is not None:
        say(f"note: --kind field fits the maps at the reference poses; {traj} is not used")
    say(res.summary())
    if kind == "field":  # how unique each pose of the maps is (estimate --absolute)
        from ..absolute import report_to_calibration

        line = report_to_calibration(res)
        if line:
            say(line)


@command("apply-cal")
@click.argument("traj", type=FILE)
@file_option("--caltable", required=True, help="Calibration table written by `calibrate --kind lut`.")
@click.option(
    "--outside",
    type=click.Choice(["invalid", "clamp"]),
    default=None,
    help="Beyond the table's edges: valid=false (invalid) or the edge value (clamp); "
    "default: the table's policy.",
)
@click.option(
    "--force",
    is_flag=True,
    help="Apply even to a run of another model or layout, or an already corrected one.",
)
@output_option("Corrected trajectory Parquet to write.")
def apply_cal(traj, caltable, outside, force, output):
    """Correct a trajectory with a calibration table (bilinear, never extrapolated)."""
    from ..atomic import check_outputs
    from ..calibrate import apply_cal as run

    check_outputs({output: ".parquet"})
    res = run(traj, caltable, output, outside=outside, force=force)
    say(res.summary())
