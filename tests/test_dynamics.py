"""Dynamics fitting and the GMM prior against a known linear-Gaussian system."""

import numpy as np
import pytest

from memgps.core.dynamics import DynamicsPriorGMM, GMMPrior, fit_dynamics
from memgps.core.gmm import fit_gmm


def simulate(rng, A, Bm, f, noise_std, N, T, u_std=1.0):
    """Time-varying linear-Gaussian system driven by random actions."""
    dX, dU = Bm.shape[1:]
    X = np.zeros((N, T, dX))
    U = u_std * rng.normal(size=(N, T, dU))
    X[:, 0] = rng.normal(size=(N, dX))
    for t in range(T - 1):
        X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ Bm[t].T + f[t] + noise_std * rng.normal(size=(N, dX))
    return X, U


def random_tv_system(rng, dX, dU, T):
    A = np.eye(dX) + 0.05 * rng.normal(size=(T, dX, dX))
    Bm = 0.5 * rng.normal(size=(T, dX, dU))
    f = 0.1 * rng.normal(size=(T, dX))
    return A, Bm, f


def fit_error(dyn, A, Bm, f):
    F_true = np.concatenate([A, Bm], axis=2)[:-1]
    return np.linalg.norm(dyn.Fm[:-1] - F_true) / np.linalg.norm(F_true) + np.linalg.norm(
        dyn.fv[:-1] - f[:-1]
    ) / np.linalg.norm(f[:-1])


def test_fit_recovers_a_known_linear_gaussian_system():
    rng = np.random.default_rng(0)
    dX, dU, T, N = 4, 2, 12, 400
    A, Bm, f = random_tv_system(rng, dX, dU, T)
    noise = 0.01
    X, U = simulate(rng, A, Bm, f, noise, N, T)
    dyn = fit_dynamics(X, U)
    np.testing.assert_allclose(dyn.Fm[:-1], np.concatenate([A, Bm], axis=2)[:-1], atol=0.01)
    np.testing.assert_allclose(dyn.fv[:-1], f[:-1], atol=0.01)
    # The fitted noise covariance matches the true one.
    np.testing.assert_allclose(dyn.covar[:-1], noise**2 * np.broadcast_to(np.eye(dX), (T - 1, dX, dX)), atol=3e-5)
    assert np.all(dyn.Fm[-1] == 0)
    assert dyn.x0_mean.shape == (dX,) and dyn.x0_covar.shape == (dX, dX)


def test_gmm_prior_beats_plain_regression_with_few_samples():
    rng = np.random.default_rng(1)
    dX, dU, T = 6, 3, 20
    A, Bm, f = random_tv_system(rng, dX, dU, T)
    prior = DynamicsPriorGMM(max_trajectories=20, gmm=GMMPrior(min_samples_per_cluster=40, max_clusters=8, seed=0))
    for _ in range(4):  # history from the same system
        prior.update(*simulate(rng, A, Bm, f, 0.01, 5, T))
    X, U = simulate(rng, A, Bm, f, 0.01, 5, T)  # 5 samples < dX + dU = 9
    err_plain = fit_error(fit_dynamics(X, U), A, Bm, f)
    err_prior = fit_error(prior.fit(X, U), A, Bm, f)
    assert err_prior < 0.5 * err_plain, (err_prior, err_plain)


def test_prior_buffer_keeps_the_last_trajectories():
    rng = np.random.default_rng(2)
    A, Bm, f = random_tv_system(rng, 3, 1, 10)
    prior = DynamicsPriorGMM(max_trajectories=7, gmm=GMMPrior(min_samples_per_cluster=5, max_clusters=4))
    for _ in range(3):
        prior.update(*simulate(rng, A, Bm, f, 0.01, 5, 10))
    assert prior.num_trajectories == 7
    assert prior.gmm.gmm.num_clusters == 4


def test_gmm_separates_clusters_and_is_deterministic():
    rng = np.random.default_rng(3)
    centers = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    Z = np.concatenate([c + rng.normal(size=(200, 2)) for c in centers])
    g1 = fit_gmm(Z, 3, np.random.default_rng(7))
    g2 = fit_gmm(Z, 3, np.random.default_rng(7))
    np.testing.assert_array_equal(g1.means, g2.means)
    found = np.sort(np.round(g1.means).astype(int), axis=0)
    np.testing.assert_array_equal(found, np.sort(centers.astype(int), axis=0))
    np.testing.assert_allclose(g1.weights, 1 / 3, atol=0.02)
    # A warm start from the solution converges at once.
    g3 = fit_gmm(Z, 3, np.random.default_rng(0), warm_start=g1)
    assert g3.iterations <= 3


def test_gmm_moments_of_a_one_hot_weighting_are_that_cluster():
    rng = np.random.default_rng(4)
    Z = rng.normal(size=(300, 3))
    g = fit_gmm(Z, 3, rng)
    mu, Phi = g.moments(np.eye(3))
    np.testing.assert_allclose(mu, g.means)
    np.testing.assert_allclose(Phi, g.covars, atol=1e-12)


def test_nan_input_is_reported():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(4, 6, 3))
    U = rng.normal(size=(4, 6, 2))
    X[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match=r"X has non-finite entries \(first at index \(2, 3, 1\)"):
        fit_dynamics(X, U)
    with pytest.raises(ValueError, match="non-finite"):
        fit_gmm(np.full((10, 2), np.nan), 2, rng)
    with pytest.raises(ValueError, match="at least 2 samples"):
        fit_dynamics(X[:1], U[:1])


def test_clip_indefinite_mends_only_what_the_lqr_would_refuse():
    from memgps.core.dynamics import clip_indefinite

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    psd = Q @ np.diag([2.0, 1.0, 1e-3, 0.0]) @ Q.T
    roundoff = Q @ np.diag([2.0, 1.0, 1e-3, -1e-12]) @ Q.T  # within tolerance: kept bit for bit
    indefinite = Q @ np.diag([2.0, 1.0, 1e-3, -1e-5]) @ Q.T
    batch = np.stack([psd, roundoff, indefinite])
    out = clip_indefinite(batch)
    np.testing.assert_array_equal(out[:2], batch[:2])
    kept = batch[:2]
    assert clip_indefinite(kept) is kept
    np.testing.assert_allclose(out[2], Q @ np.diag([2.0, 1.0, 1e-3, 0.0]) @ Q.T, atol=1e-12)
    assert np.linalg.eigvalsh(out[2]).min() >= -1e-12
