"""The ``layout-check`` command: a thin layer over :func:`magpipe.layout_check.layout_check`."""

from __future__ import annotations

import click

from .command import command
from .options import FILE, POSITIVE, Real, dof_option, file_option, plots_option, say, value_option


@command("layout-check")
@click.argument("layout", type=FILE)
@file_option("--model", required=True, help="Model JSON whose sensors' world fields and noise to evaluate.")
@dof_option("2: x, y (theta held at 0); 3: x, y, theta over --theta-range-deg.")
@value_option("--grid", 24, click.IntRange(2, 1000), "Grid points per pitch axis.")
@value_option("--theta-range-deg", 16.0, Real(0, 180), "dof 3: half-range of theta, deg.")
@value_option(
    "--sigmas", 3.0, POSITIVE, "Readings closer than this (noise-weighted norm) count as ambiguous."
)
@click.option(
    "--field-from",
    default=None,
    metavar="SENSOR",
    help="Give sensors the model does not know the field of this model sensor.",
)
@plots_option("Folder for the bound map PNG (created if missing).")
def layout_check(layout, model, plots, **options):
    """Check a sensor layout before building it: Cramer-Rao bound and ambiguity over a pitch."""
    from ..atomic import check_outputs
    from ..layout_check import layout_check as run

    check_outputs([(plots, "/")])
    res = run(layout, model, plots=plots, **options)  # options named as the library's parameters
    click.echo(res.summary())
    for p in res.plots:
        say(f"plot: {p}")
