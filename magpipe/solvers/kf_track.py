"""The Kalman filters' per-sample loop, shared by the EKF and the UKF: a short loop of steps.

Per sample (:func:`kf_track`): select the readings, predict (:func:`.kf_state.cv_predict`),
then a local update (the nominal one of :mod:`.kf_nominal` first, then the hypotheses
of :func:`_hypotheses` through :mod:`.kf_update`) or a global fix (:mod:`.kf_fix`), and
write the sample.  Only the measurement moments differ between the filters
(:func:`.ekf.ekf_moments` linearizes at the prediction, :func:`.ukf.ukf_moments`
propagates sigma points through the model).  The steps are inlined (numba IR) into the
loop and take its work set ``w`` (:class:`.kf_work.KfWork`) and constants ``k``
(:class:`KfConst`) whole: one compiled loop, as fast as one written out.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..field.kernels import predict_m
from . import common as C
from .borrow import borrow, borrow_all, borrow_model
from .common import has_outside_noise, lookalike_mm, outside_weights
from .ekf import ekf_moments
from .kf_fix import global_fix, max_drop
from .kf_nominal import ekf_nominal, ukf_nominal
from .kf_state import (
    K_BAD,
    K_LOCK,
    K_LOST,
    K_P,
    K_T,
    K_UNC,
    K_X,
    LOCAL_FRAC,
    MAX_IEKF,
    MODE_EKF,
    MODE_UKF,
    NX_MAX,
    PERIOD_FRAC,
    RELIN_VAR_RATIO,
    cv_predict,
    maneuver,
    pose_var,
    reset_pose,
    start_state,
    write_state,
)
from .kf_update import apply_gain, innovation, linear_posterior_ss, pose_measurement, posterior
from .linalg import repair_cov
from .ukf import sigma_readings, ukf_moments, ukf_sigma_poses, ukf_weights

__all__ = ["KfConst", "kf_track"]


class KfConst(NamedTuple):
    """A batch's constants, from the settings and the model (:func:`kf_constants`)."""

    dof: int  # 2 or 3 pose states
    na: int  # amplitude gains: 2 or 0
    nx: int  # states: 2 dof + na
    nm: int  # states the readings depend on: dof + na
    iv: int  # index of the first velocity state
    pitch: float  # mm
    period_var: float  # a position variance past which the period count may be off, mm^2
    gate: float  # NIS per channel
    ogate: float  # normalized innovation of one channel
    min_ch: int
    lost_n: int  # failed samples in a row that lose the lock
    q_lin: float  # process noise, mm/s^2
    q_ang: float  # rad/s^2
    amp_var: float  # the gains' random walk per sample
    th_fix: float  # theta held with dof 2, rad
    tol: float  # the iterated EKF's step tolerance, mm
    wts: tuple  # the UKF's (spread, wm0, wc0, wi) (:func:`.ukf.ukf_weights`)
    permute: bool  # sigma points in the order (theta, y, x) (:func:`.ukf.ukf_sigma_poses`)
    out_noise: bool  # channels outside a residual map weigh with the plain model's residual


@njit(cache=True, inline="always")
def kf_constants(st, m):
    """The :class:`KfConst` of settings ``st`` and model ``m``."""
    dof = int(st[C.S_DOF])
    na = 2 if st[C.S_EST_AMP] > 0 else 0
    nx = 2 * dof + na
    return KfConst(
        dof,
        na,
        nx,
        dof + na,
        dof + na,
        st[C.S_PITCH],
        (PERIOD_FRAC * lookalike_mm(st)) ** 2,
        st[C.S_RES_GATE],
        st[C.S_OUTLIER_GATE],
        int(st[C.S_MIN_CHANNELS]),
        max(int(st[C.S_LOST_SAMPLES]), 1),
        st[C.S_ACCEL_STD],
        st[C.S_ANG_ACCEL_STD],
        st[C.S_AMP_STD] ** 2,
        st[C.S_THETA_FIXED],
        st[C.S_TOL_MM],
        ukf_weights(st, nx),
        # sigma points that share y and heading pay off with the full basis (and the heading)
        dof == 3 or m[1][0, 0] < 0,
        # (st carries those inverse variances after its N_SETTINGS entries)
        has_outside_noise(st, m),
    )


