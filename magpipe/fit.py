"""fit: the field model of a log with reference positions, per sensor or shared.

:func:`fit_log` fits each sensor's own field (:mod:`magpipe.fit_per_sensor`) or, with
``shared=True``, one field map of the array with each sensor's calibration
(:mod:`magpipe.shared`); :func:`fit` does it for a file and writes the model JSON.
"""

from __future__ import annotations

from .fit_data import MAX_SAMPLES, FitResult
from .fit_per_sensor import HARMONIC_CANDIDATES, fit_per_sensor

__all__ = ["FitResult", "fit", "fit_log", "HARMONIC_CANDIDATES"]


def fit_log(
    source,
    basis="separable",
    harmonics=(1, 5),
    *,
    gap_mm=None,
    path=None,
    max_samples=MAX_SAMPLES,
    shared=False,
):
    """Fit the field model to a log (a :class:`Log` or a log file path).

    Parameters
    ----------
    source : Log or path
    basis : ``separable``, ``full`` or ``auto`` (chosen by held-out residual)
    harmonics : sequence of int, or ``auto`` (chosen by held-out residual)
    gap_mm : float, the air gap the coefficients hold at (default: the layout's)
    max_samples : a longer log is fitted on an evenly strided subsample of this many
        samples (the coefficients are fixed long before; the fit cost grows with N p^2)
    shared : fit one field map of the array with per-channel gain and offset and per-sensor
        misalignment instead (see :func:`magpipe.shared.fit_shared`)

    Returns
    -------
    FitResult
    """
    if shared:
        from .shared import fit_shared

        return fit_shared(source, basis, harmonics, gap_mm=gap_mm, path=path, max_samples=max_samples)
    return fit_per_sensor(source, basis, harmonics, gap_mm=gap_mm, path=path, max_samples=max_samples)


def fit(log_path, output=None, basis="separable", harmonics=(1, 5), *, gap_mm=None, shared=False):
    """Fit a log file and (optionally) write the model JSON; return the FitResult."""
    from .atomic import check_not_input

    check_not_input(output, [log_path])
    result = fit_log(log_path, basis, harmonics, gap_mm=gap_mm, path=str(log_path), shared=shared)
    if output is not None:
        result.model.save(output)
    return result
