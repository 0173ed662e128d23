"""The one exception tree of magpipe.

Every error a user can cause derives from :class:`MagpipeError`; the CLI turns
it into ``Error: <message>`` on stderr and exit code 1.  Subclasses also derive
from the matching builtin (``ValueError``, ``OSError``) so ordinary ``except``
clauses keep working.
"""

from __future__ import annotations

__all__ = [
    "MagpipeError",
    "InputError",
    "FormatError",
    "ModelError",
    "SolverError",
    "GateFailed",
    "UsageError",
]


class MagpipeError(Exception):
    """Root of every error magpipe raises on purpose."""

    exit_code = 1


class InputError(MagpipeError, ValueError):
    """A bad input file or value.

    Parameters
    ----------
    message : str
        What was expected and what was received.
    path : str, optional
        The file the problem is in; prefixed to the message.
    row : int, optional
        1-based data row (header excluded) the problem is on.
    column : str, optional
        Column (or field) the problem is in.
    """

    def __init__(self, message, path=None, row=None, column=None):
        self.path = None if path is None else str(path)
        self.row = row
        self.column = column
        self.detail = message
        where = []
        if self.path is not None:
            where.append(self.path)
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column {column}")
        prefix = " ".join(where[:1]) + (" " + ", ".join(where[1:]) if where[1:] else "")
        super().__init__(f"{prefix}: {message}" if where else message)


class FormatError(InputError):
    """A file that is damaged, truncated or not of the expected format."""


class ModelError(InputError):
    """A field model that does not fit the data or layout it is used with."""


class SolverError(MagpipeError, RuntimeError):
    """A run that could not be carried out (not a non-convergence: that is in the result)."""


class GateFailed(MagpipeError):
    """A report's ``--fail-above-um`` gate was exceeded (exit code 3)."""

    exit_code = 3


class UsageError(InputError):
    """A request that cannot be carried out as given, e.g. binary output to a terminal (exit 2)."""

    exit_code = 2
