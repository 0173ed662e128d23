"""CLI commands `estimate` and `unwrap` (thin layers over magpipe.estimate and magpipe.unwrap)."""

from __future__ import annotations

import sys

import click

from .cli import FINITE, POSITIVE, Real, _say, main
from .errors import GateFailed

REACQUIRE_WARN = 0.05  # share of samples re-acquired above which a run is flagged as slow


def _progress_bar(quiet, label):
    """A stderr progress callback for runs over a second, or None."""
    if quiet or not sys.stderr.isatty():
        return None, None
    import time

    state = {"bar": None, "t0": time.perf_counter()}

    def update(n, total):
        if state["bar"] is None:
            if time.perf_counter() - state["t0"] < 1.0 and n >= total:
                return
            state["bar"] = click.progressbar(length=total, label=label, file=sys.stderr)
            state["bar"].__enter__()
        state["bar"].update(n)

    def close():
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)

    return update, close


@main.command()
@click.argument("log", type=click.Path(dir_okay=False))
@click.option(
    "--model",
    "model_path",
    required=True,
    type=click.Path(dir_okay=False),
    help="Model JSON written by `fit` (or `calibrate --kind field`).",
)
@click.option(
    "--solver",
    type=click.Choice(["nls", "glsdc", "ekf", "ukf"]),
    default="nls",
    show_default=True,
    help="nls: per-sample LM; glsdc: Kawato-Kim; ekf/ukf: Kalman filters.",
)
@click.option(
    "--dof",
    type=click.Choice(["2", "3"]),
    default="2",
    show_default=True,
    help="2: x, y with theta held; 3: x, y, theta.",
)
@click.option(
    "--theta-rad", default=0.0, type=Real(-7, 7), show_default=True, help="Theta held when --dof 2, rad."
)
@click.option("--start-x-mm", type=FINITE, default=None, help="Approximate start x (chooses the pitch).")
@click.option("--start-y-mm", type=FINITE, default=None, help="Approximate start y (chooses the pitch).")
@click.option(
    "--alpha",
    default=0.2,
    type=Real(0, 1, min_open=True),
    show_default=True,
    help="glsdc: scale of each correction.",
)
@click.option(
    "--accel-std", default=2000.0, type=POSITIVE, show_default=True, help="ekf/ukf: process noise, mm/s^2."
)
@click.option(
    "--ukf-alpha",
    default=0.5,
    type=Real(0, 1, min_open=True),
    show_default=True,
    help="ukf: sigma-point spread alpha.",
)
@click.option("--ukf-beta", default=2.0, type=Real(0), show_default=True, help="ukf: beta (2 for Gaussian).")
@click.option("--ukf-kappa", default=0.0, type=Real(-3), show_default=True, help="ukf: kappa.")
@click.option(
    "--estimate-amplitude",
    is_flag=True,
    help="ekf/ukf: field amplitudes A, B as states (the patent's formulation).",
)
@click.option(
    "--huber",
    default=0.0,
    type=Real(0),
    show_default=True,
    help="nls/glsdc: Huber threshold in sigmas for a robust loss (0: off).",
)
@click.option(
    "--noise-mv",
    type=POSITIVE,
    default=None,
    help="Reading noise, mV rms (default: the model's fit residual per channel).",
)
@click.option("--gap-mm", type=POSITIVE, default=None, help="Air gap to evaluate the model at.")
@click.option(
    "--caltable",
    type=click.Path(dir_okay=False),
    default=None,
    help="Calibration table to apply to the estimate.",
)
@click.option(
    "--caltable-outside",
    type=click.Choice(["invalid", "clamp"]),
    default=None,
    help="Policy beyond the table's edges (default: the table's own).",
)
@click.option("--force", is_flag=True, help="Apply a table built for another model or layout.")
@click.option(
    "--batch-rows",
    default=100_000,
    type=click.IntRange(1),
    show_default=True,
    help="Rows per streamed batch (memory ~1.8 kB a row).",
)
@click.option(
    "--min-valid",
    default=0.5,
    type=Real(0, 1),
    show_default=True,
    help="Exit with code 3 (the output still written) when fewer samples than this share are valid.",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary.")
@click.option(
    "-o", "--output", required=True, type=click.Path(dir_okay=False), help="Trajectory Parquet to write."
)
def estimate(
    log,
    model_path,
    solver,
    dof,
    theta_rad,
    start_x_mm,
    start_y_mm,
    alpha,
    accel_std,
    ukf_alpha,
    ukf_beta,
    ukf_kappa,
    estimate_amplitude,
    huber,
    noise_mv,
    gap_mm,
    caltable,
    caltable_outside,
    force,
    batch_rows,
    min_valid,
    quiet,
    output,
):
    """Estimate the trajectory of a log with a solver (absolute, periods counted)."""
    from .atomic import check_outputs
    from .estimate import estimate as run
    from .solvers.base import SolverSettings

    check_outputs({output: ".parquet"})
    settings = SolverSettings(
        dof=int(dof),
        theta_rad=theta_rad,
        start_x_mm=start_x_mm,
        start_y_mm=start_y_mm,
        alpha=alpha,
        accel_std_mm_s2=accel_std,
        ukf_alpha=ukf_alpha,
        ukf_beta=ukf_beta,
        ukf_kappa=ukf_kappa,
        estimate_amplitude=estimate_amplitude,
        huber=huber,
    )
    progress, close = _progress_bar(quiet, f"{solver}")
    try:
        res = run(
            log,
            model_path,
            output,
            solver,
            settings,
            noise_v=None if noise_mv is None else noise_mv * 1e-3,
            gap_mm=gap_mm,
            caltable=caltable,
            caltable_outside=caltable_outside,
            force=force,
            progress=progress,
            batch_rows=batch_rows,
        )
    finally:
        if close:
            close()
    if not quiet:
        _say(res.summary())
    warning = _reacquire_warning(res, int(dof))
    if warning:
        _say(warning)
    if res.samples and res.valid < min_valid * res.samples:
        raise GateFailed(
            f"{output}: only {res.valid} of {res.samples} samples valid "
            f"({100 * res.valid / res.samples:.1f} %), below --min-valid {min_valid:g}; "
            "the output is written, but check the model, --dof and the layout"
        )


def _reacquire_warning(res, dof):
    """A line on a run that re-acquired more than a few per cent of its samples, or None."""
    n = res.events.get("reacquired", 0) + res.events.get("lost_lock", 0)  # both solve globally
    if not res.samples or n <= REACQUIRE_WARN * res.samples:
        return None
    causes = [
        "the model does not fit this run (another field, gap or fit run: compare `fit`'s residual)",
        "the layout's sensor positions or axes are not the head's",
        "the air gap differs from the model's (--gap-mm)",
    ]
    if dof == 2:
        causes.insert(0, "the stage rotates but --dof 2 holds theta (try --dof 3)")
    else:
        causes.append("the stage moves faster than the solver's motion model allows")
    return (
        f"warning: {n} of {res.samples} samples ({100 * n / res.samples:.0f} %) were re-acquired "
        "(solved again globally, or without lock: slow and less accurate); likely causes: "
        + "; ".join(causes)
    )


@main.command()
@click.argument("traj", type=click.Path(dir_okay=False))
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
@click.option(
    "--model",
    "model_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Model JSON whose symmetry lattice wrapped x_mm, y_mm repeat on (a crossed matrix: "
    "every (p/2, p/2)); default the file's own, else every pitch.",
)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Parquet to write.")
def unwrap(traj, pitch_mm, zero_x_mm, zero_y_mm, ambiguous_rad, model_path, output):
    """Count whole pitches crossed in a trajectory of within-pitch phases or positions."""
    from .atomic import check_outputs
    from .unwrap import unwrap as run

    check_outputs({output: ".parquet"})
    lattice = None
    if model_path is not None:
        from .field.model import load_model

        lattice = load_model(model_path).lattice().basis_mm
    res = run(
        traj,
        output,
        pitch_mm=pitch_mm,
        zero_x_mm=zero_x_mm,
        zero_y_mm=zero_y_mm,
        ambiguous_rad=ambiguous_rad,
        lattice_mm=lattice,
    )
    _say(res.summary())
