"""The ``report`` command: a thin layer over :func:`magpipe.report.report`."""

from __future__ import annotations

import click

from ..errors import GateFailed
from .command import command
from .options import FILE, POSITIVE, file_option, gate_options, output_option, plots_option, say


@command()
@click.argument("trajectories", nargs=-1, required=True, type=FILE)
@file_option(
    "--reference",
    default=None,
    help="Log with the true positions (x_mm, y_mm[, theta_rad]), matched by t_s.",
)
@output_option("REPORT.parquet to write: per-sample errors, the metrics in its metadata.")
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
@file_option(
    "--caltable",
    default=None,
    help="Calibration table Parquet to add to the MCAP as a foxglove.Grid.",
)
@plots_option("Folder for PNG plots (created if missing).")
@file_option(
    "--model",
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
def report(trajectories, output, json_path, mcap, plots, **options):
    """Report a run's accuracy against a reference (or its consistency without one).

    Several trajectories are put side by side (e.g. before/after calibration).
    """
    from ..atomic import check_outputs
    from ..report import report as run

    if json_path == "-" and mcap == "-":
        raise click.UsageError("only one of --json and --mcap can write to stdout (-)")
    check_outputs([(output, ".parquet"), (json_path, ".json"), (mcap, ".mcap"), (plots, "/")])
    to_stdout = "-" in (json_path, mcap)

    def show(res):
        click.echo(res.table(), err=to_stdout)

    try:
        # the other options are named as the library's parameters
        res = run(list(trajectories), output, json_path=json_path, mcap=mcap, plots=plots, **options)
    except GateFailed as exc:
        show(exc.result)
        raise
    show(res)
    for kind, path in res.outputs.items():
        if kind == "plots":
            say(f"plots: {len(path)} PNGs in {plots}")
        elif path != "-":
            say(f"{kind}: {path}")