@njit(cache=True, inline="always")
def _start_batch(inv_var_in, carry, w):
    """The work set at a batch's start: weights, the carried state (x, P)."""
    for c in range(inv_var_in.shape[0]):
        w.inv_var[c] = inv_var_in[c]
        w.var[c] = 1.0 / inv_var_in[c] if inv_var_in[c] > 0.0 else np.inf
    if w.hw.shape[0] > 0:
        w.hw[0] = 0.0  # built for this call's model
        w.hw[2] = 0.0
    for a in range(NX_MAX):
        w.x[a] = carry[K_X + a]
        for b in range(NX_MAX):
            w.p[a, b] = carry[K_P + a * NX_MAX + b]


@njit(cache=True, inline="always")
def _end_batch(carry, lock, t_state, bad, lost, unc, w):
    carry[K_LOCK] = 1.0 if lock else 0.0
    carry[K_T] = t_state
    carry[K_BAD] = bad
    carry[K_LOST] = 1.0 if lost else 0.0
    carry[K_UNC] = 1.0 if unc else 0.0
    for a in range(NX_MAX):
        carry[K_X + a] = w.x[a]
        for b in range(NX_MAX):
            carry[K_P + a * NX_MAX + b] = w.p[a, b]


@njit(cache=True, inline="always")
def _select(v, o, w):
    """Clear the output row; mark the finite readings of channels that weigh: their count."""
    for q in range(C.N_OUT):
        o[q] = np.nan
    n_avail = 0
    for c in range(v.shape[0]):
        w.avail[c] = np.isfinite(v[c]) and w.inv_var[c] > 0.0
        w.use[c] = w.avail[c]
        if w.avail[c]:
            n_avail += 1
    return n_avail


@njit(cache=True, inline="always")
def _outside_noise(lock, st, m, inv_var_in, k, w):
    """Weights for the predicted pose: channels outside a residual map at the plain model's."""
    w.pose_out[0] = w.x[0]
    w.pose_out[1] = w.x[1]
    w.pose_out[2] = w.x[2] if k.dof == 3 else k.th_fix
    outside_weights(w.pose_out, lock, st, m, inv_var_in, w.inv_var, w.h_out, w.j_out, w.o_out, w.ws_out)
    for c in range(w.var.shape[0]):
        w.var[c] = 1.0 / w.inv_var[c] if w.inv_var[c] > 0.0 else np.inf


@njit(cache=True, inline="always")
def _predict_only(o, lock, var_pos, k, w, events):
    """Too few readings: the prediction stands (not valid)."""
    flags = C.F_PREDICTED
    if lock:
        write_state(o, w.x, w.p, k.dof, k.na, k.th_fix)
        if var_pos > k.period_var:
            flags |= C.F_PERIOD_UNCERTAIN
    o[C.O_ITER] = 0
    o[C.O_VALID] = 0.0
    o[C.O_FLAGS] = flags
    events[C.E_PREDICTED] += 1
    events[C.E_INVALID] += 1


@njit(cache=True, inline="always")
def _copy_state(xs, ps, xd, pd, nx):
    for r in range(nx):
        xd[r] = xs[r]
        for c in range(nx):
            pd[r, c] = ps[r, c]


@njit(cache=True)  # not inlined: kept out of the loop's code (inlined, the ekf ran 15-20 % slower)
def _relinearize(v, m, k, w):
    """The UKF's nominal update once more, from the prior (``w.x0``, ``w.p0``) linearized at
    its posterior: where the prior is far wider than the posterior (a low sample rate), the
    sigma points spread over the prior see the field's curvature, which the update takes for
    noise (at 300 Hz with the default process noise the prior is ~0.3 mm wide; a 2.4 um fix
    came out at 9 um).  The update linearized at the posterior (a pass of the iterated EKF,
    the limit of sigma points about the posterior) uses each channel as the noise allows,
    with the EKF's nominal gates.  Where they fail, the prior is restored and the caller
    tries the hypotheses (an outlier the wide prior's sigma points hid shows here).
    Returns :func:`kf_nominal.ekf_nominal`'s tuple."""
    x = w.x
    p = w.p
    nx = k.nx
    for q in range(nx):
        w.xl[q] = x[q]  # the UKF's posterior: the linearization point
    _copy_state(w.x0, w.p0, x, p, nx)
    w.pose3[0] = w.xl[0]
    w.pose3[1] = w.xl[1]
    w.pose3[2] = w.xl[2] if k.dof == 3 else k.th_fix
    predict_m(w.pose3, m, w.h0, w.jac, w.outside, w.wsk)
    for c in range(w.h0.shape[0]):  # the readings linearized about xl, at the prior
        for q in range(k.dof):
            w.h0[c] += w.jac[c, q] * (x[q] - w.xl[q])
    return ekf_nominal(x, p, k.dof, nx, v, w.inv_var, w.var, w.avail, k.gate, k.ogate, w.h0, w.jac, w.q3)


