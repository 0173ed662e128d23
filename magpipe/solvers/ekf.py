"""ekf: extended Kalman filter, constant-velocity pose model, the field model as measurement.

Per sample: exact prediction of the linear process (``F P F^T + Q``), then one
update with the model's readings and analytic Jacobian at the prediction, in
information form without amplitude gains (:mod:`magpipe.solvers.kf_nominal`: dof x dof
algebra, equal to ``K = P H^T S^-1``), else with the covariance in Joseph form
``(I - K H) P (I - K H)^T + K R K^T``.  Where that update fails its gates and a
maneuver or outliers are tried instead (Joseph form), the update is iterated
(relinearized at the estimate, Gauss-Newton on the posterior).  Around that the
shared Kalman loop (:mod:`magpipe.solvers.kf_common`): global acquisition at the
start and on lost lock, per-channel outlier gates, prediction through missing
readings, the patent's amplitude states with ``estimate_amplitude``.
"""

from __future__ import annotations

from .base import Solver
from .kf_common import CARRY_SIZE, MODE_EKF, check_kalman, kalman_batch


class EKF(Solver):
    name = "ekf"
    description = "extended Kalman filter, constant velocity, information-form update"
    carry_size = CARRY_SIZE

    def check(self, model, settings):
        """Accept estimate_amplitude (a state of this filter); see :func:`check_kalman`."""
        check_kalman(self.name, model, settings)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return kalman_batch(
            MODE_EKF, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events
        )
