"""The Kalman solvers: ekf and ukf, one loop (:mod:`.kf_track`) with each filter's maths
(:mod:`.ekf`, :mod:`.ukf`), and the checks and model parts they need."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from . import common as C
from .base import Solver
from .kf_state import CARRY_SIZE, K_X, MODE_EKF, MODE_UKF
from .kf_track import kf_track
from .kf_work import kf_work

__all__ = ["EKF", "UKF", "amplitude_arrays", "check_kalman", "kalman_batch"]


def amplitude_arrays(arrays):
    """Return the model split into its X and Y parts (two ModelArrays, offsets zero).

    The X part holds the terms with m > 0 (pure X terms and the products of X and Y),
    the Y part the terms with m == 0 (pure Y terms), so that the readings are
    ``offset + hX + hY``; the patent's amplitudes A, B scale ``hX``, ``hY``.
    """
    terms = arrays.terms
    if terms[0, 0] < 0:  # dense product form: coef[..., a * Lp + b], x function a
        nl = int(terms[0, 1])
        in_x = np.repeat((terms[1 : nl + 1, 0] > 0).astype(np.float64), int(terms[0, 2]))
    else:
        in_x = (terms[:, 0] > 0).astype(np.float64)
    zero = np.zeros_like(arrays.offset)
    mx = arrays._replace(coef=np.ascontiguousarray(arrays.coef * in_x), offset=zero)
    my = arrays._replace(coef=np.ascontiguousarray(arrays.coef * (1.0 - in_x)), offset=zero)
    return mx, my


def check_kalman(name, model, settings):
    """Raise InputError where a Kalman solver cannot serve this model and settings.

    ``estimate_amplitude`` scales the model's X and Y parts; a residual map belongs to
    neither, so it is refused with one.
    """
    if settings.estimate_amplitude and model.residual_map is not None:
        raise InputError(
            f"--estimate-amplitude scales the Fourier model's X and Y parts; "
            f"the model has a residual map, which the {name} solver cannot "
            f"scale (use a model without one)"
        )
    if not settings.ukf_alpha > 0:
        raise InputError(f"ukf_alpha must be positive; got {settings.ukf_alpha}")
    if settings.estimate_amplitude and not settings.amp_std >= 0:
        raise InputError(f"amp_std must be non-negative; got {settings.amp_std}")


def kalman_batch(mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
    """Run :func:`.kf_track.kf_track` on one batch; returns the carry (updated in place)."""
    if settings_arr[C.S_EST_AMP] > 0:
        mx, my = amplitude_arrays(arrays)
    else:
        mx = my = arrays
    work = kf_work(arrays, readings_v.shape[1], int(settings_arr[C.S_DOF]))
    kf_track(mode, t_s, readings_v, inv_var, arrays, mx, my, settings_arr, carry, out, rejected, events, work)
    return carry


class _Kalman(Solver):
    mode = MODE_EKF
    carry_size = CARRY_SIZE

    def check(self, model, settings):
        """Accept estimate_amplitude (a state of this filter); see :func:`check_kalman`."""
        check_kalman(self.name, model, settings)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return kalman_batch(
            self.mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events
        )

    def shift_carry(self, carry, dx_mm, dy_mm):
        """Move the state's position by (dx, dy) mm (its velocity and covariance stay)."""
        carry[K_X] += dx_mm
        carry[K_X + 1] += dy_mm


class EKF(_Kalman):
    """The extended Kalman filter (:mod:`magpipe.solvers.ekf`)."""

    name = "ekf"
    description = "extended Kalman filter, constant velocity, information-form update"
    mode = MODE_EKF


class UKF(_Kalman):
    """The unscented Kalman filter (:mod:`magpipe.solvers.ukf`)."""

    name = "ukf"
    description = "unscented Kalman filter, scaled sigma points, constant velocity"
    mode = MODE_UKF
