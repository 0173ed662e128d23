"""The trajectory format (``magpipe.trajectory/1``): its columns, and a trajectory in memory.

``estimate`` writes it, ``unwrap``, ``calibrate``, ``apply-cal`` and ``report`` read it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["TRAJ_FORMAT", "TRAJ_COLUMNS", "Trajectory"]

TRAJ_FORMAT = "magpipe.trajectory/1"
TRAJ_COLUMNS = (
    "t_s",
    "x_mm",
    "y_mm",
    "theta_rad",
    "periods_x",
    "periods_y",
    "residual_rms_v",
    "iterations",
    "std_x_mm",
    "std_y_mm",
    "std_theta_rad",
    "valid",
    "flags",
    "nis",
)


@dataclass
class Trajectory:
    """An estimated trajectory in memory: ``columns`` (name -> (N,) array) and ``meta``."""

    columns: dict
    meta: dict = field(default_factory=dict)

    def __getitem__(self, name):
        return self.columns[name]

    def __len__(self):
        return len(self.columns["t_s"])