@njit(cache=True, inline="always")
def _nominal(mode, v, m, k, w):
    """The nominal update (all channels, one pass; no gains), in its own code: nearly every
    sample.  Returns (accepted, NIS, sum r^2, channels, covariance needs repair)."""
    x = w.x
    p = w.p
    if mode == MODE_UKF:
        _copy_state(x, p, w.x0, w.p0, k.nx)  # the prior, for :func:`_relinearize`
        ukf_sigma_poses(x, p, k.dof, k.nx, k.wts[0], k.th_fix, k.permute, w.lc, w.pt, w.lt, w.sp)
        sigma_readings(w.sp, 2 * k.dof + 1, 0, m, m, m, w)
        ukf_moments(x, k.dof, 0, k.nx, k.wts, True, m[3], w)
        return ukf_nominal(
            x, p, k.nx, k.dof, w.lc, v, w.var, w.avail, k.gate, k.ogate, w.yhat, w.syy, w.pxy,
            w.idx, w.lsu, w.dinv, w.white, w.kg, w.zbuf, w.q3, w.su,
        )  # fmt: skip
    w.pose3[0] = x[0]
    w.pose3[1] = x[1]
    w.pose3[2] = x[2] if k.dof == 3 else k.th_fix
    predict_m(w.pose3, m, w.h0, w.jac, w.outside, w.wsk)
    return ekf_nominal(x, p, k.dof, k.nx, v, w.inv_var, w.var, w.avail, k.gate, k.ogate, w.h0, w.jac, w.q3)


@njit(cache=True, inline="always")
def _moments(mode, m, mx, my, st, k, w):
    """The filter's predicted readings and covariances at ``w.x`` (linearized at ``w.xl``)."""
    if mode == MODE_UKF:
        ukf_sigma_poses(w.x, w.p, k.dof, k.nx, k.wts[0], k.th_fix, k.permute, w.lc, w.pt, w.lt, w.sp)
        sigma_readings(w.sp, 2 * k.dof + 1, k.na, m, mx, my, w)
        ukf_moments(w.x, k.dof, k.na, k.nx, k.wts, False, m[3], w)
    else:
        ekf_moments(w.x, w.p, k.dof, k.na, k.nx, st, m, mx, my, w.xl, w)


@njit(cache=True)
def _hypotheses(mode, v, dt, n_avail, n_keep, nis_fast, m, mx, my, st, k, w):
    """The local update's hypotheses in turn: nominal (with gains; without, tried already by
    :func:`_nominal`), outlier channels (dropped, worst first), a maneuver (all channels,
    velocity prior added).  Both filters iterate the latter two on the EKF's linearization
    (Gauss-Newton on the posterior, an iterated EKF): a maneuver moves the pose by more
    than one linearization holds, and after a spike the prior is off by more than one
    pass of the UKF's sigma points undoes.  Not inlined: rare, and the loop stays small.

    Returns (accepted, NIS, sum r^2 of the posterior or -1, channels, passes); where none
    is accepted the prediction is restored.
    """
    x = w.x
    p = w.p
    nx = k.nx
    n_ch = v.shape[0]
    _copy_state(x, p, w.x0, w.p0, nx)
    res_ss = -1.0
    accepted = False
    nu = 0
    nis = np.inf
    nis0 = nis_fast
    iters = 1 if k.na == 0 else 0
    for hyp in range(1 if k.na == 0 else 0, 3):
        for c in range(n_ch):
            w.use[c] = w.avail[c]
        n_use = n_avail
        _copy_state(w.x0, w.p0, x, p, nx)
        for r in range(nx):
            w.xl[r] = w.x0[r]
        if hyp == 2:
            maneuver(p, k.dof, k.iv, dt)
        for r in range(nx):
            for c in range(nx):
                w.pm[r, c] = p[r, c]
        hmode = mode if hyp == 0 else MODE_EKF
        n_lin = MAX_IEKF if hyp > 0 else 1
        zmax = np.inf
        for it in range(n_lin):
            if it > 0:
                _copy_state(w.x0, w.pm, x, p, nx)
            _moments(hmode, m, mx, my, st, k, w)
            n_min = n_keep if hyp == 1 and it == 0 else n_ch
            nu, nis, zmax = innovation(v, n_use, n_min, k.gate, k.ogate, w)
            iters += 1
            if hyp == 0:
                nis0 = nis
            n_use = nu
            apply_gain(hmode, x, p, nx, k.nm, nu, w)
            step = 0.0
            for q in range(k.nm):
                step = max(step, abs(x[q] - w.xl[q]))
                w.xl[q] = x[q]
            if step < k.tol:
                break
        if not (nis <= k.gate * nu and zmax <= k.ogate):
            continue
        if hyp == 0:
            accepted = True
            break
        # the posterior must explain the readings as the noise does
        chi2, zpost, res_ss = posterior(x, k.dof, k.na, st, m, mx, my, v, w)
        if chi2 <= k.gate * max(nu - k.dof, 1) and zpost <= k.ogate:
            accepted = True
            break
        res_ss = -1.0
    if not accepted:
        _copy_state(w.x0, w.p0, x, p, nx)
    return accepted, (nis if accepted else nis0), res_ss, nu, iters


