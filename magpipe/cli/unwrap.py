"""The ``unwrap`` command: a thin layer over :func:`magpipe.unwrap.unwrap`."""

from __future__ import annotations

import click

from .command import command
from .options import FILE, FINITE, POSITIVE, Real, file_option, output_option, say


@command()
@click.argument("traj", type=FILE)
@click.option("--pitch-mm", type=POSITIVE, default=None, help="Pitch (default: from the file's layout).")
@click.option("--zero-x-mm", type=FINITE, default=None, help="Mechanical zero x (default: layout's).")
@click.option("--zero-y-mm", type=FINITE, default=None, help="Mechanical zero y (default: layout's).")
@click.option(
    "--ambiguous-rad",
    default=2.827,
    type=Real(0, 3.141592653589793, min_open=True),
    show_default=True,
    help="A jump at least this large (rad, up to pi) is counted as ambiguous.",
)
@file_option(
    "--model",
    "model_path",
    default=None,
    help="Model JSON whose symmetry lattice wrapped x_mm, y_mm repeat on (a crossed matrix: "
    "every (p/2, p/2)); default the file's own, else every pitch.",
)
@output_option("Parquet to write.")
def unwrap(traj, model_path, output, **options):
    """Count whole pitches crossed in a trajectory of within-pitch phases or positions."""
    from ..atomic import check_outputs
    from ..unwrap import unwrap as run

    check_outputs({output: ".parquet"})
    lattice = None
    if model_path is not None:
        from ..field.model import load_model

        lattice = load_model(model_path).lattice().basis_mm
    res = run(traj, output, lattice_mm=lattice, **options)  # options named as the library's parameters
    say(res.summary())
