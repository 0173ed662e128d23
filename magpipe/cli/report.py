"""The ``report`` and ``layout-check`` commands (registered on :data:`magpipe.cli.main`)."""

from __future__ import annotations

import click

from .cli import POSITIVE, Real, _say, gate_options, main
from .errors import GateFailed


@main.command()
@click.argument("trajectories", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option(
    "--reference",
    type=click.Path(dir_okay=False),
    default=None,
    help="Log with the true positions (x_mm, y_mm[, theta_rad]), matched by t_s.",
)
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False),
    help="REPORT.parquet to write: per-sample errors, the metrics in its metadata.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, allow_dash=True),
    default=None,
    help="SUMMARY.json to write (- for stdout).",
)
@click.option(
    "--mcap",
    type=click.Path(dir_okay=False, allow_dash=True),
    default=None,
    help="REPORT.mcap to write for Foxglove (- for stdout).",
)
@click.option(
    "--mcap-max-rate",
    "mcap_max_rate_hz",
    type=POSITIVE,
    default=200.0,
    show_default=True,
    help="Decimate the MCAP's streams to at most this rate, Hz.",
)
@click.option(
    "--caltable",
    type=click.Path(dir_okay=False),
    default=None,
    help="Calibration table Parquet to add to the MCAP as a foxglove.Grid.",
)
@click.option(
    "--plots",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder for PNG plots (created if missing).",
)
@click.option(
    "--model",
    type=click.Path(dir_okay=False),
    default=None,
    help="Model JSON for the Cramer-Rao bound (default: the one the estimate used).",
)
@click.option(
    "--noise-mv",
    type=POSITIVE,
    default=None,
    help="The sensors' own reading noise for the Cramer-Rao bound, mV (default: the noise "
    "the estimate assumed, which includes a model's residual error).",
)
@gate_options()
def report(
    trajectories,
    reference,
    output,
    json_path,
    mcap,
    mcap_max_rate_hz,
    caltable,
    plots,
    model,
    noise_mv,
    fail_above_um,
    metric,
):
    """Report a run's accuracy against a reference (or its consistency without one).

    Several trajectories are put side by side (e.g. before/after calibration).
    """
    from .atomic import check_outputs
    from .report import report as run

    if json_path == "-" and mcap == "-":
        raise click.UsageError("only one of --json and --mcap can write to stdout (-)")
    check_outputs([(output, ".parquet"), (json_path, ".json"), (mcap, ".mcap"), (plots, "/")])
    to_stdout = "-" in (json_path, mcap)

    def show(res):
        click.echo(res.table(), err=to_stdout)

    try:
        res = run(
            list(trajectories),
            output,
            reference=reference,
            model=model,
            json_path=json_path,
            mcap=mcap,
            plots=plots,
            caltable=caltable,
            fail_above_um=fail_above_um,
            metric=metric,
            mcap_max_rate_hz=mcap_max_rate_hz,
            noise_mv=noise_mv,
        )
    except GateFailed as exc:
        show(exc.result)
        raise
    show(res)
    for kind, path in res.outputs.items():
        if kind == "plots":
            _say(f"plots: {len(path)} PNGs in {plots}")
        elif path != "-":
            _say(f"{kind}: {path}")


@main.command("layout-check")
@click.argument("layout", type=click.Path(dir_okay=False))
@click.option(
    "--model",
    required=True,
    type=click.Path(dir_okay=False),
    help="Model JSON whose sensors' world fields and noise to evaluate.",
)
@click.option(
    "--dof",
    type=click.Choice(["2", "3"]),
    default="2",
    show_default=True,
    help="2: x, y (theta held at 0); 3: x, y, theta over --theta-range-deg.",
)
@click.option(
    "--grid",
    "grid_n",
    type=click.IntRange(2, 1000),
    default=24,
    show_default=True,
    help="Grid points per pitch axis.",
)
@click.option(
    "--theta-range-deg",
    type=Real(0, 180),
    default=16.0,
    show_default=True,
    help="dof 3: half-range of theta, deg.",
)
@click.option(
    "--sigmas",
    type=POSITIVE,
    default=3.0,
    show_default=True,
    help="Readings closer than this (noise-weighted norm) count as ambiguous.",
)
@click.option(
    "--field-from",
    default=None,
    metavar="SENSOR",
    help="Give sensors the model does not know the field of this model sensor.",
)
@click.option(
    "--plots",
    type=click.Path(file_okay=False),
    default=None,
    help="Folder for the bound map PNG (created if missing).",
)
def layout_check(layout, model, dof, grid_n, theta_range_deg, sigmas, field_from, plots):
    """Check a sensor layout before building it: Cramer-Rao bound and ambiguity over a pitch."""
    from .atomic import check_outputs
    from .layout_check import layout_check as run

    check_outputs([(plots, "/")])
    res = run(
        layout,
        model,
        dof=int(dof),
        grid=grid_n,
        theta_range_deg=theta_range_deg,
        sigmas=sigmas,
        field_from=field_from,
        plots=plots,
    )
    click.echo(res.summary())
    for p in res.plots:
        _say(f"plot: {p}")
