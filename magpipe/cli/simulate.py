"""The ``simulate`` command: a thin layer over :func:`magpipe.simulate.simulate`."""

from __future__ import annotations

import math

import click

from .command import command
from .options import (
    NONNEG,
    POSITIVE,
    SEED,
    Real,
    choice_option,
    output_option,
    parse_harmonics,
    say,
    value_option,
)

DEG = Real(0, 90)  # an angle error, deg
SHARE = Real(0, 1, max_open=True)  # a relative error


@command()
@value_option("--layout", "kawato3", None, "Layout JSON or built-in name.")
@value_option(
    "--trajectory",
    "zigzag",
    None,
    "zigzag, steps, circle, fast, sweeps, rotation, raster, standstill, or a CSV/Parquet "
    "of t_s, x_mm, y_mm[, theta_rad].",
)
@value_option(("--rate", "rate_hz"), 800.0, POSITIVE, "Sampling rate, Hz.")
@value_option(("--duration", "duration_s"), 20.0, POSITIVE, "Length, s.")
@value_option("--seed", 1, SEED, "Seed of the run's noise.")
@value_option("--sensor-seed", 0, SEED, "Seed of the sensors' imperfections (the same platen across runs).")
@choice_option(
    ("--field", "field_kind"), ["fourier", "halbach"], "Fourier model or physical Halbach matrix (magpylib)."
)
@choice_option("--basis", ["separable", "full"], "Fourier field: basis.")
@value_option("--harmonics", "1,5", None, "Fourier field: harmonics.")
@value_option("--amplitude-v", 0.4, POSITIVE, "Fourier field: fundamental amplitude, V.")
@value_option("--noise-mv", 1.0, NONNEG, "White reading noise, mV rms.")
@value_option("--offset-mv", 0.0, NONNEG, "Channel offsets, mV (1 sigma).")
@value_option("--gain-error", 0.0, SHARE, "Relative gain errors (1 sigma).")
@value_option("--misalign-deg", 0.0, DEG, "Sensor axis misalignment, deg (1 sigma).")
@value_option("--sensor-pos-error-mm", 0.0, NONNEG, "Sensor position errors on the platen, mm (1 sigma).")
@value_option("--axis-error-deg", 0.0, DEG, "Each channel's own in-plane axis error, deg.")
@value_option("--tilt-deg", 0.0, DEG, "Each channel's out-of-plane axis tilt, deg.")
@click.option(
    "--uniform-errors",
    is_flag=True,
    help="Sensor errors are tolerances: drawn uniformly within +-value, not as 1-sigma normals.",
)
@value_option("--pitches", 12, click.IntRange(1, 1000), "Halbach: array size in pitches.")
@choice_option(
    "--pattern",
    ["superposed", "crossed"],
    "Halbach: Kawato-Kim's superposed matrix or Trumper's crossed (product) matrix.",
)
@value_option(
    "--gap-mm",
    None,
    POSITIVE,
    "Air gap, mm (Fourier: the truth moved there by the Laplace decay; Halbach: the "
    "array's gap); adds a z_mm column. Default: the layout's.",
)
@value_option("--remanence-spread", 0.0, SHARE, "Halbach: per-magnet remanence spread (0.01 = 1%).")
@value_option("--direction-error-deg", 0.0, DEG, "Halbach: magnetization direction error, deg.")
@value_option("--magnet-pos-error-mm", 0.0, NONNEG, "Halbach: magnet position error, mm.")
@value_option("--magnet-seed", 0, SEED, "Halbach: seed of the fabrication errors.")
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
