"""The magpipe command line: a thin click layer over the library.

Each command parses its options, makes one library call and prints what it did
on stderr (data and result summaries on stdout).  Library errors become
``Error: ...`` with exit code 1 (3 for a failed report gate); usage errors are
click's own (exit 2).  Heavy modules are imported inside the commands.
"""

from __future__ import annotations

import math
import os
import sys
import traceback

import click

from . import __version__
from .errors import MagpipeError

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


SEED = click.IntRange(0, 2**63 - 1)


def _set_verbose(ctx, param, value):
    if value:
        ctx.meta["magpipe.verbose"] = True


class _Command(click.Command):
    """A subcommand that also takes ``-v`` (tracebacks), so it may follow the command name."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params.append(
            click.Option(
                ["-v", "--verbose"],
                is_flag=True,
                expose_value=False,
                is_eager=True,
                callback=_set_verbose,
                help="Show tracebacks of errors.",
            )
        )


def _quiet_broken_pipe():
    """The reader of stdout went away: end quietly, as Unix tools do (exit 141 = 128 + SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # nothing more to flush at exit
    except (OSError, ValueError, AttributeError):
        pass
    raise click.exceptions.Exit(141)


class _Group(click.Group):
    command_class = _Command

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except BrokenPipeError:
            _quiet_broken_pipe()
        except MagpipeError as exc:
            if ctx.meta.get("magpipe.verbose"):
                traceback.print_exc()
            err = click.ClickException(str(exc))
            err.exit_code = exc.exit_code
            raise err from None
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except KeyboardInterrupt:
            raise click.Abort() from None
        except Exception as exc:
            if ctx.meta.get("magpipe.verbose"):
                raise
            raise click.ClickException(
                f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)"
            ) from None


def _say(msg):
    click.echo(msg, err=True)


def _harmonics(value):
    if value == "auto":
        return "auto"
    try:
        hs = tuple(int(h) for h in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected e.g. 1,5 or auto; got {value!r}") from None
    if any(h < 1 for h in hs):
        raise click.BadParameter(f"harmonics must be positive; got {value!r}")
    return hs


def _mapping(pairs):
    out = {}
    for p in pairs:
        if "=" not in p:
            raise click.BadParameter(f"expected CHANNEL=COLUMN; got {p!r}", param_hint="--map")
        k, v = p.split("=", 1)
        out[k.strip()] = v.strip()
    return out


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="magpipe")
@click.option("-v", "--verbose", is_flag=True, help="Show tracebacks of errors.")
@click.pass_context
def main(ctx, verbose):
    """magpipe: positions of a planar stage from Hall sensors over a magnet array.

    A pipeline over logged data: ingest or simulate raw Hall logs, fit the field
    model, estimate trajectories, unwrap periods, calibrate, and report.
    """
    ctx.meta["magpipe.verbose"] = verbose
    # SIGTERM unwinds like Ctrl-C, so temp files are removed and earlier outputs stay intact
    import signal

    signal.signal(signal.SIGTERM, _terminate)


def _terminate(signum, frame):
    raise SystemExit(128 + signum)


@main.command()
@click.argument("raw")
@click.option("--layout", "layout", required=True, help="Layout JSON or built-in name (kawato3, linear4).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Log Parquet to write.")
@click.option(
    "--map",
    "maps",
    multiple=True,
    metavar="CHANNEL=COLUMN",
    help="Read a channel (or x_mm, y_mm, theta_rad) from another column; repeatable.",
)
@click.option("--time-col", default=None, help="Time column (default t_s, t, time or timestamp).")
@click.option("--time-unit", default="s", show_default=True, help="Unit of the time column: s, ms, us or ns.")
@click.option(
    "--scale",
    default=1.0,
    show_default=True,
    type=Real(nonzero=True),
    help="Multiply readings by this to get volts (0.001 for mV).",
)
def ingest(raw, layout, output, maps, time_col, time_unit, scale):
    """Convert a raw CSV, Parquet or MCAP Hall log (or - for stdin) into a magpipe log."""
    from .atomic import check_outputs
    from .ingest import ingest as run

    check_outputs({output: ".parquet"})
    res = run(
        raw, layout, output, mapping=_mapping(maps), time_col=time_col, time_unit=time_unit, scale=scale
    )
    _say(res.summary())


