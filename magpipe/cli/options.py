"""What the commands share: number types, option decorators, value parsers, ``say``."""

from __future__ import annotations

import math

import click

HARMONICS_HELP = "comma-separated harmonics, e.g. 1,5, or 'auto' (chosen by held-out residual)"


class Real(click.FloatRange):
    """A finite float in a range (``nonzero``: not 0): anything else is a usage error (exit 2)."""

    name = "number"

    def __init__(self, min=None, max=None, min_open=False, max_open=False, nonzero=False):
        super().__init__(min, max, min_open=min_open, max_open=max_open)
        self.nonzero = nonzero

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        if self.nonzero and rv == 0:
            self.fail(f"{value!r} must not be 0.", param, ctx)
        return rv


POSITIVE = Real(0, min_open=True)  # > 0
NONNEG = Real(0)  # >= 0
FINITE = Real()
SEED = click.IntRange(0, 2**63 - 1)
FILE = click.Path(dir_okay=False)
FOLDER = click.Path(file_okay=False)


def say(msg):
    """Print a message on stderr (stdout is for data and results)."""
    click.echo(msg, err=True)


def value_option(decls, default, kind, help, **kwargs):
    """An option of one value, its default shown; ``decls`` a name or a tuple of names."""
    decls = (decls,) if isinstance(decls, str) else decls
    return click.option(
        *decls, default=default, type=kind, show_default=default is not None, help=help, **kwargs
    )


def choice_option(decls, choices, help):
    """An option of one of ``choices``, the first the default (shown)."""
    return value_option(decls, choices[0], click.Choice(choices), help)


def file_option(*decls, **kwargs):
    """An option naming a file (not a folder)."""
    return click.option(*decls, type=FILE, **kwargs)


def output_option(help):
    """The required ``-o/--output`` file."""
    return file_option("-o", "--output", required=True, help=help)


def plots_option(help):
    """``--plots``: a folder for PNG plots."""
    return click.option("--plots", type=FOLDER, default=None, help=help)


def dof_option(help):
    """``--dof``: 2 or 3 degrees of freedom, given to the command as an int."""
    return click.option("--dof", type=click.Choice([2, 3]), default=2, show_default=True, help=help)


def gate_options(what=""):
    """The report gate's pair of options, ``--fail-above-um`` and ``--metric`` (exit code 3)."""

    def deco(f):
        f = click.option(
            "--metric",
            type=click.Choice(["max", "rmse", "p95", "p99"]),
            default="max",
            show_default=True,
            help="Error statistic that --fail-above-um gates.",
        )(f)
        return click.option(
            "--fail-above-um",
            type=POSITIVE,
            default=None,
            help=f"Exit with code 3 when the --metric error of x or y{what} exceeds this, um.",
        )(f)

    return deco


def parse_harmonics(value):
    """``1,5`` -> (1, 5); ``auto`` stays."""
    if value == "auto":
        return "auto"
    try:
        hs = tuple(int(h) for h in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected e.g. 1,5 or auto; got {value!r}") from None
    if any(h < 1 for h in hs):
        raise click.BadParameter(f"harmonics must be positive; got {value!r}")
    return hs


def positive_or_auto(value, what="a number"):
    """A finite positive float, or ``auto``."""
    if value == "auto":
        return "auto"
    try:
        v = float(value)
    except ValueError:
        raise click.BadParameter(f"expected {what} or auto; got {value!r}") from None
    if not (v > 0 and v != float("inf")):
        raise click.BadParameter(f"must be a finite positive number; got {value!r}")
    return v
