"""Per-sample least-squares tracking shared by nls and glsdc.

Each sample is solved on its own, warm-started from a constant-velocity
extrapolation of the previous poses; the pose is tracked continuously, so whole
pitches crossed are counted.  A sample whose weighted residual is too large for
the noise, or whose step exceeds what the motion allows, is solved again by
global acquisition (a warm start can slide into a local minimum millimetres away).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..field.kernels import predict_m, workspace
from . import common as C
from .base import Solver
from .borrow import borrow, borrow_model
from .common import (
    has_outside_noise,
    inverse_diag,
    normal_equations_into,
    outside_weights,
    select_channels,
    weighted_cost,
)
from .ls_steps import (
    MODE_GN,
    acquire_near,
    one_out,
    refine,
    reject_and_refine,
    worst_channel,
)

# carry layout
K_LOCK = 0
K_X = 1  # last pose (3)
K_PX = 4  # pose before it (3)
K_NPREV = 7  # how many previous poses are valid (0, 1, 2)
K_T = 8  # time of the last pose
K_TP = 9  # time of the one before
K_GAP = 10  # samples since the last valid pose
K_VS = 11  # smoothed velocity (3): nls's warm start
K_UNC = 14  # 1 after a gap the motion could not bridge: the period count may be off since
CARRY_SIZE = 15
VEL_GAIN = 0.2  # smoothing of the warm start's velocity (exponential, per sample)


class LsSolver(Solver):
    """A per-sample least-squares solver (nls, glsdc): :func:`ls_track` in its ``mode``."""

    mode = MODE_GN
    carry_size = CARRY_SIZE

    def run_batch(self, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
        return ls_batch(
            self.mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events
        )

    def shift_carry(self, carry, dx_mm, dy_mm):
        return ls_shift_carry(carry, dx_mm, dy_mm)


def ls_batch(mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events):
    """Run :func:`ls_track` on one batch with work arrays of its own (:func:`ls_work`)."""
    work = ls_work(readings_v.shape[1], arrays.sensor_xy.shape[0], arrays.hmax)
    ls_track(mode, t_s, readings_v, inv_var, arrays, settings_arr, carry, out, rejected, events, work)
    return carry


def ls_shift_carry(carry, dx_mm, dy_mm):
    """Move a carried state by (dx, dy) mm in place (a lattice vector: the same readings)."""
    for k in (K_X, K_PX):
        carry[k] += dx_mm
        carry[k + 1] += dy_mm


class LsWork(NamedTuple):
    """Work arrays of :func:`ls_track`, per sample (float64 unless said; scratch)."""

    use: np.ndarray  # (C,) bool, channels used
    h: np.ndarray  # (C,) the model's readings
    jac: np.ndarray  # (C, 3) their Jacobian
    outside: np.ndarray  # (S,) int64, sensors outside the residual map
    ws: tuple  # the field kernels' workspace (magpipe.solvers.common.workspace)
    step: np.ndarray  # (3,) Gauss-Newton scratch: the step
    trial: np.ndarray  # (3,) the trial pose
    g: np.ndarray  # (3,) the gradient
    g1: np.ndarray  # (3,) the gradient at the trial
    a: np.ndarray  # (3, 3) the normal matrix
    a1: np.ndarray  # (3, 3) the normal matrix at the trial
    ones: np.ndarray  # (C,) unit weights
    v: np.ndarray  # (C,) the sample's readings
    pose: np.ndarray  # (3,) the pose solved
    pred: np.ndarray  # (3,) the motion's prediction
    alt: np.ndarray  # (3,) an alternative fix
    diag: np.ndarray  # (3,) the inverse normal matrix's diagonal
    iv: np.ndarray  # (C,) inverse variances of the sample


@njit(cache=True)
def ls_work(n_ch, n_s, hmax):
    """The work set of :func:`ls_track`, allocated by its caller.

    ls_track takes borrowed views of them (:mod:`magpipe.solvers.borrow`): no reference
    counting per call, which is safe because the caller holds the set for the call.
    """
    return LsWork(
        np.zeros(n_ch, dtype=np.bool_),
        np.zeros(n_ch),
        np.zeros((n_ch, 3)),
        np.zeros(n_s, dtype=np.int64),
        workspace(n_s, hmax),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros((3, 3)),
        np.zeros((3, 3)),
        np.ones(n_ch),
        np.zeros(n_ch),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        np.zeros(n_ch),
    )


@njit(cache=True, nogil=True)  # pieces of a log solve on threads (magpipe.parallel)
def ls_track(mode, t, readings, inv_var_in, m, st, carry, out, rejected, events, work):
    """Track a batch of samples; fills ``out`` and updates ``carry`` in place.

    ``st`` may carry, after its N_SETTINGS entries, one inverse variance per channel to use
    where the channel's sensor lies outside the model's residual map.
    """
    # borrowed views (no reference counts per call): the caller holds m and work
    m = borrow_model(m)
    has_out_noise = has_outside_noise(st, m)
    iv = borrow(work.iv)
    for c in range(iv.shape[0]):
        iv[c] = inv_var_in[c]
    inv_var = iv
    n, n_ch = readings.shape
    n_dof = int(st[C.S_DOF])
    gate = st[C.S_RES_GATE]
    outlier_gate = st[C.S_OUTLIER_GATE]
    min_ch = int(st[C.S_MIN_CHANNELS])
    use = borrow(work.use)
    h = borrow(work.h)
    jac = borrow(work.jac)
    outside = borrow(work.outside)
    ws = borrow(work.ws)
    ones = borrow(work.ones)
    v = borrow(work.v)
    pose = borrow(work.pose)
    sc_g = borrow(work.g)  # the normal equations at the fix (the checks' sigma)
    sc_a = borrow(work.a)
    sc = (borrow(work.step), borrow(work.trial), sc_g, borrow(work.g1), sc_a, borrow(work.a1))
    pred = borrow(work.pred)
    diag = borrow(work.diag)
    for i in range(n):
        for c in range(n_ch):  # a copy, not a view: a view costs a reference count
            v[c] = readings[i, c]
        flags = 0
        n_use = select_channels(v, use)
        for q in range(C.N_OUT):
            out[i, q] = np.nan
        out[i, C.O_ITER] = 0
        if n_use < min_ch:
            # too few channels to fix a pose: no measurement; the gap may hide a period
            carry[K_GAP] += 1
            out[i, C.O_VALID] = 0
            out[i, C.O_FLAGS] = C.F_PREDICTED
            events[C.E_PREDICTED] += 1
            events[C.E_INVALID] += 1
            continue
        lock = carry[K_LOCK] > 0
        # constant-velocity prediction from the last two valid poses
        if lock:
            dt_last = t[i] - carry[K_T]
            for q in range(3):
                pred[q] = carry[K_X + q]
            if carry[K_NPREV] >= 2 and carry[K_T] > carry[K_TP]:
                r = dt_last / (carry[K_T] - carry[K_TP])
                for q in range(3):
                    pred[q] += r * (carry[K_X + q] - carry[K_PX + q])
        elif carry[K_NPREV] > 0:
            # lock lost: search around the last good pose, so the period count carries on (not
            # coasting on its velocity: a platen that leaves the array and comes back would
            # be looked for metres away)
            for q in range(3):
                pred[q] = carry[K_X + q]
        else:
            pred[0] = st[C.S_START_X]
            pred[1] = st[C.S_START_Y]
            pred[2] = st[C.S_THETA_FIXED]
        if n_dof == 2:
            pred[2] = st[C.S_THETA_FIXED]
        # after a gap (missing rows, invalid samples, lost lock) the motion must bridge it:
        # past half the look-alike distance it cannot, and the period count may be off
        reach = 0.0
        if carry[K_NPREV] > 0:
            dt_gap = t[i] - carry[K_T]
            interval = carry[K_T] - carry[K_TP] if carry[K_NPREV] >= 2 else 0.0
            if carry[K_GAP] > 0 or not lock or (interval > 0.0 and dt_gap > 2.5 * interval):
                reach = C.motion_reach_mm(dt_gap, st, carry[K_NPREV] >= 2)
                if not lock and carry[K_NPREV] >= 2 and carry[K_T] > carry[K_TP]:
                    # held at the last pose: it may have gone on at its last speed
                    d_t = carry[K_T] - carry[K_TP]
                    vx = (carry[K_X] - carry[K_PX]) / d_t
                    vy = (carry[K_X + 1] - carry[K_PX + 1]) / d_t
                    reach += np.hypot(vx, vy) * dt_gap
                if reach > 0.5 * C.lookalike_mm(st) and carry[K_UNC] == 0.0:
                    carry[K_UNC] = 1.0
                    events[C.E_UNCERTAIN] += 1
        bridged = lock and carry[K_UNC] == 0.0
        decide = max(0.05 * st[C.S_PITCH], reach)
        # channels of sensors outside a residual map weigh with the plain model's residual
        if has_out_noise:
            outside_weights(pred, True, st, m, inv_var_in, iv, h, jac, outside, ws)
        acquired = False
        ambiguous = False
        jumped = False
        n_rej = 0
        if lock:
            for q in range(3):
                pose[q] = pred[q]
            if mode == MODE_GN and carry[K_NPREV] >= 2:
                # warm start from a smoothed velocity: the two-pose prediction carries sqrt(5)
                # times the noise, so its first step would more often be too long for the
                # linear shortcut; the converged pose does not depend on the start
                for q in range(n_dof):
                    pose[q] = carry[K_X + q] + carry[K_VS + q] * dt_last
            # a gross outlier shows at the prediction already: drop it before it drags the fit
            predict_m(pose, m, h, jac, outside, ws)
            worst, zmax, z2 = worst_channel(v, h, inv_var, use)
            trusted = reach == 0.0  # after a gap the prediction is too rough to judge channels
            if trusted and worst >= 0 and zmax > 4.0 * outlier_gate and z2 < outlier_gate and n_use > min_ch:
                use[worst] = False
                n_use -= 1
                rejected[worst] += 1
                n_rej += 1
                flags |= C.F_REJECTED
            cost, iters, conv = refine(
                mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, True, sc
            )
        else:
            cost, ambiguous, iters = acquire_near(
                mode, v, inv_var, use, n_dof, pred, st, m, h, jac, outside, pose, ws, decide
            )
            acquired = True
        # an outlier left after the fit: reject the worst channel (one per sample at most,
        # so a wrong pose cannot discard the channels that contradict it)
        if n_rej == 0 and n_use > min_ch:
            worst, zmax, z2 = worst_channel(v, h, inv_var, use)
            if worst >= 0 and zmax > outlier_gate:
                n_use -= 1
                flags |= C.F_REJECTED
                cost, it2, conv = reject_and_refine(
                    worst, mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, rejected, sc
                )
                iters += it2
        # continuity: a fix nearer a look-alike twin of the prediction than the prediction
        # itself is that twin (the motion bridges the step): fold it back
        # (a nonzero lattice vector is nearest only past half the look-alike distance)
        if bridged and abs(pose[0] - pred[0]) + abs(pose[1] - pred[1]) > 0.5 * C.lookalike_mm(st):
            sx, sy = C.lattice_fold(pose[0] - pred[0], pose[1] - pred[1], st)
            if sx != 0.0 or sy != 0.0:
                pose[0] -= sx
                pose[1] -= sy
                cost, it2, conv = refine(
                    mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, False, sc
                )
                iters += it2
        # checks: residual against the noise, step against the motion
        dof_left = max(n_use - n_dof, 1)
        normal_equations_into(v, h, jac, inv_var, use, n_dof, 0.0, sc_a, sc_g)
        inverse_diag(sc_a, n_dof, diag)
        sig = np.sqrt(max(diag[0], 0.0) + max(diag[1], 0.0))
        bad = cost / dof_left > gate
        limit = 0.0
        if lock:
            dt_last = t[i] - carry[K_T]
            limit = 0.5 * st[C.S_MAX_STEP_MM] * dt_last * dt_last * (1.0 + carry[K_GAP]) + 8.0 * sig + 1e-3
            if carry[K_NPREV] < 2:  # no velocity known yet: any speed up to the limit
                limit += st[C.S_MAX_SPEED] * dt_last
            if not bad and np.hypot(pose[0] - pred[0], pose[1] - pred[1]) > limit:
                bad = True
        if bad and lock:
            cost, n_use, flags, ambiguous, jumped, bad, it2 = _reacquire(
                mode, n_use, cost, flags, limit, decide, st, m, work, rejected, events
            )
            iters += it2
            acquired = True
        if acquired:
            flags |= C.F_ACQUIRED
        if ambiguous:
            flags |= C.F_AMBIGUOUS
            events[C.E_AMBIGUOUS] += 1
        if carry[K_UNC] > 0.0:
            flags |= C.F_PERIOD_UNCERTAIN
        for s_ in range(outside.shape[0]):
            if outside[s_]:
                flags |= C.F_OUTSIDE_MAP
        if flags & C.F_OUTSIDE_MAP:
            events[C.E_OUTSIDE] += 1
        valid = np.isfinite(cost) and not bad
        jres, _ = weighted_cost(v, h, ones, use)
        out[i, C.O_X] = pose[0]
        out[i, C.O_Y] = pose[1]
        out[i, C.O_TH] = pose[2]
        out[i, C.O_SX] = np.sqrt(diag[0])
        out[i, C.O_SY] = np.sqrt(diag[1])
        out[i, C.O_STH] = np.sqrt(diag[2]) if n_dof == 3 else 0.0
        out[i, C.O_RES] = np.sqrt(jres / n_use)
        out[i, C.O_ITER] = iters
        out[i, C.O_VALID] = 1.0 if valid else 0.0
        out[i, C.O_FLAGS] = flags
        out[i, C.O_NIS] = cost
        if not valid:
            events[C.E_INVALID] += 1
            carry[K_GAP] += 1
            if carry[K_GAP] > st[C.S_LOST_SAMPLES]:
                carry[K_LOCK] = 0.0
                events[C.E_LOST] += 1
            continue
        # accept: shift history
        dt_acc = t[i] - carry[K_T]
        if lock and not jumped and carry[K_NPREV] >= 1 and dt_acc > 0:
            g = VEL_GAIN if carry[K_NPREV] >= 2 else 1.0
            for q in range(3):
                carry[K_VS + q] += g * ((pose[q] - carry[K_X + q]) / dt_acc - carry[K_VS + q])
        for q in range(3):
            carry[K_PX + q] = carry[K_X + q]
            carry[K_X + q] = pose[q]
        carry[K_TP] = carry[K_T]
        carry[K_T] = t[i]
        # a pose re-acquired away from the prediction gives no velocity
        carry[K_NPREV] = min(carry[K_NPREV] + 1.0, 2.0) if (lock and not jumped) else 1.0
        carry[K_LOCK] = 1.0
        carry[K_GAP] = 0.0


@njit(cache=True)  # not inlined: rare (a locked sample that failed its checks); the loop stays small
def _reacquire(mode, n_use, cost, flags, limit, decide, st, m, work, rejected, events):
    """A locked sample whose fix failed its checks (``cost``, ``flags`` so far): acquired
    again around the prediction (``work.pred``) and the fix that explains the readings best
    kept in ``work.pose``; then one outlier channel dropped if one is left, or the
    prediction's fix with one channel out taken where it fits the rest and the motion reaches
    it (a spike explained by a pose away from the motion).

    Returns (cost, channels used, flags, ambiguous, jumped, bad, iterations).
    """
    v = borrow(work.v)
    inv_var = borrow(work.iv)
    use = borrow(work.use)
    h = borrow(work.h)
    jac = borrow(work.jac)
    outside = borrow(work.outside)
    ws = borrow(work.ws)
    pose = borrow(work.pose)
    pred = borrow(work.pred)
    alt = borrow(work.alt)
    diag = borrow(work.diag)
    sc_g = borrow(work.g)
    sc_a = borrow(work.a)
    sc = (borrow(work.step), borrow(work.trial), sc_g, borrow(work.g1), sc_a, borrow(work.a1))
    n_dof = int(st[C.S_DOF])
    outlier_gate = st[C.S_OUTLIER_GATE]
    min_ch = int(st[C.S_MIN_CHANNELS])
    ambiguous = False
    jumped = False
    c_alt, amb, iters = acquire_near(
        mode, v, inv_var, use, n_dof, pred, st, m, h, jac, outside, alt, ws, decide
    )
    events[C.E_REACQUIRED] += 1
    if c_alt < cost:
        for q in range(3):
            pose[q] = alt[q]
        cost = c_alt
        ambiguous = amb
        jumped = np.hypot(pose[0] - pred[0], pose[1] - pred[1]) > limit
    # the re-acquired pose may still carry one outlier channel (a spike that failed
    # the residual check): drop it as at a tracked sample, once
    predict_m(pose, m, h, jac, outside, ws)
    worst, zmax, z2 = worst_channel(v, h, inv_var, use)
    if (flags & C.F_REJECTED) == 0 and n_use > min_ch and worst >= 0 and zmax > outlier_gate:
        n_use -= 1
        flags |= C.F_REJECTED
        cost, it2, _ = reject_and_refine(
            worst, mode, v, inv_var, use, pose, n_dof, st, m, h, jac, outside, ws, rejected, sc
        )
        iters += it2
    # one spiked channel may have been explained by a pose away from the motion: the
    # prediction's fix with one channel out wins where it fits the rest, the channel left
    # out is an outlier there, and the motion reaches it
    if (flags & C.F_REJECTED) == 0 and n_use > min_ch:
        c_out, c_cost, p_out = one_out(mode, v, inv_var, use, pred, n_dof, st, m, h, jac, outside, ws, sc)
        if c_out >= 0 and c_cost / max(n_use - 1 - n_dof, 1) <= st[C.S_RES_GATE]:
            d_out = np.hypot(p_out[0] - pred[0], p_out[1] - pred[1])
            predict_m(p_out, m, h, jac, outside, ws)
            z_out = abs(v[c_out] - h[c_out]) * np.sqrt(inv_var[c_out])
            if z_out > outlier_gate and d_out <= limit:
                for q in range(3):
                    pose[q] = p_out[q]
                use[c_out] = False
                rejected[c_out] += 1
                n_use -= 1
                flags |= C.F_REJECTED
                cost = c_cost
                jumped = False
    predict_m(pose, m, h, jac, outside, ws)
    normal_equations_into(v, h, jac, inv_var, use, n_dof, 0.0, sc_a, sc_g)
    inverse_diag(sc_a, n_dof, diag)
    bad = cost / max(n_use - n_dof, 1) > st[C.S_RES_GATE]
    return cost, n_use, flags, ambiguous, jumped, bad, iters