@main.command()
@click.option("--layout", default="kawato3", show_default=True, help="Layout JSON or built-in name.")
@click.option(
    "--trajectory",
    default="zigzag",
    show_default=True,
    help="zigzag, steps, circle, fast, sweeps, rotation, raster, standstill, or a CSV/Parquet "
    "of t_s, x_mm, y_mm[, theta_rad].",
)
@click.option("--rate", "rate_hz", default=800.0, type=POSITIVE, show_default=True, help="Sampling rate, Hz.")
@click.option("--duration", "duration_s", default=10.0, type=POSITIVE, show_default=True, help="Length, s.")
@click.option("--seed", default=1, type=SEED, show_default=True, help="Seed of the run's noise.")
@click.option(
    "--sensor-seed",
    default=0,
    type=SEED,
    show_default=True,
    help="Seed of the sensors' imperfections (the same platen across runs).",
)
@click.option(
    "--field",
    "field_kind",
    type=click.Choice(["fourier", "halbach"]),
    default="fourier",
    show_default=True,
    help="Fourier model or physical Halbach matrix (magpylib).",
)
@click.option(
    "--basis",
    type=click.Choice(["separable", "full"]),
    default="separable",
    show_default=True,
    help="Fourier field: basis.",
)
@click.option("--harmonics", default="1,5", show_default=True, help="Fourier field: harmonics.")
@click.option(
    "--amplitude-v",
    default=0.4,
    type=POSITIVE,
    show_default=True,
    help="Fourier field: fundamental amplitude, V.",
)
@click.option("--noise-mv", default=1.0, type=NONNEG, show_default=True, help="White reading noise, mV rms.")
@click.option(
    "--offset-mv", default=0.0, type=NONNEG, show_default=True, help="Channel offsets, mV (1 sigma)."
)
@click.option(
    "--gain-error",
    default=0.0,
    type=Real(0, 1, max_open=True),
    show_default=True,
    help="Relative gain errors (1 sigma).",
)
@click.option(
    "--misalign-deg",
    default=0.0,
    type=Real(0, 90),
    show_default=True,
    help="Sensor axis misalignment, deg (1 sigma).",
)
@click.option(
    "--sensor-pos-error-mm",
    default=0.0,
    type=NONNEG,
    show_default=True,
    help="Sensor position errors on the platen, mm (1 sigma).",
)
@click.option(
    "--axis-error-deg",
    default=0.0,
    type=Real(0, 90),
    show_default=True,
    help="Each channel's own in-plane axis error, deg.",
)
@click.option(
    "--tilt-deg",
    default=0.0,
    type=Real(0, 90),
    show_default=True,
    help="Each channel's out-of-plane axis tilt, deg.",
)
@click.option(
    "--uniform-errors",
    is_flag=True,
    help="Sensor errors are tolerances: drawn uniformly within +-value, not as 1-sigma normals.",
)
@click.option(
    "--pitches",
    default=12,
    type=click.IntRange(1, 1000),
    show_default=True,
    help="Halbach: array size in pitches.",
)
@click.option(
    "--pattern",
    type=click.Choice(["superposed", "crossed"]),
    default="superposed",
    show_default=True,
    help="Halbach: Kawato-Kim's superposed matrix or Trumper's crossed (product) matrix.",
)
@click.option(
    "--gap-mm",
    default=None,
    type=POSITIVE,
    help="Air gap, mm (Fourier: the truth moved there by the Laplace decay; Halbach: the "
    "array's gap); adds a z_mm column. Default: the layout's.",
)
@click.option(
    "--remanence-spread",
    default=0.0,
    type=Real(0, 1, max_open=True),
    show_default=True,
    help="Halbach: per-magnet remanence spread (0.01 = 1%).",
)
@click.option(
    "--direction-error-deg",
    default=0.0,
    type=Real(0, 90),
    show_default=True,
    help="Halbach: magnetization direction error, deg.",
)
@click.option(
    "--magnet-pos-error-mm",
    default=0.0,
    type=NONNEG,
    show_default=True,
    help="Halbach: magnet position error, mm.",
)
@click.option(
    "--magnet-seed", default=0, type=SEED, show_default=True, help="Halbach: seed of the fabrication errors."
)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Log Parquet to write.")
def simulate(
    layout,
    trajectory,
    rate_hz,
    duration_s,
    seed,
    sensor_seed,
    field_kind,
    basis,
    harmonics,
    amplitude_v,
    noise_mv,
    offset_mv,
    gain_error,
    misalign_deg,
    sensor_pos_error_mm,
    axis_error_deg,
    tilt_deg,
    uniform_errors,
    pitches,
    pattern,
    gap_mm,
    remanence_spread,
    direction_error_deg,
    magnet_pos_error_mm,
    magnet_seed,
    output,
):
    """Simulate a Hall log with the truth in its reference columns."""
    from .atomic import check_outputs
    from .layout import load_layout
    from .simulate import Imperfections
    from .simulate import simulate as run

    check_outputs({output: ".parquet"})
    lay = load_layout(layout)
    hs = _harmonics(harmonics)
    if hs == "auto":
        raise click.BadParameter("simulate needs explicit harmonics", param_hint="--harmonics")
    imp = Imperfections(
        noise_v=noise_mv * 1e-3,
        offset_v=offset_mv * 1e-3,
        gain=gain_error,
        misalign_rad=math.radians(misalign_deg),
        position_mm=sensor_pos_error_mm,
        axis_rad=math.radians(axis_error_deg),
        tilt_rad=math.radians(tilt_deg),
        uniform=uniform_errors,
    )
    halbach = None
    if field_kind == "halbach":
        from .field.halbach import HalbachConfig

        halbach = HalbachConfig(
            pitch_mm=lay.pitch_mm,
            magnet_mm=lay.pitch_mm / 4,
            n_pitches=pitches,
            gap_mm=lay.gap_mm if gap_mm is None else gap_mm,
            remanence_spread=remanence_spread,
            direction_error_deg=direction_error_deg,
            position_error_mm=magnet_pos_error_mm,
            seed=magnet_seed,
            pattern=pattern,
        )
    res = run(
        lay,
        output,
        trajectory=trajectory,
        rate_hz=rate_hz,
        duration_s=duration_s,
        seed=seed,
        sensor_seed=sensor_seed,
        gap_mm=gap_mm,
        field=field_kind,
        basis=basis,
        harmonics=hs,
        amplitude_v=amplitude_v,
        imperfections=imp,
        halbach=halbach,
    )
    _say(res.summary())


@main.command()
@click.argument("log", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Model JSON to write.")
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
    from .atomic import check_outputs
    from .fit import fit as run

    check_outputs({output: ".json"})
    res = run(log, output, basis=basis, harmonics=_harmonics(harmonics), gap_mm=gap_mm, shared=shared)
    click.echo(res.summary(), err=str(output) == "-")  # stdout carries the model then


# the other commands live in their own modules and register on `main`
from . import cli_batch, cli_calibrate, cli_estimate, cli_report  # noqa: E402,F401
