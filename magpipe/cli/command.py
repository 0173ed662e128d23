"""The class of every magpipe subcommand: ``-v`` after the command name, options built late.

A command's options may include :class:`LazyOptions`, a placeholder that becomes the
options a function builds the first time the command parses or shows its help, so that
``magpipe --help`` imports none of the modules those options are made from.
"""

from __future__ import annotations

import functools

import click


def _set_verbose(ctx, param, value):
    if value:
        ctx.meta["magpipe.verbose"] = True


class LazyOptions(click.Option):
    """Stands where the options that ``build()`` returns go, until the command first needs them."""

    def __init__(self, build):
        super().__init__(["--lazy-options-placeholder"], hidden=True, expose_value=False)
        self.build = build


class Command(click.Command):
    """A subcommand that also takes ``-v`` (tracebacks), so it may follow the command name."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._params.append(
            click.Option(
                ["-v", "--verbose"],
                is_flag=True,
                expose_value=False,
                is_eager=True,
                callback=_set_verbose,
                help="Show tracebacks of errors.",
            )
        )

    @property
    def params(self):
        for i, p in enumerate(self._params):
            if isinstance(p, LazyOptions):
                self._params[i : i + 1] = p.build()
        return self._params

    @params.setter
    def params(self, value):
        self._params = value


command = functools.partial(click.command, cls=Command)
