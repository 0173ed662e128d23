"""The solver options, made from :class:`magpipe.solvers.base.SolverSettings`.

Each option sets one field of the settings; its default is the field's own, read
from the dataclass when the command first needs its options (the solvers import
numba, which ``magpipe --help`` must not).  The command gets one ``settings``.
"""

from __future__ import annotations

import dataclasses
import functools

import click

from .command import LazyOptions
from .options import FINITE, POSITIVE, Real

# SolverSettings field -> (option, click type, help); a type of None is a flag
_OPTIONS = {
    "dof": ("--dof", click.Choice([2, 3]), "2: x, y with theta held; 3: x, y, theta."),
    "theta_rad": ("--theta-rad", Real(-7, 7), "Theta held when --dof 2, rad."),
    "start_x_mm": ("--start-x-mm", FINITE, "Approximate start x (chooses the pitch)."),
    "start_y_mm": ("--start-y-mm", FINITE, "Approximate start y (chooses the pitch)."),
    "alpha": ("--alpha", Real(0, 1, min_open=True), "glsdc: scale of each correction."),
    "accel_std_mm_s2": ("--accel-std", POSITIVE, "ekf/ukf: process noise, mm/s^2."),
    "ukf_alpha": ("--ukf-alpha", Real(0, 1, min_open=True), "ukf: sigma-point spread alpha."),
    "ukf_beta": ("--ukf-beta", Real(0), "ukf: beta (2 for Gaussian)."),
    "ukf_kappa": ("--ukf-kappa", Real(-3), "ukf: kappa."),
    "estimate_amplitude": (
        "--estimate-amplitude",
        None,
        "ekf/ukf: field amplitudes A, B as states (the patent's formulation).",
    ),
    "absolute": (
        "--absolute",
        None,
        "Acquire the first sample over the whole area of the model's field maps, with no hint "
        "(the magnets' fingerprint tells pitches and twins apart).",
    ),
    "absolute_margin": (
        "--absolute-margin",
        POSITIVE,
        "--absolute: refuse where the runner-up fits within this many sigma.",
    ),
    "huber": ("--huber", Real(0), "nls/glsdc: Huber threshold in sigmas for a robust loss (0: off)."),
}


def _build():
    from ..solvers.base import SolverSettings

    defaults = {f.name: f.default for f in dataclasses.fields(SolverSettings)}
    out = []
    for name, (opt, kind, help) in _OPTIONS.items():
        default = defaults[name]
        if kind is None:
            out.append(click.Option([opt, name], is_flag=True, default=default, help=help))
        else:
            out.append(
                click.Option(
                    [opt, name], type=kind, default=default, show_default=default is not None, help=help
                )
            )
    return out


def solver_options(f):
    """Add the solver options here; the command receives them as ``settings``, a SolverSettings."""

    @functools.wraps(f)
    def command(*args, **kwargs):
        from ..errors import InputError
        from ..solvers.base import SolverSettings

        try:
            settings = SolverSettings(**{name: kwargs.pop(name) for name in _OPTIONS})
        except InputError as exc:  # options that do not go together (--absolute with a hint)
            raise click.UsageError(str(exc)) from None
        return f(*args, settings=settings, **kwargs)

    command.__click_params__ = [*getattr(f, "__click_params__", []), LazyOptions(_build)]
    return command
