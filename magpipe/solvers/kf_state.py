"""The Kalman filters' state: its layout, the carry between batches and the process model.

Both filters (:mod:`magpipe.solvers.ekf`, :mod:`magpipe.solvers.ukf`) track the state::

    [pose (dof), amplitude gains gA gB (na = 2 with estimate_amplitude, else 0), velocity (dof)]

with pose ``x, y`` (mm) or ``x, y, theta`` (mm, rad) and a constant-velocity process
model.  The pose is continuous: whole pitches crossed stay in the state (no folding),
and because the velocity predicts across a jump the count survives a phase step near
pi per sample.

Process noise is white acceleration in continuous time (std ``q``) integrated over
the sample interval ``dt`` per axis: ``Q = q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]``;
the amplitude gains are random walks of std ``S_AMP_STD`` per sample.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import common as C

__all__ = [
    "CARRY_SIZE",
    "MODE_EKF",
    "MODE_UKF",
    "NM_MAX",
    "NX_MAX",
    "cv_predict",
    "maneuver",
    "pose_var",
    "reset_pose",
    "start_state",
    "write_state",
]

MODE_EKF = 0
MODE_UKF = 1

NX_MAX = 8  # dof 3 with amplitudes: 3 pose + 2 gains + 3 velocity
NM_MAX = 5  # states the readings depend on: pose and gains

# carry layout
K_LOCK = 0  # 1 when the filter holds a state
K_T = 1  # time of the state, s
K_BAD = 2  # consecutive samples whose innovation failed the NIS gate (or since a failed fix)
K_LOST = 3  # 1 while the lock is lost (counted once in E_LOST)
K_X = 4  # state (NX_MAX)
K_P = K_X + NX_MAX  # covariance, NX_MAX x NX_MAX row-major
K_UNC = K_P + NX_MAX * NX_MAX  # 1 after a gap the motion could not bridge (sticky)
CARRY_SIZE = K_UNC + 1

V0_STD = 500.0  # prior std of the velocity at a fix, mm/s
W0_STD = 5.0  # prior std of the angular velocity at a fix, rad/s
AMP0_STD = 0.3  # prior std of the amplitude gains at the start (relative)
LOCAL_FRAC = 1.0 / 20.0  # predicted position std above pitch * this: fix globally, not locally
PERIOD_FRAC = 0.25  # predicted position std above the look-alike distance * this: the period
# count may be off (2 sigma past half the distance to the nearest pose that reads alike)
MAX_IEKF = 5  # linearizations of an iterated EKF update
# the UKF's update is done again from the prior, linearized at its posterior, where the
# prior's position variance exceeds the posterior's this many times (:func:`kf_track`)
RELIN_VAR_RATIO = 2.0
THETA_ARM_MM = 100.0  # theta std is compared with positions at this arm (common's convention)


@njit(cache=True)
def cv_predict(x, p, dof, na, nx, dt, q_lin, q_ang, amp_var):
    """Propagate state and covariance by dt (s) exactly: x <- F x, P <- F P F^T + Q."""
    iv = dof + na
    for q in range(dof):
        x[q] += dt * x[iv + q]
    for q in range(dof):  # F P: row q += dt row (iv + q)
        for c in range(nx):
            p[q, c] += dt * p[iv + q, c]
    for q in range(dof):  # (F P) F^T: column q += dt column (iv + q)
        for r in range(nx):
            p[r, q] += dt * p[r, iv + q]
    dt2 = dt * dt
    for q in range(dof):
        s = q_ang if q == 2 else q_lin
        s2 = s * s
        p[q, q] += s2 * dt2 * dt / 3.0
        p[q, iv + q] += s2 * dt2 / 2.0
        p[iv + q, q] += s2 * dt2 / 2.0
        p[iv + q, iv + q] += s2 * dt
    for a in range(na):
        p[dof + a, dof + a] += amp_var


@njit(cache=True)
def pose_var(p, dof):
    """The largest position variance, mm^2 (theta's at THETA_ARM_MM)."""
    s = max(p[0, 0], p[1, 1], 0.0)
    if dof == 3:
        s = max(s, THETA_ARM_MM * THETA_ARM_MM * p[2, 2])
    return s


@njit(cache=True)
def write_state(o, x, p, dof, na, theta_fixed):
    o[C.O_X] = x[0]
    o[C.O_Y] = x[1]
    o[C.O_TH] = x[2] if dof == 3 else theta_fixed
    o[C.O_SX] = np.sqrt(max(p[0, 0], 0.0))
    o[C.O_SY] = np.sqrt(max(p[1, 1], 0.0))
    o[C.O_STH] = np.sqrt(max(p[2, 2], 0.0)) if dof == 3 else 0.0
    if na == 2:
        o[C.O_AMP_A] = x[dof]
        o[C.O_AMP_B] = x[dof + 1]


@njit(cache=True)
def maneuver(p, dof, iv, dt):
    """Add a velocity jump of the fix's prior std within the last interval (a maneuver)."""
    for q in range(dof):
        sv = (W0_STD if q == 2 else V0_STD) ** 2
        p[q, q] += sv * dt * dt
        p[q, iv + q] += sv * dt
        p[iv + q, q] += sv * dt
        p[iv + q, iv + q] += sv


@njit(cache=True)
def start_state(x, p, dof, na, pose, cov):
    """The state at the first fix: its pose and covariance, velocity 0, gains 1."""
    iv = dof + na
    for a in range(NX_MAX):
        x[a] = 0.0
        for b in range(NX_MAX):
            p[a, b] = 0.0
    for q in range(dof):
        x[q] = pose[q]
        for r in range(dof):
            p[q, r] = cov[q, r]
        p[iv + q, iv + q] = (W0_STD if q == 2 else V0_STD) ** 2
    for a in range(na):
        x[dof + a] = 1.0
        p[dof + a, dof + a] = AMP0_STD**2


@njit(cache=True)
def reset_pose(x, p, nx, dof, na, pose, cov):
    """Lost lock: the fix replaces the pose; the velocity becomes as uncertain as at a fix."""
    iv = dof + na
    for q in range(dof):
        x[q] = pose[q]
        for r in range(nx):
            p[q, r] = 0.0
            p[r, q] = 0.0
    for q in range(dof):
        for r in range(dof):
            p[q, r] = cov[q, r]
        p[iv + q, iv + q] += (W0_STD if q == 2 else V0_STD) ** 2
