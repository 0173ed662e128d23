"""A sample's least-squares steps, shared by nls and glsdc: the refinement (Gauss-Newton
or Kawato-Kim's GLSDC), the global acquisition around a prediction, and the outlier tests
(the worst channel, the prediction with one channel left out).  The loop over samples is
:mod:`magpipe.solvers.lstrack`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..field.kernels import predict_m
from . import common as C
from .common import (
    acquire_ws,
    gauss_newton_core,
    linear_move,
    normal_equations_into,
    solve_sym,
    step_error_mm,
    step_norm,
    ws_scratch,
)

MODE_GN = 0
MODE_GLSDC = 1


@njit(cache=True)
def glsdc_linear_iterations(q, alpha, tol_j, max_iter):
    """Iterations GLSDC makes on a linear model, where a full step lowers J by ``q``.

    On a linear model the iterates are x_n = x_0 + (1 - (1 - alpha)^n) s and the cost falls
    by q (1 - alpha)^(2(n-1)) (1 - (1 - alpha)^2) at iteration n: the loop stops at the
    first n where that is below ``tol_j`` (or at ``max_iter``).  Returns (n, 1 - (1 - alpha)^n).
    """
    b = (1.0 - alpha) * (1.0 - alpha)
    drop = q * (1.0 - b)
    n = 1
    while drop >= tol_j and n < max_iter:
        drop *= b
        n += 1
    return n, 1.0 - (1.0 - alpha) ** n


@njit(cache=True, inline="always")
def glsdc_refine(v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, have_h, sc):
    """Kawato-Kim's modified GLSDC: x <- x + alpha (H^T W H)^-1 H^T W dy until J stops falling.

    The settings ``st`` give the iteration cap, alpha, tol_j, the Huber threshold and the
    shortcut: with it (plain least squares only), once the full Gauss-Newton step is so
    small that the model is linear over it (its error ~ k step^2 below ``tol_mm``), the
    remaining iterations are those of the linearized model, in closed form
    (:func:`glsdc_linear_iterations`), without evaluating the model at each (the count can
    differ by one where J's fall is at ``tol_j``; tests/test_estimate.py bounds the effect).
    ``sc`` holds the work arrays step, trial, g, g1, a, a1 (:func:`ls_work`,
    :func:`magpipe.solvers.common.ws_scratch`).
    """
    step, trial, g, g1, a, a1 = sc
    max_iter, alpha, tol_j, huber = int(st[C.S_MAX_ITER]), st[C.S_ALPHA], st[C.S_TOL_J], st[C.S_HUBER]
    shortcut, tol_mm = st[C.S_SHORTCUT] > 0, st[C.S_TOL_MM]
    if not have_h:
        predict_m(pose, m, h, jac, outside, ws)
    cost = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a, g)
    it = 0
    converged = False
    while it < max_iter:
        it += 1
        if not solve_sym(a, g, n_dof, step):
            break
        if shortcut and huber == 0.0:
            smax = step_norm(step, n_dof)
            if step_error_mm(smax, m[6]) < tol_mm:
                q = 0.0
                for i in range(n_dof):
                    q += g[i] * step[i]
                n_lin, frac = glsdc_linear_iterations(q, alpha, tol_j, max_iter - it + 1)
                cost = linear_move(v, inv_var, use, pose, step, frac, n_dof, h, jac)
                return cost, it - 1 + n_lin, True
        for i in range(3):
            trial[i] = pose[i]
        for i in range(n_dof):
            trial[i] += alpha * step[i]
        predict_m(trial, m, h, jac, outside, ws)
        c1 = normal_equations_into(v, h, jac, inv_var, use, n_dof, huber, a1, g1)
        if c1 > cost:  # J stopped decreasing: keep the previous pose
            predict_m(pose, m, h, jac, outside, ws)
            converged = True
            break
        done = cost - c1 < tol_j
        for i in range(3):
            pose[i] = trial[i]
        cost = c1
        a, a1 = a1, a
        g, g1 = g1, g
        if done:
            converged = True
            break
    return cost, it, converged


@njit(cache=True, inline="always")
def refine(mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, have_h, sc):
    """The solver's own refinement of ``pose``: Gauss-Newton (nls) or GLSDC; ``sc`` holds the
    work arrays step .. a1 (:func:`ls_work` or :func:`magpipe.solvers.common.ws_scratch`)."""
    if mode == MODE_GN:
        max_iter, tol_mm, huber = int(st[C.S_MAX_ITER]), st[C.S_TOL_MM], st[C.S_HUBER]
        shortcut = st[C.S_SHORTCUT] > 0
        return gauss_newton_core(
            v,
            inv_var,
            use,
            pose,
            n_dof,
            max_iter,
            tol_mm,
            huber,
            m,
            h,
            jac,
            outside,
            ws,
            have_h,
            shortcut,
            sc,
        )
    return glsdc_refine(v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, have_h, sc)


@njit(cache=True)
def acquire_near(mode, v, inv_var, use, n_dof, pred, st, m, h, jac, outside, pose, ws, decide_mm):
    """Global acquisition around ``pred`` into ``pose``, then the solver's own refinement.

    Of look-alike fixes the one nearest ``pred`` is taken (see :func:`acquire_ws`).
    Returns (cost, ambiguous, iterations).
    """
    _, ambiguous = acquire_ws(
        v,
        inv_var,
        use,
        n_dof,
        pred[2],
        pred[0],
        pred[1],
        st[C.S_THETA_RANGE],
        int(st[C.S_ACQ_GRID]),
        st,
        st[C.S_HUBER],
        m,
        h,
        jac,
        outside,
        pose,
        ws,
        decide_mm,
    )
    cost, iters, _ = refine(
        mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, False, ws_scratch(ws)
    )
    return cost, ambiguous, iters


@njit(cache=True)
def reject_and_refine(worst, mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, rejected, sc):
    """Drop channel ``worst`` as an outlier (counted in ``rejected``) and refine ``pose`` without
    it (a cold path: a sample with an outlier).  Returns (cost, iterations, converged)."""
    use[worst] = False
    rejected[worst] += 1
    return refine(mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, False, sc)


@njit(cache=True)
def one_out(mode, v, inv_var, use, pred, n_dof, st, m, h, jac, outside, ws, sc):
    """The best fix from ``pred`` with one channel left out: (channel, cost, pose), or -1.

    A cold path, for samples that failed a check: a spike on one channel may be explained
    as well by a pose a millimetre away that fits every channel within a loose model's noise
    as by the pose the motion predicts with that channel out."""
    best_c = -1
    best_cost = np.inf
    best = np.empty(3)
    trial_pose = np.empty(3)
    for c in range(v.shape[0]):
        if not use[c]:
            continue
        use[c] = False
        for q in range(3):
            trial_pose[q] = pred[q]
        cost, _, _ = refine(mode, v, inv_var, use, trial_pose, n_dof, st, m, h, jac, outside, ws, False, sc)
        use[c] = True
        if cost < best_cost:
            best_cost = cost
            best_c = c
            for q in range(3):
                best[q] = trial_pose[q]
    return best_c, best_cost, best


@njit(cache=True)
def worst_channel(v, h, inv_var, use):
    """(index, normalized residual) of the worst used channel, and the second worst's."""
    worst = -1
    z1 = 0.0
    z2 = 0.0
    for c in range(v.shape[0]):
        if use[c]:
            z = abs(v[c] - h[c]) * np.sqrt(inv_var[c])
            if z > z1:
                z2 = z1
                z1 = z
                worst = c
            elif z > z2:
                z2 = z
    return worst, z1, z2
