"""The ``batch`` command: a thin layer over :func:`magpipe.batch.batch`."""

from __future__ import annotations

import click

from .command import command
from .options import FILE, FOLDER, gate_options, say


def _progress(rec, done, total, failed):
    width = len(str(total))
    if rec["status"] == "ok":
        what = f"ok in {rec.get('wall_s') or 0:.1f} s"
    else:
        what = f"FAILED: {rec['error']}"
    say(
        f"[{done:>{width}}/{total}] {rec['label']}: {what}" + (f" ({failed} failed so far)" if failed else "")
    )


@command()
@click.argument("manifest", type=FILE)
@click.option(
    "-o",
    "--output",
    "outdir",
    required=True,
    type=FOLDER,
    help="OUTDIR: a folder per run (OUTDIR/<label>/) and summary.parquet, summary.json.",
)
@click.option(
    "--workers",
    type=click.IntRange(1, 4096),
    default=None,
    help="Workers of a local dask cluster, one process and one thread each (default: the cores).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Use a running dask scheduler instead, e.g. tcp://scheduler-host:8786.",
)
@click.option("--force", is_flag=True, help="Redo the runs whose outputs are up to date.")
@gate_options(" of any run")
def batch(manifest, outdir, **options):
    """Run a manifest's estimates and reports on dask.distributed, one summary for all.

    MANIFEST is a CSV with columns label, log, model and optionally solver, dof,
    reference, caltable, start_x_mm, start_y_mm (paths relative to the manifest).
    Runs whose inputs and options are unchanged since their outputs were written are
    skipped. Exit 1 when a run failed, 3 when the gate failed.
    """
    from ..batch import batch as run
    from ..errors import MagpipeError

    try:
        # the options are named as the library's parameters
        res = run(manifest, outdir, progress=_progress, note=say, **options)
    except MagpipeError as exc:
        if getattr(exc, "result", None) is not None:
            _finish(exc.result)
        raise
    _finish(res)


def _finish(res):
    click.echo(res.table())
    say(f"summary: {res.outputs['summary']}, {res.outputs['json']}")
