"""The ``estimate`` command: a thin layer over :func:`magpipe.estimate.estimate`."""

from __future__ import annotations

import sys

import click

from ..errors import GateFailed
from .command import command
from .options import FILE, POSITIVE, Real, file_option, output_option, say
from .solver_options import solver_options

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


@command()
@click.argument("log", type=FILE)
@file_option(
    "--model",
    "model_path",
    required=True,
    help="Model JSON written by `fit` (or `calibrate --kind field`).",
)
@click.option(
    "--solver",
    type=click.Choice(["nls", "glsdc", "ekf", "ukf"]),
    default="nls",
    show_default=True,
    help="nls: per-sample LM; glsdc: Kawato-Kim; ekf/ukf: Kalman filters.",
)
@solver_options
@click.option(
    "--noise-mv",
    type=POSITIVE,
    default=None,
    help="Reading noise, mV rms (default: the model's fit residual per channel).",
)
@click.option("--gap-mm", type=POSITIVE, default=None, help="Air gap to evaluate the model at.")
@file_option("--caltable", default=None, help="Calibration table to apply to the estimate.")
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
    "--jobs",
    default="auto",
    show_default=True,
    callback=lambda ctx, param, value: _jobs(value),
    help="Threads: pieces of each batch solved at once and stitched at the "
    "seams (auto: all cores on logs of 200k rows or more; 1: in order).",
)
@click.option(
    "--min-valid",
    default=0.5,
    type=Real(0, 1),
    show_default=True,
    help="Exit with code 3 (the output still written) when fewer samples than this share are valid.",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or summary.")
@output_option("Trajectory Parquet to write.")
def estimate(
    log,
    model_path,
    solver,
    settings,
    noise_mv,
    gap_mm,
    caltable,
    caltable_outside,
    force,
    batch_rows,
    jobs,
    min_valid,
    quiet,
    output,
):
    """Estimate the trajectory of a log with a solver (absolute, periods counted)."""
    from ..atomic import check_outputs
    from ..estimate import estimate as run

    check_outputs({output: ".parquet"})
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
            jobs=jobs,
        )
    finally:
        if close:
            close()
    if not quiet:
        say(res.summary())
    warning = _reacquire_warning(res, settings.dof)
    if warning:
        say(warning)
    if res.samples and res.valid < min_valid * res.samples:
        raise GateFailed(
            f"{output}: only {res.valid} of {res.samples} samples valid "
            f"({100 * res.valid / res.samples:.1f} %), below --min-valid {min_valid:g}; "
            "the output is written, but check the model, --dof and the layout"
        )


def _jobs(value):
    if value == "auto":
        return value
    try:
        n = int(value)
    except ValueError:
        raise click.BadParameter(f"expected a whole number of threads or auto; got {value!r}") from None
    if n < 1:
        raise click.BadParameter(f"must be at least 1; got {value!r}")
    return n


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
