"""The ``layout-check`` command: a thin layer over :func:`magpipe.layout_check.layout_check`."""

from __future__ import annotations

import click

from .command import command
from .options import FILE, POSITIVE, Real, dof_option, file_option, plots_option, say


@command("layout-check")
@click.argument("layout", type=FILE)
@file_option(
    "--model",
    required=True,
    help="Model JSON whose sensors' world fields and noise to evaluate.",
)
@dof_option("2: x, y (theta held at 0); 3: x, y, theta over --theta-range-deg.")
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
@plots_option("Folder for the bound map PNG (created if missing).")
def layout_check(layout, model, dof, grid_n, theta_range_deg, sigmas, field_from, plots):
    """Check a sensor layout before building it: Cramer-Rao bound and ambiguity over a pitch."""
    from ..atomic import check_outputs
    from ..layout_check import layout_check as run

    check_outputs([(plots, "/")])
    res = run(
        layout,
        model,
        dof=dof,
        grid=grid_n,
        theta_range_deg=theta_range_deg,
        sigmas=sigmas,
        field_from=field_from,
        plots=plots,
    )
    click.echo(res.summary())
    for p in res.plots:
        say(f"plot: {p}")
