"""Vectorized (numpy) evaluation of the Fourier basis: design matrices and world fields.

The numba kernels evaluate the same series one pose at a time for the solvers;
this module serves the batch work (fit, simulate) and is their independent check.
"""

from __future__ import annotations

import numpy as np

__all__ = ["basis_matrix", "sensor_world_xy", "world_field_v"]


def basis_matrix(terms, k, px_mm, py_mm):
    """Return the basis functions (N, T) at world points.

    Parameters
    ----------
    terms : ndarray (T, 4) int, rows (m, sx, n, sy)
    k : float, rad/mm (2 pi / pitch)
    px_mm, py_mm : ndarray (N,)
    """
    hmax = int(terms[:, [0, 2]].max())
    h = np.arange(hmax + 1)
    ax = k * np.outer(px_mm, h)
    ay = k * np.outer(py_mm, h)
    tx = np.stack([np.cos(ax), np.sin(ax)])  # (2, N, H)
    ty = np.stack([np.cos(ay), np.sin(ay)])
    return tx[terms[:, 1], :, terms[:, 0]].T * ty[terms[:, 3], :, terms[:, 2]].T


def sensor_world_xy(poses, sensor_x_mm, sensor_y_mm):
    """World position (N, 2) of a sensor at body-frame (sensor_x_mm, sensor_y_mm) for poses (N, 3)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack(
        [poses[:, 0] + c * sensor_x_mm - s * sensor_y_mm, poses[:, 1] + s * sensor_x_mm + c * sensor_y_mm],
        axis=1,
    )


def world_field_v(model, sensor_index, px_mm, py_mm):
    """World field components (N, 3) in V of one sensor of a FieldModel at world points."""
    phi = basis_matrix(model.terms, 2 * np.pi / model.pitch_mm, px_mm, py_mm)
    return phi @ model.coef[sensor_index].T
