"""The ``simulate`` command: a thin layer over :func:`magpipe.simulate.simulate`."""

from __future__ import annotations

import math

import click

from .command import command
from .options import NONNEG, POSITIVE, SEED, Real, output_option, parse_harmonics, say


@command()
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
@output_option("Log Parquet to write.")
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
    from ..atomic import check_outputs
    from ..layout import load_layout
    from ..simulate import Imperfections
    from ..simulate import simulate as run

    check_outputs({output: ".parquet"})
    lay = load_layout(layout)
    hs = parse_harmonics(harmonics)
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
        from ..field.halbach import HalbachConfig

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
    say(res.summary())
