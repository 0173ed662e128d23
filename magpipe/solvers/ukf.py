"""ukf: unscented Kalman filter with scaled sigma points (Van der Merwe), the patent's steps.

State ``[pose, (gains A B,) velocity]`` with the patent's identity dynamics for the
pose phases and gains extended by a constant-velocity model (the patent's state
``[A B X Y]`` is ``dof 2`` with ``estimate_amplitude``).  Steps I-V:

I.   the initial state and covariance come from a global fix of the first sample;
II.  sigma points ``x``, ``x +- sqrt(L + lambda) col_j(chol P)`` with
     ``lambda = alpha^2 (L + kappa) - L`` (alpha, beta, kappa from the settings);
III. the prediction of mean and covariance.  The process model is linear, so the
     sigma-point transform of step III equals ``F x`` and ``F P F^T + Q`` exactly;
     it is computed that way (same result, no model evaluations), and sigma points
     are drawn once per sample, for the update;
IV.  the update: the sigma points through the field model, ``y_hat``, ``P_yy + R``,
     ``P_xy``, ``K = P_xy P_yy^-1``, ``x += K (y - y_hat)``, ``P -= K P_yy K^T``;
V.   all channels of a sample in one pass (R is diagonal; the patent's loop over the
     sensors would redraw sigma points per channel for the same information).

Only the 2 dof + 1 sigma points that move the pose evaluate the field model: those of
the velocity columns read exactly as the centre, those of the gain columns reuse the
centre's X and Y parts (the sums are the full sigma-point sums).  With dof 3 the
square root is the Cholesky factor in the order (theta, x, y), a valid square root
that keeps the heading of the x and y columns' points at the centre's.

Covariances are symmetrized and factorized with a jittered Cholesky that falls
back to the diagonal, so a run never stops at a matrix that is not positive
definite.  The loop around (acquisition, outliers, gaps, lost lock) is shared with
the EKF in :mod:`magpipe.solvers.kf_common`.
"""

from __future__ import annotations

from .base import Solver
from .kf_common import CARRY_SIZE, MODE_UKF, check_kalman, kalman_batch


class UKF(Solver):
    name = "ukf"
    description = "unscented Kalman filter, scaled sigma points, constant velocity"
    carry_size = CARRY_SIZE

    def check(self, model, settings):
        """Accept estimate_amplitude (a state of this filter); see :func:`check_kalman`."""
        check_kalman(self.name, model, settings)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return kalman_batch(
            MODE_UKF, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events
        )
