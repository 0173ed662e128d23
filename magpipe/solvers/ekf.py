"""ekf: the extended Kalman filter's own maths, the field model linearized at the prediction.

Per sample: exact prediction of the linear process (``F P F^T + Q``), then one
update with the model's readings and analytic Jacobian at the prediction, in
information form without amplitude gains (:mod:`magpipe.solvers.kf_nominal`: dof x dof
algebra, equal to ``K = P H^T S^-1``), else with the covariance in Joseph form
``(I - K H) P (I - K H)^T + K R K^T`` (:func:`magpipe.solvers.kf_update.apply_gain`).
Where that update fails its gates and a maneuver or outliers are tried instead (Joseph
form), the update is iterated (relinearized at the estimate, Gauss-Newton on the
posterior).  Around that the shared Kalman loop (:mod:`magpipe.solvers.kf_track`):
global acquisition at the start and on lost lock, per-channel outlier gates, prediction
through missing readings, the patent's amplitude states with ``estimate_amplitude``.
The solver itself is :class:`magpipe.solvers.kalman.EKF`.
"""

from __future__ import annotations

from numba import njit

from ..field.kernels import predict_m
from . import common as C
from .linalg import mul_into

__all__ = ["ekf_moments", "measure"]


# both take the model as tuples and the work set whole, and are inlined (numba IR)
@njit(cache=True, inline="always")
def measure(x, dof, na, theta_fixed, m, mx, my, h, hmat, w):
    """Readings ``h`` (C,) in V at state ``x`` and their Jacobian ``hmat`` (C, dof + na).

    With gains (na == 2) the readings are offset + gA hX + gB hY (``w.hx``, ``w.hy`` keep
    the parts at this pose).  ``w`` is the loop's :class:`~magpipe.solvers.kf_work.KfWork`.
    """
    pose3 = w.pose3
    jac = w.jac
    pose3[0] = x[0]
    pose3[1] = x[1]
    pose3[2] = x[2] if dof == 3 else theta_fixed
    n_ch = h.shape[0]
    if na == 0:
        predict_m(pose3, m, h, jac, w.outside, w.wsk)
        for c in range(n_ch):
            for q in range(dof):
                hmat[c, q] = jac[c, q]
        return
    # the X and Y parts share the model's geometry, so they share its work array
    hx = w.hx
    hy = w.hy
    jy = w.jy
    predict_m(pose3, mx, hx, jac, w.outside, w.wsk)
    predict_m(pose3, my, hy, jy, w.outside, w.wsk)
    ga = x[dof]
    gb = x[dof + 1]
    off = m[3]
    for c in range(n_ch):
        h[c] = off[c] + ga * hx[c] + gb * hy[c]
        for q in range(dof):
            hmat[c, q] = ga * jac[c, q] + gb * jy[c, q]
        hmat[c, dof] = hx[c]
        hmat[c, dof + 1] = hy[c]


@njit(cache=True, inline="always")
def ekf_moments(x, p, dof, na, nx, st, m, mx, my, xlin, w):
    """EKF: predicted readings, their covariance H P H^T and the cross-covariance P H^T.

    The model is linearized at ``xlin`` (the prediction ``x``, or the last estimate of an
    iterated update): ``y_hat = h(xlin) + H (x - xlin)``.  Fills ``w.yhat`` (C,),
    ``w.syy`` (C, C, without R), ``w.pxy`` (nx, C), and the model at ``xlin``: ``w.h0``
    (readings) and ``w.hmat`` (Jacobian).
    """
    h0 = w.h0
    hmat = w.hmat
    yhat = w.yhat
    syy = w.syy
    pxy = w.pxy
    measure(xlin, dof, na, st[C.S_THETA_FIXED], m, mx, my, h0, hmat, w)
    nm = dof + na
    n_ch = h0.shape[0]
    for c in range(n_ch):
        s = h0[c]
        for q in range(nm):
            s += hmat[c, q] * (x[q] - xlin[q])
        yhat[c] = s
    mul_into(p, hmat, pxy, nx, n_ch, nm, True)  # P H^T
    for a in range(n_ch):
        for b in range(a + 1):
            s = 0.0
            for q in range(nm):
                s += hmat[a, q] * pxy[q, b]
            syy[a, b] = s
            syy[b, a] = s
