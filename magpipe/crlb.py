"""The Cramer-Rao bound: the floor on any unbiased pose estimate from one sample.

For readings ``v = h(pose) + e`` with independent Gaussian noise of std ``sigma_c``,
the Fisher information is ``J^T W J`` (``W = diag(1/sigma^2)``, ``J`` the model's
Jacobian), and the covariance of any unbiased estimator is at least its inverse.
"""

from __future__ import annotations

import numpy as np

__all__ = ["crlb", "crlb_std", "max_at_bound", "rms_bound"]


def crlb(model, x_mm, y_mm, theta_rad=0.0, dof=2, noise_v=None, channels_ok=None):
    """Return the per-sample Cramer-Rao covariance (N, dof, dof) at poses.

    Parameters
    ----------
    model : FieldModel
    x_mm, y_mm, theta_rad : array_like (N,)
    dof : 2 (x, y) or 3 (x, y, theta)
    noise_v : (C,) reading noise, V rms (default: the model's)
    channels_ok : (N, C) bool, channels that hold a reading (default: all)
    """
    _, jac = model.predict(x_mm, y_mm, theta_rad)
    sigma = np.asarray(model.noise_v if noise_v is None else noise_v, float)
    w = np.broadcast_to(1.0 / sigma**2, jac.shape[:2])
    if channels_ok is not None:
        w = np.where(channels_ok, w, 0.0)
    j = jac[:, :, :dof]
    info = np.einsum("nc,nci,ncj->nij", w, j, j)
    cov = np.full_like(info, np.inf)
    ok = np.linalg.cond(info) < 1e12
    cov[ok] = np.linalg.inv(info[ok])
    return cov


def crlb_std(model, x_mm, y_mm, theta_rad=0.0, dof=2, noise_v=None, channels_ok=None):
    """Per-sample bound on the std of x (mm), y (mm) and, for dof 3, theta (rad): (N, dof)."""
    cov = crlb(model, x_mm, y_mm, theta_rad, dof, noise_v, channels_ok)
    return np.sqrt(np.diagonal(cov, axis1=1, axis2=2))


def rms_bound(std):
    """RMS over samples of a per-sample bound (N, k) -> (k,): the floor of an RMSE."""
    std = np.asarray(std, float)
    return np.sqrt(np.nanmean(std**2, axis=0))


def max_at_bound(std, q=0.5, counts=None):
    """The ``q`` quantile of the largest ``|e|`` over samples whose errors are independent
    and Gaussian with the per-sample bound ``std``: the max an estimator at the bound shows.

    ``P(max |e| <= m) = prod_i erf(m / (std_i sqrt 2))``, solved for ``m``.  Any estimator
    that works sample by sample has at least this spread, so a target on the max below it
    asks for more than the sensors' noise allows; a max far above it is a model error.

    Parameters
    ----------
    std : (N,) per-sample Cramer-Rao std; non-finite values are skipped
    q : quantile, 0 < q < 1 (0.5: the median)
    counts : (N,) how many samples each ``std`` stands for (a histogram), default 1

    Returns
    -------
    float, in the units of ``std``; NaN without a finite std
    """
    from scipy.optimize import brentq
    from scipy.special import erfc

    std = np.asarray(std, float)
    n = np.ones_like(std) if counts is None else np.asarray(counts, float)
    ok = np.isfinite(std) & (std > 0) & (n > 0)
    std, n = std[ok], n[ok]
    if std.size == 0:
        return float("nan")
    scale = np.sqrt(2.0) * std

    def gap(m):
        return float(np.sum(n * np.log1p(-erfc(m / scale)))) - np.log(q)

    top = std.max()
    return float(brentq(gap, 1e-3 * top, 40.0 * top, xtol=1e-6 * top))
