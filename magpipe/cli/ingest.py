"""The ``ingest`` command: a thin layer over :func:`magpipe.ingest.ingest`."""

from __future__ import annotations

import click

from .command import command
from .options import POSITIVE, Real, output_option, say


def _mapping(pairs):
    out = {}
    for p in pairs:
        if "=" not in p:
            raise click.BadParameter(f"expected CHANNEL=COLUMN; got {p!r}", param_hint="--map")
        k, v = p.split("=", 1)
        out[k.strip()] = v.strip()
    return out


@command()
@click.argument("raw")
@click.option("--layout", "layout", required=True, help="Layout JSON or built-in name (kawato3, linear4).")
@output_option("Log Parquet to write.")
@click.option(
    "--map",
    "maps",
    multiple=True,
    metavar="CHANNEL=COLUMN",
    help="Read a channel (or x_mm, y_mm, theta_rad) from another column; MCAP: from TOPIC:FIELD, "
    "e.g. A_x=/hall:data[0], x_mm=/reference:pose.position.x; repeatable.",
)
@click.option(
    "--time-col",
    "time_cols",
    multiple=True,
    metavar="[TOPIC:]FIELD",
    help="Time column (default t_s, t, time or timestamp); MCAP: a field or a stamp such as "
    "header.stamp (sec + nanosec), else the log time; repeatable, one per topic.",
)
@click.option(
    "--topic", default=None, help="MCAP: the readings topic (default: the one named like the channels)."
)
@click.option(
    "--max-ref-gap-ms",
    type=POSITIVE,
    default=None,
    help="MCAP, a reference on its own topic: farther than this from the reference messages either "
    "side, a sample's reference is NaN [default: 2 sample intervals of the slower topic].",
)
@click.option("--time-unit", default="s", show_default=True, help="Unit of the time column: s, ms, us or ns.")
@click.option(
    "--scale",
    default=1.0,
    show_default=True,
    type=Real(nonzero=True),
    help="Multiply readings by this to get volts (0.001 for mV).",
)
def ingest(raw, layout, output, maps, time_cols, topic, max_ref_gap_ms, time_unit, scale):
    """Convert a raw CSV, Parquet or MCAP Hall log (or - for stdin) into a magpipe log."""
    from ..atomic import check_outputs
    from ..ingest import ingest as run

    check_outputs({output: ".parquet"})
    res = run(
        raw,
        layout,
        output,
        mapping=_mapping(maps),
        time_col=list(time_cols) or None,
        time_unit=time_unit,
        scale=scale,
        topic=topic,
        max_ref_gap_ms=max_ref_gap_ms,
    )
    say(res.summary())