@njit(cache=True, inline="always")
def _fix_center(fix, lock, st, k, mx, my, m, w):
    """Where a global fix searches (the start hint, or the prediction: its period count)
    and the model it uses (with gains, at the gains estimated so far; 1 at the start)."""
    x = w.x
    cx = st[C.S_START_X] if fix == 1 else x[0]
    cy = st[C.S_START_Y] if fix == 1 else x[1]
    if k.na == 2:
        ga = x[k.dof] if lock else 1.0
        gb = x[k.dof + 1] if lock else 1.0
        for q in range(w.coef_g.size):
            w.coef_g.flat[q] = ga * mx[2].flat[q] + gb * my[2].flat[q]
    mg = (m[0], m[1], w.coef_g, m[3], m[4], m[5], m[6], m[7], m[8], m[9], m[10], m[11], m[12])
    return cx, cy, mg


@njit(cache=True, inline="always")
def _fix_into_state(fix, var_pos, unc, k, w, events):
    """A good fix becomes the state: the start, a pose measurement (the velocity follows), or
    the pose after a lost lock.  Returns the period-uncertain flag (sticky)."""
    x = w.x
    p = w.p
    if fix == 1:
        start_state(x, p, k.dof, k.na, w.pose, w.cov)
    elif fix == 2:
        pose_measurement(x, p, k.nx, k.dof, w)
    else:
        reset_pose(x, p, k.nx, k.dof, k.na, w.pose, w.cov)
    repair_cov(p, k.nx, w.lp)
    if fix > 1 and var_pos > k.period_var and not unc:
        unc = True  # from here on: the motion could not bridge the gap
        events[C.E_UNCERTAIN] += 1
    return unc


@njit(cache=True, inline="always")
def _finish(o, flags, valid, lock, fix_pose, unc, var_pos, iters, k, w, events):
    """Flags, the state (or a failed first fix) and the counts of a sample; a state that is
    not finite cannot be carried: start again.  Returns (lock, whether it was dropped)."""
    for s_ in range(w.outside.shape[0]):
        if w.outside[s_]:
            flags |= C.F_OUTSIDE_MAP
    if flags & C.F_OUTSIDE_MAP:
        events[C.E_OUTSIDE] += 1
    dropped = False
    if lock:
        for r in range(k.nx):
            if not (np.isfinite(w.x[r]) and np.isfinite(w.p[r, r])):
                lock = False
        if not lock:
            valid = False
            dropped = True
            events[C.E_LOST] += 1
    if lock:
        write_state(o, w.x, w.p, k.dof, k.na, k.th_fix)
        if var_pos > k.period_var and not valid:
            flags |= C.F_PERIOD_UNCERTAIN
    elif fix_pose:  # no lock yet: show the failed fix, not valid
        o[C.O_X] = w.pose[0]
        o[C.O_Y] = w.pose[1]
        o[C.O_TH] = w.pose[2]
    if unc:
        flags |= C.F_PERIOD_UNCERTAIN
    o[C.O_ITER] = iters
    o[C.O_VALID] = 1.0 if valid else 0.0
    o[C.O_FLAGS] = flags
    if not valid:
        events[C.E_INVALID] += 1
    return lock, dropped


