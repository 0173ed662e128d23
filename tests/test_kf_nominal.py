"""The filters' nominal update against the textbook Kalman update written out in numpy."""

import numpy as np
import pytest

from magpipe.solvers.kf_nominal import deleted_z2, ekf_nominal, ukf_nominal
from magpipe.solvers.kf_state import NX_MAX

N_CH = 6


def _case(dof, seed):
    rng = np.random.default_rng(seed)
    nx = 2 * dof
    a = rng.normal(size=(nx, nx)) * np.r_[np.full(dof, 0.01), np.full(dof, 3.0)][:, None]
    p = np.zeros((NX_MAX, NX_MAX))
    p[:nx, :nx] = a @ a.T + np.diag(np.r_[np.full(dof, 1e-5), np.full(dof, 1.0)])
    x = np.zeros(NX_MAX)
    x[:nx] = rng.normal(size=nx)
    sigma = rng.uniform(0.5e-3, 2e-3, N_CH)
    h = rng.normal(scale=0.05, size=(N_CH, dof))  # V per mm (and per rad)
    nu = rng.normal(size=N_CH) * np.sqrt(np.einsum("ci,ij,cj->c", h, p[:dof, :dof], h) + sigma**2)
    return x, p, nx, sigma, h, nu


def _reference(x, p, nx, sigma, pxy, syy, nu):
    s = syy + np.diag(sigma**2)
    k = pxy @ np.linalg.inv(s)
    x_post = x[:nx] + k @ nu
    p_post = p[:nx, :nx] - k @ s @ k.T
    nis = nu @ np.linalg.solve(s, nu)
    return x_post, p_post, nis


