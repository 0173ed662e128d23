"""The ``magpipe`` group: the top-level options and how errors end a command.

Library errors become ``Error: ...`` with exit code 1 (3 for a failed report gate);
usage errors are click's own (exit 2); other exceptions an ``internal error`` line.
"""

from __future__ import annotations

import os
import sys
import traceback

import click

from .. import __version__
from ..errors import MagpipeError
from .command import Command


def _quiet_broken_pipe():
    """The reader of stdout went away: end quietly, as Unix tools do (exit 141 = 128 + SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # nothing more to flush at exit
    except (OSError, ValueError, AttributeError):
        pass
    raise click.exceptions.Exit(141)


class _Group(click.Group):
    command_class = Command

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
