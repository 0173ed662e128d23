"""The Kalman filters' measurement update: gates on the innovation, the gain, the posterior.

Shared by both filters (the EKF's moments from :mod:`.ekf`, the UKF's from :mod:`.ukf`)
for every update but the nominal one (:mod:`.kf_nominal`); a global fix enters as a
measurement of the pose (:func:`pose_measurement`).  The steps take the loop's work set
``w`` (:class:`~magpipe.solvers.kf_work.KfWork`) whole and are inlined into it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import common as C
from .ekf import measure
from .kf_nominal import deleted_z2, forward_rows, sym_downdate, ukf_residual_ss, whiten
from .kf_state import MODE_UKF
from .linalg import chol_psd, chol_solve, mul_into, repair_cov

__all__ = ["apply_gain", "innovation", "linear_posterior_ss", "pose_measurement", "posterior"]


@njit(cache=True, inline="always")
def innovation(v, n_use, n_min, gate, ogate, w):
    """Factor S and whiten the innovation; drop channels (worst first) while it fails the gates.

    The gates: NIS over ``gate`` times the channels, or a channel's innovation over
    ``ogate`` times its deviation, against the prediction (S_cc) or against the prediction
    with the other channels (the leave-one-out innovation, :func:`kf_nominal.deleted_z2`:
    a spike the prior's spread admits stands out there, and it names the channel to
    drop); channels are dropped down to ``n_min`` at most.  Returns (channels used, NIS,
    largest normalized innovation left); ``idx[:nu]`` lists the channels, ``lsu`` holds
    L = chol S and ``dinv`` its reciprocal diagonal, ``white`` L^-1 nu (all in ``w``,
    against ``w.yhat``, ``w.syy``; ``su`` and ``zbuf`` are overwritten).
    """
    inv_var = w.inv_var
    use = w.use
    yhat = w.yhat
    syy = w.syy
    idx = w.idx
    su = w.su
    lsu = w.lsu
    dinv = w.dinv
    white = w.white
    while True:
        nu = 0
        z2prior = 0.0
        for c in range(v.shape[0]):
            if use[c]:
                idx[nu] = c
                nu += 1
                q = v[c] - yhat[c]
                z2prior = max(z2prior, q * q / (syy[c, c] + 1.0 / inv_var[c]))
        for a in range(nu):
            ca = idx[a]
            for b in range(nu):
                su[a, b] = syy[ca, idx[b]]
            su[a, a] += 1.0 / inv_var[ca]
        chol_psd(su, nu, lsu)
        for a in range(nu):
            dinv[a] = 1.0 / lsu[a, a]
        nis = whiten(v, yhat, idx, nu, lsu, dinv, white)
        # a channel's squared normalized innovation, either kind, is at most the NIS: the
        # leave-one-out test (and the channel to drop) is needed only where a gate may fail
        z2 = 0.0
        worst = 0
        if nis > ogate * ogate or nis > gate * nu:
            z2, worst = deleted_z2(white, nu, lsu, dinv, w.zbuf, su)
        zmax = np.sqrt(max(z2, z2prior))
        if (nis <= gate * nu and zmax <= ogate) or n_use <= n_min:
            return nu, nis, zmax
        use[idx[worst]] = False
        n_use -= 1


@njit(cache=True, inline="always")
def posterior(x, dof, na, st, m, mx, my, v, w):
    """The model at state x against the used readings: (chi-square, max |r|/sigma, sum r^2)."""
    hs = w.hs
    inv_var = w.inv_var
    use = w.use
    measure(x, dof, na, st[C.S_THETA_FIXED], m, mx, my, hs, w.hms, w)
    chi2 = 0.0
    zmax = 0.0
    ss = 0.0
    for c in range(v.shape[0]):
        if use[c]:
            r = v[c] - hs[c]
            ss += r * r
            chi2 += r * r * inv_var[c]
            zmax = max(zmax, abs(r) * np.sqrt(inv_var[c]))
    return chi2, zmax, ss


@njit(cache=True, inline="always")
def linear_posterior_ss(mode, v, nm, nu, w):
    """Sum of squared posterior residuals of a local update, linearized about the prediction.

    EKF: r = v - h(x-) - H dx with its Jacobian.  UKF (no Jacobian at the centre): the linear
    Gaussian identity r = R S^-1 nu (:func:`kf_nominal.ukf_residual_ss`).  ``w.zbuf`` (C,)
    is overwritten.
    """
    idx = w.idx
    if mode == MODE_UKF:
        return ukf_residual_ss(w.white, nu, idx, w.lsu, w.dinv, w.var, w.zbuf)
    h0 = w.h0
    hmat = w.hmat
    dx = w.dx
    ss = 0.0
    for a in range(nu):
        ca = idx[a]
        r_ = v[ca] - h0[ca]
        for q in range(nm):
            r_ -= hmat[ca, q] * dx[q]
        ss += r_ * r_
    return ss


@njit(cache=True, inline="always")
def apply_gain(mode, x, p, nx, nm, nu, w):
    """x += K nu and the covariance update, K = Pxy S^-1 (Joseph form for the EKF).

    With L = chol S and W = L^-1 Pxy^T (rows of ``kg`` hold W^T): K nu = W^T L^-1 nu and
    K S K^T = W^T W, so the UKF needs forward substitutions only.  The innovation's factor
    and channels come from :func:`innovation` (in ``w``); ``w.dx`` gets the step.
    """
    idx = w.idx
    hmat = w.hmat
    inv_var = w.inv_var
    lsu = w.lsu
    dinv = w.dinv
    kg = w.kg
    amat = w.amat
    tmat = w.tmat
    dx = w.dx
    forward_rows(w.pxy, nx, nu, idx, lsu, dinv, w.white, kg, dx)
    if mode == MODE_UKF:
        sym_downdate(p, nx, kg, 0, kg, 0, nu)  # P - W^T W
    else:  # (I - K H) P (I - K H)^T + K R K^T, K^T = L^-T W
        for r in range(nx):
            for a in range(nu - 1, -1, -1):
                q = kg[r, a]
                for k in range(a + 1, nu):
                    q -= lsu[k, a] * kg[r, k]
                kg[r, a] = q * dinv[a]
        for r in range(nx):
            for c in range(nx):
                s = 1.0 if r == c else 0.0
                if c < nm:
                    for a in range(nu):
                        s -= kg[r, a] * hmat[idx[a], c]
                amat[r, c] = s
        mul_into(amat, p, tmat, nx, nx, nx, False)
        for r in range(nx):
            for c in range(r + 1):
                s = 0.0
                for q in range(nx):
                    s += tmat[r, q] * amat[c, q]
                for a in range(nu):
                    s += kg[r, a] * kg[c, a] / inv_var[idx[a]]
                p[r, c] = s
                p[c, r] = s
        repair_cov(p, nx, w.lp)
    for r in range(nx):
        x[r] += dx[r]


@njit(cache=True, inline="always")
def pose_measurement(x, p, nx, dof, w):
    """Linear update with a global fix (``w.pose``, ``w.cov``) as a measurement of the pose
    (H = [I 0])."""
    pose = w.pose
    cov = w.cov
    zs = w.zs
    lz = w.lz
    zb = w.zb
    brow = w.brow
    kg = w.kg
    tmat = w.tmat
    for a in range(dof):
        zb[a] = pose[a] - x[a]
        for b in range(dof):
            zs[a, b] = p[a, b] + cov[a, b]
    chol_psd(zs, dof, lz)
    for r in range(nx):
        for a in range(dof):
            brow[a] = p[r, a]
        chol_solve(lz, dof, brow, kg[r])
    mul_into(kg, p, tmat, nx, nx, dof, False)
    for r in range(nx):
        s = 0.0
        for a in range(dof):
            s += kg[r, a] * zb[a]
        x[r] += s
        for c in range(nx):
            p[r, c] -= tmat[r, c]