@njit(cache=True, inline="always")
def _count_rejected(rejected, w):
    """Count the available channels an update left out: whether there were any."""
    any_ = False
    for c in range(w.avail.shape[0]):
        if w.avail[c] and not w.use[c]:
            rejected[c] += 1
            any_ = True
    return any_


@njit(cache=True, inline="always")
def _lose_lock(lost, k, w, events):
    """The lock is lost (counted once): the motion is unknown from here, so the last pose is
    held rather than coasted on the velocity (a platen that leaves and comes back would
    otherwise be looked for metres away).  Returns True (lost)."""
    if not lost:
        events[C.E_LOST] += 1
        for q in range(k.dof):
            w.x[k.iv + q] = 0.0
    return True


@njit(cache=True, inline="always")
def _used_rms(v, n_use, w):
    """RMS residual of the channels in use against the readings ``w.h0`` predicts."""
    ss = 0.0
    for c in range(v.shape[0]):
        if w.use[c]:
            ss += (v[c] - w.h0[c]) ** 2
    return np.sqrt(ss / max(n_use, 1))


@njit(cache=True, nogil=True)  # pieces of a log solve on threads (magpipe.parallel)
def kf_track(mode, t, readings, inv_var_in, m, mx, my, st, carry, out, rejected, events, work):
    """Filter a batch of samples (EKF or UKF by ``mode``); fills ``out``, updates ``carry``.

    ``mx``, ``my`` are the model's X and Y parts (:func:`.kalman.amplitude_arrays`) when
    ``st[S_EST_AMP] > 0``, else anything of the model's type (unused); ``work`` is a
    :func:`.kf_work.kf_work` set.

    Per sample: predict; with too few readings stop there (``F_PREDICTED``, not valid).
    Where the prediction is too uncertain for a local update (position std over
    pitch/20, after a gap), fix the sample globally around the prediction and use the
    fix as a measurement of the pose.  Otherwise update locally, trying in turn:

    1. all channels, accepted when the NIS is within ``S_RES_GATE`` per channel (a
       chi-square bound) and every normalized innovation within ``S_OUTLIER_GATE``
       (:mod:`magpipe.solvers.kf_nominal` without gains);
    2. outliers: channels dropped worst first (a few at most, ``F_REJECTED``);
    3. a maneuver: all channels, the velocity as uncertain as at a fix (a reversal in
       one sample, say); the EKF iterates this update (an iterated EKF).

    2 and 3 are accepted only where the posterior explains the readings as the noise
    does.  Where none is, the prediction stands (not valid, ``F_PREDICTED``); after
    ``S_LOST_SAMPLES`` such samples in a row the lock is lost (``E_LOST``) and the
    sample fixed globally around the prediction, which keeps the period count
    (``F_PERIOD_UNCERTAIN`` where the position std then exceeds pitch/4).  A fix that
    explains nothing either is retried every ``S_LOST_SAMPLES`` samples.

    ``O_ITER`` counts the measurement passes (sigma-point passes or linearizations) of
    a local update, the Gauss-Newton iterations of a fix; ``O_NIS`` is the NIS of the
    accepted update (of the nominal one where none was), a fix's chi-square; ``O_RES``
    the rms residual of the posterior (linearized about the prediction for update 1).
    """
    # borrowed (see borrow.py): the caller holds m, mx, my, readings, out and work
    w = borrow_all(work)
    m = borrow_model(m)
    mx = borrow_model(mx)
    my = borrow_model(my)
    readings_b = borrow(readings)
    out_b = borrow(out)
    k = kf_constants(st, m)
    x = w.x
    p = w.p
    _start_batch(inv_var_in, carry, w)
    lock = carry[K_LOCK] > 0
    lost = carry[K_LOST] > 0
    unc = carry[K_UNC] > 0
    t_state = carry[K_T]
    bad = int(carry[K_BAD])
    for i in range(readings.shape[0]):
        v = readings_b[i]
        o = out_b[i]
        n_avail = _select(v, o, w)
        var_pos = np.inf  # the largest position variance, mm^2
        dt = 0.0
        if lock:
            dt = max(t[i] - t_state, 0.0)
            cv_predict(x, p, k.dof, k.na, k.nx, dt, k.q_lin, k.q_ang, k.amp_var)
            t_state = t[i]
            var_pos = pose_var(p, k.dof)
        if k.out_noise:
            _outside_noise(lock, st, m, inv_var_in, k, w)
        if n_avail < k.min_ch:
            _predict_only(o, lock, var_pos, k, w, events)
            continue
        # 0 local update, 1 start, 2 prediction too uncertain for a local update, 3 lost lock
        fix = 0 if lock and var_pos <= (LOCAL_FRAC * k.pitch) ** 2 else (2 if lock else 1)
        flags = 0
        valid = False
        iters = 1
        fast = False
        nis_fast = np.inf
        if fix == 0 and k.na == 0:
            fast, nis_fast, res_ss, nu, repair = _nominal(mode, v, m, k, w)
            if fast:
                if repair:
                    repair_cov(p, k.nx, w.lp)
                if mode == MODE_UKF and var_pos > RELIN_VAR_RATIO * pose_var(p, k.dof):
                    fast, nis_fast, res_ss, nu, repair = _relinearize(v, m, k, w)
                    if repair:
                        repair_cov(p, k.nx, w.lp)
            if fast:
                o[C.O_NIS] = nis_fast
                o[C.O_RES] = np.sqrt(res_ss / nu)
                valid = True
                bad = 0
        if fix == 0 and not fast:
            n_keep = max(k.min_ch, n_avail - max_drop(n_avail, k.dof))
            valid, nis, res_ss, nu, iters = _hypotheses(
                mode, v, dt, n_avail, n_keep, nis_fast, m, mx, my, st, k, w
            )
            o[C.O_NIS] = nis
            if valid:
                bad = 0
                if _count_rejected(rejected, w):
                    flags |= C.F_REJECTED
                if res_ss < 0.0:
                    res_ss = linear_posterior_ss(mode, v, k.nm, nu, w)
                o[C.O_RES] = np.sqrt(res_ss / nu)
            else:
                # the prediction stands; lost lock after lost_n such samples in a row
                bad += 1
                flags |= C.F_PREDICTED
                if bad >= k.lost_n:
                    fix = 3
                    lost = _lose_lock(lost, k, w, events)
        elif fix > 0 and 0 < bad < k.lost_n:
            fix = 0  # a global fix failed a moment ago: retry every lost_n samples
            bad += 1
            flags |= C.F_PREDICTED
        fix_pose = False
        if fix > 0:
            for c in range(v.shape[0]):
                w.use[c] = w.avail[c]
            cx, cy, mg = _fix_center(fix, lock, st, k, mx, my, m, w)
            decide = max(0.05 * k.pitch, 2.0 * np.sqrt(var_pos)) if fix > 1 else 0.05 * k.pitch
            cost, amb, iters, n_use, n_drop = global_fix(v, n_avail, cx, cy, st, mg, w, decide)
            if fix > 1:
                events[C.E_REACQUIRED] += 1
            flags |= C.F_ACQUIRED
            if amb:
                flags |= C.F_AMBIGUOUS
                events[C.E_AMBIGUOUS] += 1
            o[C.O_RES] = _used_rms(v, n_use, w)
            o[C.O_NIS] = cost
            valid = np.isfinite(cost) and cost / max(n_use - k.dof, 1) <= k.gate
            # the first fix starts the filter even where it misfits (the covariance says so;
            # with gains the misfit may be the field's amplitude, which the filter learns)
            if valid or (fix == 1 and np.isfinite(cost)):
                if n_drop > 0:
                    flags |= C.F_REJECTED
                    _count_rejected(rejected, w)
                if fix == 1:
                    t_state = t[i]
                unc = _fix_into_state(fix, var_pos, unc, k, w, events)
                lock = True
                lost = False
                bad = 0
            else:
                # readings no pose explains: keep the prediction, retry in lost_n samples
                bad = 1
                fix_pose = not lock
        lock, dropped = _finish(o, flags, valid, lock, fix_pose, unc, var_pos, iters, k, w, events)
        if dropped:
            bad = 0
    _end_batch(carry, lock, t_state, bad, lost, unc, w)
