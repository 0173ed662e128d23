"""The Kalman filters' nominal update: all channels, no outliers, no maneuver, one pass.

Nearly every sample of a run takes this update, so it has its own code, specialized to
the state [pose (dof), velocity (dof)] (no amplitude gains). :func:`magpipe.solvers.
kf_track.kf_track` tries it first and uses its general hypotheses only where it is
rejected. Both functions leave ``x`` and ``p`` alone when they reject the update.

EKF, in information form: the readings depend on the pose alone (H = [Hp 0]), so with
R diagonal the update needs only dof x dof algebra. With ``Info = Hp^T R^-1 Hp``,
``g = Hp^T R^-1 nu`` and ``T = I + Info Ppp`` (eigenvalues >= 1, so always invertible)::

    K nu = P[:, pose] T^-1 g
    P+   = P - P[:, pose] (T^-1 Info) P[pose, :]          (T^-1 Info is symmetric)
    NIS  = nu^T R^-1 nu - g^T Ppp T^-1 g

which equal the covariance form's K = P H^T S^-1, (I - K H) P and nu^T S^-1 nu (the
matrix inversion lemma), at a fraction of the cost of factoring S (C x C).

UKF: S = Syy + R has full rank, so it is factored (Cholesky); the rest as in
:func:`magpipe.solvers.kf_update.apply_gain`, without divisions or square roots where
squared comparisons do.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "deleted_z2",
    "ekf_nominal",
    "forward_rows",
    "whiten",
    "sym_downdate",
    "ukf_nominal",
    "ukf_residual_ss",
]


@njit(cache=True)
def _cov_ok(p, nx):
    """True where the diagonal of p is positive and finite (else kf_track repairs p)."""
    for r in range(nx):
        if not (p[r, r] > 0.0 and np.isfinite(p[r, r])):
            return False
    return True


@njit(cache=True, error_model="numpy")
def ekf_nominal(x, p, dof, nx, v, inv_var, var, avail, gate, ogate, h0, jac, q3):
    """EKF update with all available channels at the model ``h0``, ``jac`` of the prediction.

    Accepted where the NIS is within ``gate`` per channel and every normalized
    innovation, against the prediction and against the prediction with the other
    channels (:func:`_loo_ok`), within ``ogate`` (as kf_track's nominal hypothesis). Returns (accepted,
    NIS, sum of squared posterior residuals linearized about the prediction, channels,
    covariance needs repair); ``q3`` (nx, 6) is scratch.
    """
    n_ch = v.shape[0]
    three = dof == 3
    p00 = p[0, 0]
    p01 = p[0, 1]
    p11 = p[1, 1]
    p02 = p[0, 2] if three else 0.0
    p12 = p[1, 2] if three else 0.0
    p22 = p[2, 2] if three else 0.0
    i00 = i01 = i02 = i11 = i12 = i22 = 0.0
    g0 = g1 = g2 = 0.0
    chi = 0.0
    nu = 0
    og2 = ogate * ogate
    zfail = False
    for c in range(n_ch):
        if avail[c]:
            w = inv_var[c]
            r = v[c] - h0[c]
            a0 = jac[c, 0]
            a1 = jac[c, 1]
            a2 = jac[c, 2] if three else 0.0
            # S_cc = Hp_c Ppp Hp_c^T + R_c: the normalized innovation test, squared
            s = a0 * (a0 * p00 + 2.0 * (a1 * p01 + a2 * p02)) + a1 * (a1 * p11 + 2.0 * a2 * p12)
            s += a2 * a2 * p22 + var[c]
            if r * r > og2 * s:
                zfail = True
            wr = w * r
            chi += wr * r
            g0 += a0 * wr
            g1 += a1 * wr
            g2 += a2 * wr
            w0 = w * a0
            w1 = w * a1
            i00 += w0 * a0
            i01 += w0 * a1
            i02 += w0 * a2
            i11 += w1 * a1
            i12 += w1 * a2
            i22 += w * a2 * a2
            nu += 1
    # T = I + Info Ppp, 3 x 3 (at dof 2 its third row and column are the identity's)
    t00 = 1.0 + i00 * p00 + i01 * p01 + i02 * p02
    t01 = i00 * p01 + i01 * p11 + i02 * p12
    t02 = i00 * p02 + i01 * p12 + i02 * p22
    t10 = i01 * p00 + i11 * p01 + i12 * p02
    t11 = 1.0 + i01 * p01 + i11 * p11 + i12 * p12
    t12 = i01 * p02 + i11 * p12 + i12 * p22
    t20 = i02 * p00 + i12 * p01 + i22 * p02
    t21 = i02 * p01 + i12 * p11 + i22 * p12
    t22 = 1.0 + i02 * p02 + i12 * p12 + i22 * p22
    c00 = t11 * t22 - t12 * t21
    c01 = t02 * t21 - t01 * t22
    c02 = t01 * t12 - t02 * t11
    c10 = t12 * t20 - t10 * t22
    c11 = t00 * t22 - t02 * t20
    c12 = t02 * t10 - t00 * t12
    c20 = t10 * t21 - t11 * t20
    c21 = t01 * t20 - t00 * t21
    c22 = t00 * t11 - t01 * t10
    det = t00 * c00 + t01 * c10 + t02 * c20
    if not (det >= 0.5 and np.isfinite(det)) or nu == 0:  # det >= 1 in exact arithmetic
        return False, np.inf, 0.0, nu, False
    rd = 1.0 / det
    # y = T^-1 g; the pose step Ppp y
    y0 = rd * (c00 * g0 + c01 * g1 + c02 * g2)
    y1 = rd * (c10 * g0 + c11 * g1 + c12 * g2)
    y2 = rd * (c20 * g0 + c21 * g1 + c22 * g2)
    d0 = p00 * y0 + p01 * y1 + p02 * y2
    d1 = p01 * y0 + p11 * y1 + p12 * y2
    d2 = p02 * y0 + p12 * y1 + p22 * y2
    nis = chi - (g0 * d0 + g1 * d1 + g2 * d2)
    if zfail or not nis <= gate * nu:
        return False, nis, 0.0, nu, False
    # E = T^-1 Info (symmetric; averaged against rounding)
    e00 = rd * (c00 * i00 + c01 * i01 + c02 * i02)
    e11 = rd * (c10 * i01 + c11 * i11 + c12 * i12)
    e22 = rd * (c20 * i02 + c21 * i12 + c22 * i22)
    e01 = 0.5 * rd * (c00 * i01 + c01 * i11 + c02 * i12 + c10 * i00 + c11 * i01 + c12 * i02)
    e02 = 0.5 * rd * (c00 * i02 + c01 * i12 + c02 * i22 + c20 * i00 + c21 * i01 + c22 * i02)
    e12 = 0.5 * rd * (c10 * i02 + c11 * i12 + c12 * i22 + c20 * i01 + c21 * i11 + c22 * i12)
    # every normalized innovation's square is at most the NIS (Cauchy-Schwarz in S^-1): the
    # channel tests can fail only where the NIS exceeds ogate^2
    pp = (p00, p01, p02, p11, p12, p22)
    if nis > og2 and not _loo_ok(
        pp, (e00, e01, e02, e11, e12, e22), (d0, d1, d2), three, v, inv_var, avail, h0, jac, og2
    ):
        return False, nis, 0.0, nu, False
    # Q = P[:, pose] E and the step P[:, pose] y, from a copy of P's pose columns
    for r in range(nx):
        b0 = p[r, 0]
        b1 = p[r, 1]
        b2 = p[r, 2] if three else 0.0
        q3[r, 3] = b0
        q3[r, 4] = b1
        q3[r, 5] = b2
        q3[r, 0] = b0 * e00 + b1 * e01 + b2 * e02
        q3[r, 1] = b0 * e01 + b1 * e11 + b2 * e12
        q3[r, 2] = b0 * e02 + b1 * e12 + b2 * e22
        x[r] += b0 * y0 + b1 * y1 + b2 * y2
    sym_downdate(p, nx, q3, 0, q3, 3, 3)
    ss = 0.0
    for c in range(n_ch):
        if avail[c]:
            r = v[c] - h0[c] - jac[c, 0] * d0 - jac[c, 1] * d1
            if three:
                r -= jac[c, 2] * d2
            ss += r * r
    return True, nis, ss, nu, not _cov_ok(p, nx)


@njit(cache=True, inline="always")
def _loo_ok(pp, ee, dd, three, v, inv_var, avail, h0, jac, og2):
    """Every channel within the gate against the prediction and the other channels: the
    leave-one-out innovation (S^-1 nu)_c / sqrt((S^-1)_c c) = e_c / sqrt(R_c - H_c P+ H_c^T),
    the posterior residual e_c over its own deviation (P+ = P - P E P, the pose block;
    ``pp`` P's and ``ee`` E's upper triangles, row by row, ``dd`` the pose step).

    A spike that the prior's spread S_cc admits (a 14-sigma spike passes an 8-sigma gate
    where H P H^T dominates R) stands out here: the other channels pin the pose.
    """
    p00, p01, p02, p11, p12, p22 = pp
    e00, e01, e02, e11, e12, e22 = ee
    d0, d1, d2 = dd
    # M = P E, P+ = P - M P (symmetric)
    m00 = p00 * e00 + p01 * e01 + p02 * e02
    m01 = p00 * e01 + p01 * e11 + p02 * e12
    m02 = p00 * e02 + p01 * e12 + p02 * e22
    m10 = p01 * e00 + p11 * e01 + p12 * e02
    m11 = p01 * e01 + p11 * e11 + p12 * e12
    m12 = p01 * e02 + p11 * e12 + p12 * e22
    m20 = p02 * e00 + p12 * e01 + p22 * e02
    m21 = p02 * e01 + p12 * e11 + p22 * e12
    m22 = p02 * e02 + p12 * e12 + p22 * e22
    q00 = p00 - (m00 * p00 + m01 * p01 + m02 * p02)
    q01 = p01 - (m00 * p01 + m01 * p11 + m02 * p12)
    q02 = p02 - (m00 * p02 + m01 * p12 + m02 * p22)
    q11 = p11 - (m10 * p01 + m11 * p11 + m12 * p12)
    q12 = p12 - (m10 * p02 + m11 * p12 + m12 * p22)
    q22 = p22 - (m20 * p02 + m21 * p12 + m22 * p22)
    for c in range(v.shape[0]):
        if avail[c]:
            a0 = jac[c, 0]
            a1 = jac[c, 1]
            a2 = jac[c, 2] if three else 0.0
            e = v[c] - h0[c] - a0 * d0 - a1 * d1 - a2 * d2
            h = (
                a0 * (a0 * q00 + 2.0 * (a1 * q01 + a2 * q02))
                + a1 * (a1 * q11 + 2.0 * a2 * q12)
                + a2 * a2 * q22
            )
            den = 1.0 - inv_var[c] * h
            if not den > 0.0 or inv_var[c] * e * e > og2 * den:
                return False
    return True


@njit(cache=True)
def deleted_z2(white, nu, lsu, dinv, z, linv):
    """The largest squared leave-one-out innovation (S^-1 nu)_a^2 / (S^-1)_aa over the
    channels ``a < nu`` of an innovation factored as L = chol S (``dinv`` 1 / L_aa,
    ``white`` L^-1 nu), and its position: how far each channel lies from what the prior
    and the other channels say.  ``z`` (nu,) gets S^-1 nu, ``linv`` (nu, nu) L^-1."""
    for a in range(nu - 1, -1, -1):  # z = L^-T white
        q = white[a]
        for k in range(a + 1, nu):
            q -= lsu[k, a] * z[k]
        z[a] = q * dinv[a]
    for j in range(nu):  # columns of L^-1
        for i in range(j, nu):
            q = 1.0 if i == j else 0.0
            for k in range(j, i):
                q -= lsu[i, k] * linv[k, j]
            linv[i, j] = q * dinv[i]
    best = 0
    z2max = -1.0
    for a in range(nu):
        d = 0.0
        for k in range(a, nu):
            d += linv[k, a] * linv[k, a]
        z2 = z[a] * z[a] / d
        if z2 > z2max:
            z2max = z2
            best = a
    return z2max, best


@njit(cache=True)
def sym_downdate(p, n, a, a0, b, b0, k):
    """``p[:n, :n] -= A B^T`` for A = a[:, a0:a0+k], B = b[:, b0:b0+k] whose product is
    symmetric: the lower triangle computed, mirrored into the upper."""
    for r in range(n):
        for c in range(r + 1):
            s = 0.0
            for j in range(k):
                s += a[r, a0 + j] * b[c, b0 + j]
            p[r, c] -= s
            if c != r:
                p[c, r] = p[r, c]


@njit(cache=True)
def ukf_residual_ss(white, nu, idx, lsu, dinv, var, z):
    """Sum of squared posterior residuals r = R S^-1 nu of a UKF update, from the innovation's
    factor: S^-1 nu = L^-T white (back substitution into ``z``, overwritten)."""
    ss = 0.0
    for a in range(nu - 1, -1, -1):
        q = white[a]
        for k in range(a + 1, nu):
            q -= lsu[k, a] * z[k]
        q *= dinv[a]
        z[a] = q
        r_ = q * var[idx[a]]
        ss += r_ * r_
    return ss


@njit(cache=True, inline="always")
def whiten(v, yhat, idx, nu, lsu, dinv, white):
    """``white = L^-1 (v - yhat)[idx[:nu]]`` by forward substitution (``L`` the lower factor
    ``lsu`` of the innovation covariance, ``dinv`` its reciprocal diagonal); returns the NIS,
    ``|white|^2``."""
    nis = 0.0
    for a in range(nu):
        q = v[idx[a]] - yhat[idx[a]]
        for k in range(a):
            q -= lsu[a, k] * white[k]
        q *= dinv[a]
        white[a] = q
        nis += q * q
    return nis


@njit(cache=True)
def forward_rows(src, n_rows, nu, idx, lsu, dinv, white, kg, out):
    """Rows r < n_rows of W^T = (L^-1 src[:, idx]^T)^T into ``kg`` and ``out[r] = W^T_r white``.

    ``L`` is the lower factor ``lsu`` (``dinv`` its reciprocal diagonal) of the innovation
    covariance over the channels ``idx[:nu]``, ``white = L^-1 nu``: then ``out`` is
    ``src S^-1 nu`` and ``kg kg^T`` is ``src S^-1 src^T``.
    """
    for r in range(n_rows):
        s = 0.0
        for a in range(nu):
            q = src[r, idx[a]]
            for k in range(a):
                q -= lsu[a, k] * kg[r, k]
            q *= dinv[a]
            kg[r, a] = q
            s += q * white[a]
        out[r] = s


@njit(cache=True, error_model="numpy")
def ukf_nominal(
    x, p, nx, nm, lc, v, var, avail, gate, ogate, yhat, syy, dy, idx, lsu, dinv, white, kg, z, q3, su
):
    """UKF update with all available channels from the sigma points' ``yhat``, ``syy`` and
    the cross-covariance in factored form ``Pxy = lc[:, :nm] dy[:nm]``.

    The sigma points that move the readings are those of the first ``nm`` columns of the
    square root ``lc``, so Pxy has rank nm: with E = L^-1 dy^T (L = chol S) the update is
    ``x += lc_m (E^T L^-1 nu)`` and ``P -= lc_m (E^T E) lc_m^T``, nm columns of solves
    instead of nx.  Accepted as :func:`ekf_nominal`.  Returns (accepted, NIS, sum of
    squared posterior residuals r = R S^-1 nu, channels, False); the work arrays are
    overwritten (``q3`` (nx, 6) and ``su`` (C, C) scratch).
    """
    n_ch = v.shape[0]
    nu = 0
    for c in range(n_ch):
        if avail[c]:
            idx[nu] = c
            nu += 1
    if nu == 0:
        return False, np.inf, 0.0, nu, False
    og2 = ogate * ogate
    zfail = False
    # L = chol(S), S = Syy + R over the used channels; dinv holds 1 / L_aa
    for a in range(nu):
        ca = idx[a]
        for b in range(a + 1):
            s = syy[ca, idx[b]]
            if a == b:
                s += var[ca]
                r = v[ca] - yhat[ca]
                if r * r > og2 * s:
                    zfail = True
            for k in range(b):
                s -= lsu[a, k] * lsu[b, k]
            if a == b:
                if not (s > 0.0):
                    return False, np.inf, 0.0, nu, False  # kf_track's general path factors with jitter
                d = np.sqrt(s)
                lsu[a, a] = d
                dinv[a] = 1.0 / d
            else:
                lsu[a, b] = s * dinv[b]
    nis = whiten(v, yhat, idx, nu, lsu, dinv, white)
    if zfail or not nis <= gate * nu or (nis > og2 and deleted_z2(white, nu, lsu, dinv, z, su)[0] > og2):
        return False, nis, 0.0, nu, False
    # E = L^-1 dy^T (rows of kg hold E^T), g = E^T white (in z), G = E^T E (in q3[:nm, 3:])
    forward_rows(dy, nm, nu, idx, lsu, dinv, white, kg, z)
    g0 = z[0]
    g1 = z[1] if nm > 1 else 0.0
    g2 = z[2] if nm > 2 else 0.0
    for j in range(nm):
        for l_ in range(j + 1):
            s = 0.0
            for a in range(nu):
                s += kg[j, a] * kg[l_, a]
            q3[j, 3 + l_] = s
            q3[l_, 3 + j] = s
    # x += lc_m g; T = lc_m G (q3[:, :nm]); P -= T lc_m^T
    for r in range(nx):
        b0 = lc[r, 0]
        b1 = lc[r, 1] if nm > 1 else 0.0
        b2 = lc[r, 2] if nm > 2 else 0.0
        x[r] += b0 * g0 + b1 * g1 + b2 * g2
        for j in range(nm):
            q3[r, j] = (
                b0 * q3[0, 3 + j]
                + (b1 * q3[1, 3 + j] if nm > 1 else 0.0)
                + (b2 * q3[2, 3 + j] if nm > 2 else 0.0)
            )
    sym_downdate(p, nx, q3, 0, lc, 0, nm)
    return True, nis, ukf_residual_ss(white, nu, idx, lsu, dinv, var, z), nu, False
