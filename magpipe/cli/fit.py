"""The ``fit`` command: a thin layer over :func:`magpipe.fit.fit`."""

from __future__ import annotations

import click

from .command import command
from .options import FILE, HARMONICS_HELP, POSITIVE, output_option, parse_harmonics


@command()
@click.argument("log", type=FILE)
@output_option("Model JSON to write.")
@click.option("--harmonics", default="1,5", show_default=True, help=HARMONICS_HELP)
@click.option(
    "--terms",
    "basis",
    type=click.Choice(["separable", "full", "auto"]),
    default="separable",
    show_default=True,
    help="Basis: the seeds' separable form, the full 2D series, or auto.",
)
@click.option(
    "--gap-mm", default=None, type=POSITIVE, help="Air gap the fit holds at (default: the layout's)."
)
@click.option(
    "--shared",
    is_flag=True,
    help="One field map of the array with per-channel gain and offset and per-sensor "
    "misalignment and position error (transfers to other layouts).",
)
def fit(log, output, harmonics, basis, gap_mm, shared):
    """Fit the field model to a log's reference positions (batch least squares)."""
    from ..atomic import check_outputs
    from ..fit import fit as run

    check_outputs({output: ".json"})
    res = run(log, output, basis=basis, harmonics=parse_harmonics(harmonics), gap_mm=gap_mm, shared=shared)
    click.echo(res.summary(), err=str(output) == "-")  # stdout carries the model then
