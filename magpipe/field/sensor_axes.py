"""A channel's sensing axis and gain as a vector, and the vertical field a tilted axis sees.

A channel reads its sensor's field along its own axis ``u`` (a unit vector in the platen's
frame) times its gain ``g``, plus its offset::

    h_c = off_c + g_c u_c . (R(theta)^T F(P_s))

``u`` of an in-plane axis at in-plane error ``delta`` and tilt ``tau`` (as the simulator draws
them): ``(cos tau cos phi, cos tau sin phi, sin tau)`` with ``phi = delta`` (x axis) or
``pi/2 + delta`` (y axis); of a z axis ``(sin tau cos delta, sin tau sin delta, cos tau)``.
:func:`channel_vectors` gives ``g u`` per channel, the kernels' ``gain`` matrix (C, 3).

A tilted in-plane axis reads a share ``sin tau`` of the vertical field, which a two-axis
sensor's model does not fit.  Above the magnets the field is a potential field decaying
upwards, so each Fourier term's vertical component follows from its in-plane ones:
:func:`laplace_z` (``B = -grad phi``, ``phi ~ exp(-kappa z)``, ``Bz = kappa phi``, ``kappa`` the
term's wavenumber).
"""

from __future__ import annotations

import numpy as np

from ..layout import AXES

__all__ = ["channel_vectors", "axis_vector", "laplace_z"]


def axis_vector(axis, delta_rad, tau_rad):
    """Unit sensing vector (3,) in the platen frame of a nominal ``x``/``y``/``z`` axis with
    in-plane error ``delta_rad`` and tilt ``tau_rad``."""
    if axis == "z":
        return np.array(
            [np.sin(tau_rad) * np.cos(delta_rad), np.sin(tau_rad) * np.sin(delta_rad), np.cos(tau_rad)]
        )
    phi = (0.0 if axis == "x" else np.pi / 2) + delta_rad
    return np.array([np.cos(tau_rad) * np.cos(phi), np.cos(tau_rad) * np.sin(phi), np.sin(tau_rad)])


def channel_vectors(layout, gain=None, axis_rad=None):
    """The kernels' channel matrix (C, 3): gain times sensing vector per channel.

    Parameters
    ----------
    layout : Layout
    gain : (C,) relative gains or None (all 1)
    axis_rad : (C, 2) in-plane error and tilt per channel, rad, or None (nominal axes)
    """
    n_c = len(layout.channels)
    g = np.ones(n_c) if gain is None else np.asarray(gain, float)
    out = np.zeros((n_c, 3))
    for c, ai in enumerate(layout.channel_axis):
        if axis_rad is None:
            out[c, ai] = g[c]
        else:
            out[c] = g[c] * axis_vector(AXES[ai], float(axis_rad[c, 0]), float(axis_rad[c, 1]))
    return out


def laplace_z(terms, coef_x, coef_y, k):
    """Vertical-field coefficients (T,) of the potential field whose in-plane components
    have the coefficients ``coef_x``, ``coef_y`` (T,) over ``terms`` (T, 4) ``(m, sx, n, sy)``.

    Each term's potential is fitted to both in-plane components by least squares (they are
    fitted freely, so they need not agree exactly); ``k`` = 2 pi / pitch, rad/mm.
    """
    index = {tuple(t): i for i, t in enumerate(np.asarray(terms).tolist())}
    out = np.zeros(len(index))
    for (m, sx, n, sy), i in index.items():
        # the potential on this term: d/dx of its partner in x, d/dy of its partner in y
        num, den = 0.0, 0.0
        if m:
            j = index.get((m, 1 - sx, n, sy))  # Bx = -d(phi)/dx lives on the x partner
            if j is not None:
                # cos -> Bx = a m k sin; sin -> Bx = -a m k cos
                sign = 1.0 if sx == 0 else -1.0
                num += m * k * sign * coef_x[j]
                den += (m * k) ** 2
        if n:
            j = index.get((m, sx, n, 1 - sy))
            if j is not None:
                sign = 1.0 if sy == 0 else -1.0
                num += n * k * sign * coef_y[j]
                den += (n * k) ** 2
        if den > 0:
            out[i] = k * np.hypot(m, n) * num / den
    return out
