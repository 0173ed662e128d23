"""The one solver interface: settings in, a trajectory batch and a carried state out.

A solver is stateless: its numba kernel takes a batch of readings and the state
carried from the previous batch (``carry``, a flat float64 array) and returns the
new state, so logs of any length stream through in batches.  Every solver fills
the same output columns (see :mod:`magpipe.solvers.common`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, fields

import numpy as np

from ..errors import InputError
from . import common as C

__all__ = ["SolverSettings", "Solver", "REGISTRY", "get_solver", "SOLVERS"]


@dataclass(frozen=True)
class SolverSettings:
    """Settings shared by all solvers; each uses those that concern it.

    Attributes
    ----------
    dof : 2 (x, y; theta held at ``theta_rad``) or 3 (x, y, theta)
    theta_rad : theta held fixed when dof == 2, rad
    start_x_mm, start_y_mm : approximate start: chooses the pitch and, where the readings
        repeat more often than every pitch (a crossed matrix), the twin; it must lie within
        the model's symmetry cell about the true start (``FieldModel.lattice().hint_rule()``)
    max_iter : iteration cap per sample (nls, glsdc)
    tol_mm : convergence: step, or the error a Gauss-Newton step leaves, below this (mm;
        theta scaled by 100 mm); 1 um is ~1/20 of the noise-limited precision of typical sensors
    alpha : GLSDC scale (Kawato-Kim: 0.2)
    tol_j : GLSDC: stop when the cost J falls by less than this (chi-square units)
    residual_gate : a sample whose cost per degree of freedom exceeds this is re-acquired
    max_accel_mm_s2 : motion limit of the step check (nls, glsdc)
    max_speed_mm_s : speed limit of the step check while no velocity is known yet
    theta_range_rad : half-range of theta searched by global acquisition (dof 3)
    acq_grid : grid points per pitch axis of global acquisition
    accel_std_mm_s2 : process noise of the constant-velocity model (ekf, ukf)
    ang_accel_std_rad_s2 : its angular counterpart (default: accel_std / 100 mm)
    ukf_alpha, ukf_beta, ukf_kappa : scaled sigma points (ukf)
    outlier_gate : a channel whose normalized residual/innovation exceeds this is rejected
    huber : Huber threshold (sigma units) of the robust loss of nls/glsdc; 0 = plain least squares
    min_channels : fewest usable channels to fix a pose (default dof + 1)
    estimate_amplitude : ekf/ukf: field amplitudes A, B as states (the patent's formulation)
    amp_std : random-walk std of the amplitude states per sample (relative)
    lost_samples : consecutive failed samples that count as lost lock (ekf, ukf)
    absolute : acquire the first sample over the whole area of the model's field maps, with
        no hint (:mod:`magpipe.absolute`): the magnets' fingerprint tells pitches and twins
        apart; refused where the margin to the runner-up is under ``absolute_margin`` sigma
    absolute_margin : the least margin (sigma) to the runner-up an absolute fix must have
    linear_shortcut : nls/glsdc: where a step is so small that the model is linear over it
        (its error below ``tol_mm``), finish on the linearized model instead of evaluating
        the model again (nls: the same poses; glsdc: the same within ``tol_mm`` except where
        J's fall is at ``tol_j``, when it may stop one iteration apart; False evaluates
        every iterate)
    """

    dof: int = 2
    theta_rad: float = 0.0
    start_x_mm: float | None = None
    start_y_mm: float | None = None
    max_iter: int = 20
    tol_mm: float = 1e-3
    alpha: float = 0.2
    tol_j: float = 1e-2
    residual_gate: float = 10.0
    max_accel_mm_s2: float = 5e4
    max_speed_mm_s: float = 5000.0
    theta_range_rad: float = float(np.deg2rad(20.0))
    acq_grid: int = 16
    accel_std_mm_s2: float = 2000.0
    ang_accel_std_rad_s2: float | None = None
    ukf_alpha: float = 0.5
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0
    outlier_gate: float = 8.0
    huber: float = 0.0
    min_channels: int | None = None
    estimate_amplitude: bool = False
    amp_std: float = 1e-4
    lost_samples: int = 5
    linear_shortcut: bool = True
    absolute: bool = False
    absolute_margin: float = 4.0

    def __post_init__(self):
        if self.dof not in (2, 3):
            raise InputError(f"dof must be 2 or 3; got {self.dof}")
        if not 0 < self.alpha <= 1:
            raise InputError(f"alpha must be in (0, 1]; got {self.alpha}")
        if self.max_iter < 1:
            raise InputError(f"max_iter must be at least 1; got {self.max_iter}")
        if self.absolute and (self.start_x_mm is not None or self.start_y_mm is not None):
            raise InputError("absolute acquisition searches the whole mapped area: it takes no start hint")

    def as_array(self, layout, lattice_mm=None):
        """The settings as the kernels' float64 array (indices ``common.S_*``).

        ``lattice_mm``: the readings' symmetry lattice ((ax, ay), (bx, by)) mm, a reduced
        basis (:class:`magpipe.field.symmetry.Symmetry`); default every pitch in x and y.
        """
        s = np.zeros(C.N_SETTINGS)
        p = layout.pitch_mm
        (s[C.S_LAT_AX], s[C.S_LAT_AY]), (s[C.S_LAT_BX], s[C.S_LAT_BY]) = lattice_mm or ((p, 0.0), (0.0, p))
        s[C.S_DOF] = self.dof
        s[C.S_THETA_FIXED] = self.theta_rad
        s[C.S_MAX_ITER] = self.max_iter
        s[C.S_TOL_MM] = self.tol_mm
        s[C.S_ALPHA] = self.alpha
        s[C.S_TOL_J] = self.tol_j
        s[C.S_RES_GATE] = self.residual_gate
        s[C.S_MAX_STEP_MM] = self.max_accel_mm_s2
        s[C.S_MAX_SPEED] = self.max_speed_mm_s
        s[C.S_START_X] = layout.zero_x_mm if self.start_x_mm is None else self.start_x_mm
        s[C.S_START_Y] = layout.zero_y_mm if self.start_y_mm is None else self.start_y_mm
        s[C.S_THETA_RANGE] = self.theta_range_rad
        s[C.S_ACQ_GRID] = self.acq_grid
        s[C.S_ACCEL_STD] = self.accel_std_mm_s2
        s[C.S_ANG_ACCEL_STD] = (
            self.accel_std_mm_s2 / 100.0 if self.ang_accel_std_rad_s2 is None else self.ang_accel_std_rad_s2
        )
        s[C.S_UKF_ALPHA] = self.ukf_alpha
        s[C.S_UKF_BETA] = self.ukf_beta
        s[C.S_UKF_KAPPA] = self.ukf_kappa
        s[C.S_OUTLIER_GATE] = self.outlier_gate
        s[C.S_HUBER] = self.huber
        s[C.S_MIN_CHANNELS] = self.dof + 1 if self.min_channels is None else self.min_channels
        s[C.S_EST_AMP] = float(self.estimate_amplitude)
        s[C.S_AMP_STD] = self.amp_std
        s[C.S_PITCH] = layout.pitch_mm
        s[C.S_LOST_SAMPLES] = self.lost_samples
        s[C.S_SHORTCUT] = float(self.linear_shortcut)
        return s

    def to_dict(self):
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Solver:
    """Base of every solver: a name, a carried-state size and a batch kernel.

    Subclasses set ``name``, ``carry_size`` and implement :meth:`run_batch`, which
    must fill ``out`` (N, common.N_OUT) and may add to ``rejected`` (C,) and
    ``events`` (common.N_EVENTS,).  ``carry`` starts as zeros (no lock yet).
    """

    name = "base"
    carry_size = 0
    description = ""

    def init_carry(self, model, settings):
        return np.zeros(self.carry_size)

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        raise NotImplementedError

    def shift_carry(self, carry, dx_mm, dy_mm):
        """Move a carried state by a lattice vector (dx, dy) mm in place, where the solver's
        samples may be solved in pieces (:mod:`magpipe.parallel`)."""
        raise NotImplementedError(f"the {self.name} solver is not solved in pieces")

    def check(self, model, settings):
        """Raise InputError where the solver cannot serve this model and settings."""
        if settings.estimate_amplitude:
            raise InputError(
                f"--estimate-amplitude is a state of the Kalman filters; "
                f"the {self.name} solver does not take it"
            )


REGISTRY = {
    "nls": "magpipe.solvers.nls:NLS",
    "glsdc": "magpipe.solvers.glsdc:GLSDC",
    "ekf": "magpipe.solvers.kalman:EKF",
    "ukf": "magpipe.solvers.kalman:UKF",
}
SOLVERS = tuple(REGISTRY)


def get_solver(name):
    """Return an instance of the solver registered as ``name``."""
    if name not in REGISTRY:
        raise InputError(f"solver must be one of {', '.join(REGISTRY)}; got {name!r}")
    mod, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(mod), cls)()