@pytest.mark.parametrize("dof", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ekf_information_form_equals_covariance_form(dof, seed):
    x, p, nx, sigma, h, nu = _case(dof, seed)
    hp = np.zeros((nx, N_CH))
    hp[:dof] = h.T
    pxy = p[:nx, :nx] @ hp
    syy = hp.T @ p[:nx, :nx] @ hp
    x_ref, p_ref, nis_ref = _reference(x, p, nx, sigma, pxy, syy, nu)
    jac = np.zeros((N_CH, 3))
    jac[:, :dof] = h
    h0 = np.zeros(N_CH)
    v = nu.copy()  # readings = h0 + nu
    q3 = np.zeros((NX_MAX, 6))
    ok, nis, ss, n_used, repair = ekf_nominal(
        x, p, dof, nx, v, 1 / sigma**2, sigma**2, np.ones(N_CH, bool), 1e9, 1e9, h0, jac, q3
    )
    assert ok and n_used == N_CH and not repair
    np.testing.assert_allclose(x[:nx], x_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p[:nx, :nx], p_ref, rtol=1e-7, atol=1e-9 * np.abs(p_ref).max())
    assert nis == pytest.approx(nis_ref, rel=1e-8)
    dpose = x_ref[:dof] - _case(dof, seed)[0][:dof]
    assert ss == pytest.approx(np.sum((nu - h @ dpose) ** 2), rel=1e-8)


@pytest.mark.parametrize("dof", [2, 3])
def test_ukf_nominal_equals_covariance_form(dof):
    x, p, nx, sigma, h, nu = _case(dof, 7)
    rng = np.random.default_rng(8)
    lc = np.zeros((NX_MAX, NX_MAX))
    lc[:nx, :nx] = np.linalg.cholesky(p[:nx, :nx])
    dy = np.zeros((NX_MAX, N_CH))
    dy[:dof] = np.linalg.solve(lc[:dof, :dof], p[:dof, :dof] @ h.T)  # Pxy = lc[:, :dof] dy
    b = rng.normal(scale=1e-3, size=(N_CH, N_CH))
    syy = h @ p[:dof, :dof] @ h.T + b @ b.T * 1e-2
    pxy = lc[:nx, :dof] @ dy[:dof]
    x_ref, p_ref, nis_ref = _reference(x, p, nx, sigma, pxy, syy, nu)
    s = syy + np.diag(sigma**2)
    z = np.zeros(N_CH)
    ok, nis, ss, n_used, _ = ukf_nominal(
        x, p, nx, dof, lc, nu.copy(), sigma**2, np.ones(N_CH, bool), 1e9, 1e9, np.zeros(N_CH), syy, dy,
        np.zeros(N_CH, np.int64), np.zeros((N_CH, N_CH)), np.zeros(N_CH), np.zeros(N_CH),
        np.zeros((NX_MAX, N_CH)), z, np.zeros((NX_MAX, 6)), np.zeros((N_CH, N_CH)),
    )  # fmt: skip
    assert ok and n_used == N_CH
    np.testing.assert_allclose(x[:nx], x_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p[:nx, :nx], p_ref, rtol=1e-7, atol=1e-9 * np.abs(p_ref).max())
    assert nis == pytest.approx(nis_ref, rel=1e-8)
    assert ss == pytest.approx(np.sum((sigma**2 * np.linalg.solve(s, nu)) ** 2), rel=1e-8)


def test_nominal_updates_reject_outliers_and_leave_the_state():
    dof = 2
    x, p, nx, sigma, h, nu = _case(dof, 3)
    nu[4] += 50 * sigma[4]  # one channel far outside its innovation's spread
    jac = np.zeros((N_CH, 3))
    jac[:, :dof] = h
    x0, p0 = x.copy(), p.copy()
    ok, nis, *_ = ekf_nominal(
        x, p, dof, nx, nu, 1 / sigma**2, sigma**2, np.ones(N_CH, bool), 1e9, 8.0, np.zeros(N_CH), jac,
        np.zeros((NX_MAX, 6)),
    )  # fmt: skip
    assert not ok and nis > 100
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(p, p0)
    # the NIS gate alone (no single outlier test) rejects it too
    ok, *_ = ekf_nominal(
        x, p, dof, nx, nu, 1 / sigma**2, sigma**2, np.ones(N_CH, bool), 3.0, 1e9, np.zeros(N_CH), jac,
        np.zeros((NX_MAX, 6)),
    )  # fmt: skip
    assert not ok
    np.testing.assert_array_equal(p, p0)


def _loo_z(s, nu):
    """The leave-one-out innovations written out: channel c against the prediction
    conditioned on the other channels, over its conditional deviation."""
    z = np.empty(nu.size)
    for c in range(nu.size):
        o = np.delete(np.arange(nu.size), c)
        mean = s[c, o] @ np.linalg.solve(s[np.ix_(o, o)], nu[o])
        var = s[c, c] - s[c, o] @ np.linalg.solve(s[np.ix_(o, o)], s[o, c])
        z[c] = (nu[c] - mean) / np.sqrt(var)
    return z


@pytest.mark.parametrize("dof", [2, 3])
def test_a_spike_the_prior_spread_admits_is_caught_by_the_other_channels(dof):
    """A wide prior (H P H^T >> R): a 50-sigma spike is under 8 sigma of S_cc, but the
    other channels pin the pose; both nominal updates reject it, and deleted_z2 is the
    leave-one-out innovation computed independently."""
    x, p, nx, sigma, h, _ = _case(dof, 4)
    p[:dof, :dof] *= 1e4  # the pose known to a few mm only
    s = h @ p[:dof, :dof] @ h.T + np.diag(sigma**2)
    rng = np.random.default_rng(9)
    nu = h @ rng.multivariate_normal(np.zeros(dof), p[:dof, :dof]) + rng.normal(size=N_CH) * sigma
    assert np.abs(_loo_z(s, nu)).max() < 8.0
    nu[4] += 50 * sigma[4]
    assert abs(nu[4]) / np.sqrt(s[4, 4]) < 8.0  # the prior's gate alone admits it
    z = _loo_z(s, nu)
    assert np.argmax(np.abs(z)) == 4 and abs(z[4]) > 8.0
    lsu = np.linalg.cholesky(s)
    white = np.linalg.solve(lsu, nu)
    z2, best = deleted_z2(white, N_CH, lsu, 1 / np.diag(lsu), np.zeros(N_CH), np.zeros((N_CH, N_CH)))
    assert best == 4 and z2 == pytest.approx(z[4] ** 2, rel=1e-9)
    jac = np.zeros((N_CH, 3))
    jac[:, :dof] = h
    for spiked, want in ((nu, False), (nu - 50 * sigma[4] * np.eye(N_CH)[4], True)):
        xe, pe = x.copy(), p.copy()
        ok, *_ = ekf_nominal(
            xe, pe, dof, nx, spiked.copy(), 1 / sigma**2, sigma**2, np.ones(N_CH, bool), 1e9, 8.0,
            np.zeros(N_CH), jac, np.zeros((NX_MAX, 6)),
        )  # fmt: skip
        assert ok == want
        xu, pu = x.copy(), p.copy()
        lc = np.zeros((NX_MAX, NX_MAX))
        lc[:nx, :nx] = np.linalg.cholesky(pu[:nx, :nx])
        dy = np.zeros((NX_MAX, N_CH))
        dy[:dof] = np.linalg.solve(lc[:dof, :dof], pu[:dof, :dof] @ h.T)
        ok, *_ = ukf_nominal(
            xu, pu, nx, dof, lc, spiked.copy(), sigma**2, np.ones(N_CH, bool), 1e9, 8.0, np.zeros(N_CH),
            h @ pu[:dof, :dof] @ h.T, dy, np.zeros(N_CH, np.int64), np.zeros((N_CH, N_CH)), np.zeros(N_CH),
            np.zeros(N_CH), np.zeros((NX_MAX, N_CH)), np.zeros(N_CH), np.zeros((NX_MAX, 6)),
            np.zeros((N_CH, N_CH)),
        )  # fmt: skip
        assert ok == want
