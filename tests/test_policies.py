"""The Gaussian MLP policy (memgps.policies.gaussian) and the policy
linearization (memgps.algorithms.policy_linearization), against oracles."""

import numpy as np
import pytest
from scipy.optimize import minimize
from conftest import assert_one_adam_step_scales_with_the_step_size, one_fit_update

from memgps.algorithms.config import PolicyPriorConfig
from memgps.algorithms.policy_linearization import PolicyLinearization
from memgps.policies import GaussianMLPPolicy, PolicyConfig
from memgps.policies.gaussian import normalize_weights


def regression_problem(seed=0, K=400, dO=5, dU=3):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(K, dO))
    W = rng.normal(size=(dO, dU))
    target = np.tanh(obs @ W) + 0.05 * rng.normal(size=(K, dU))
    A = rng.normal(size=(K, dU, dU))
    precision = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(dU)
    weights = rng.uniform(0.1, 3.0, size=K)
    return obs, target, precision, weights


def test_closed_form_variance_is_the_minimizer_of_its_objective():
    obs, target, precision, weights = regression_problem()
    policy = GaussianMLPPolicy(5, 3, 0, PolicyConfig(hidden_sizes=(8,), train_iterations=1))
    ent_reg = 0.05
    policy.fit(obs, target, precision, weights, ent_reg=ent_reg)
    w = normalize_weights(weights)
    diag = np.einsum("kii->ki", precision)
    K = len(w)

    def objective(log_var):
        var = np.exp(log_var)
        return np.sum(w * (0.5 * diag @ var - 0.5 * log_var.sum())) + K * ent_reg * var.sum()

    best = minimize(objective, np.zeros(3), method="BFGS", options={"gtol": 1e-10})
    np.testing.assert_allclose(policy.variance, np.exp(best.x), rtol=1e-5)


def test_normalize_weights():
    rng = np.random.default_rng(1)
    w = rng.uniform(0.0, 1.0, size=1000) ** 4
    out = normalize_weights(w)
    assert np.all(out >= 0) and out.max() <= 2.0 + 1e-12  # clipped at twice the median
    np.testing.assert_allclose(normalize_weights(123.0 * w), out)  # scale-free
    big = (w * len(w) / w.sum()) > 1e-2
    assert np.median(out[big]) == pytest.approx(1.0)  # the median of the non-negligible ones becomes 1
    order = np.argsort(w)
    assert np.all(np.diff(out[order]) >= -1e-15)  # order kept
    np.testing.assert_array_equal(normalize_weights(np.zeros(4)), np.ones(4))
    with pytest.raises(ValueError, match="non-negative"):
        normalize_weights(np.array([1.0, -1.0]))


def test_memory_inputs_are_scaled_not_standardized():
    rng = np.random.default_rng(2)
    K, dO, dH, dU = 300, 3, 2, 2
    phys = 5.0 + 3.0 * rng.normal(size=(K, dO))
    memory = 1e-4 * rng.normal(size=(K, dH))  # nearly constant, as early in training
    obs = np.concatenate([phys, memory], axis=1)
    policy = GaussianMLPPolicy(dO + dH, dU + dH, dH, PolicyConfig(hidden_sizes=(8,), train_iterations=1,
                                                                   memory_input_scale=2.5))
    policy.fit(obs, rng.normal(size=(K, dU + dH)), np.broadcast_to(np.eye(dU + dH), (K, dU + dH, dU + dH)),
               np.ones(K))
    normalized = policy._normalize(obs)
    np.testing.assert_allclose(normalized[:, :dO].mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(normalized[:, :dO].std(axis=0), 1.0, rtol=1e-12)
    np.testing.assert_allclose(normalized[:, dO:], 2.5 * memory)  # not blown up to unit variance
    shift, scale = policy.obs_shift.copy(), policy.obs_scale.copy()
    policy.fit(obs + 10.0, rng.normal(size=(K, dU + dH)), np.broadcast_to(np.eye(dU + dH), (K, dU + dH, dU + dH)),
               np.ones(K))
    np.testing.assert_array_equal(policy.obs_shift, shift)  # frozen at the first call
    np.testing.assert_array_equal(policy.obs_scale, scale)


def test_training_lowers_the_weighted_loss_it_reports():
    obs, target, precision, weights = regression_problem(3)
    policy = GaussianMLPPolicy(5, 3, 0, PolicyConfig(hidden_sizes=(16,), train_iterations=200, batch_size=64))
    report = policy.fit(obs, target, precision, weights)
    assert report.loss_end < 0.5 * report.loss_start
    w = normalize_weights(weights)
    d = policy.mean(obs) - target
    loss = 0.5 * np.mean(w * np.einsum("ki,kij,kj->k", d, precision, d))
    assert report.loss_end == pytest.approx(loss, rel=1e-9)  # the report is the documented objective
    again = policy.fit(obs, target, precision, weights)
    assert again.loss_start == pytest.approx(report.loss_end, rel=1e-9)  # warm-started, not re-initialized
    assert again.loss_end <= again.loss_start


@pytest.mark.parametrize("bad", ["shape", "nan", "negative"])
def test_training_rejects_bad_rows(bad):
    obs, target, precision, weights = regression_problem(4, K=10)
    policy = GaussianMLPPolicy(5, 3, 0, PolicyConfig(hidden_sizes=(4,), train_iterations=1))
    if bad == "shape":
        target, match = target[:, :2], "target_mean has shape"
    elif bad == "nan":
        obs[3, 1], match = np.nan, "obs has non-finite entries"
    else:
        weights[0], match = -1.0, "non-negative"
    with pytest.raises(ValueError, match=match):
        policy.fit(obs, target, precision, weights)


def test_linearization_recovers_a_known_linear_policy():
    rng = np.random.default_rng(5)
    N, T, dX, dU = 30, 6, 4, 2
    K_true = rng.normal(size=(dU, dX))
    k_true = rng.normal(size=dU)
    var = np.array([0.2, 0.05])

    def mean(o):
        return o @ K_true.T + k_true

    X = rng.normal(size=(N, T, dX))
    lin = PolicyLinearization(PolicyPriorConfig(min_samples_per_cluster=20), seed=0)
    lin.add_samples(X, X)  # the policy observes the state here
    fitted = lin.fit(X, mean, var, mean(X))
    np.testing.assert_allclose(fitted.K, np.broadcast_to(K_true, (T, dU, dX)), atol=1e-4)
    np.testing.assert_allclose(fitted.k, np.broadcast_to(k_true, (T, dU)), atol=1e-4)
    # No residual around a linear policy: the covariance is the network's own.
    np.testing.assert_allclose(fitted.covar, np.broadcast_to(np.diag(var), (T, dU, dU)), atol=1e-4)


def test_linearization_add_mode_keeps_a_buffer():
    rng = np.random.default_rng(6)
    lin = PolicyLinearization(PolicyPriorConfig(mode="add", max_trajectories=7), seed=0)
    for _ in range(3):
        X = rng.normal(size=(4, 5, 3))
        lin.add_samples(X, X)
    assert lin._states.shape[0] == 7 and np.array_equal(lin._states[-4:], X)
    fitted = lin.fit(X, lambda o: 2.0 * o[..., :2], np.array([0.1, 0.1]), 2.0 * X[..., :2])
    np.testing.assert_allclose(fitted.K[:, :, :2], np.broadcast_to(2.0 * np.eye(2), (5, 2, 2)), atol=1e-4)


def test_fit_takes_adams_step_size_for_the_call():
    rows = regression_problem(4)
    config = PolicyConfig(hidden_sizes=(8,), train_iterations=1, batch_size=0, learning_rate=1e-3)

    def make():
        return GaussianMLPPolicy(5, 3, 0, config, seed=7)

    full = assert_one_adam_step_scales_with_the_step_size(make, rows)
    np.testing.assert_array_equal(one_fit_update(make, rows, learning_rate=1e-3), full)  # None is the config's step size


def test_learning_rate_decay_is_log_linear_and_checked():
    config = PolicyConfig(learning_rate=1e-3, learning_rate_decay=0.1)
    progress = np.linspace(0.0, 1.0, 7)
    np.testing.assert_allclose([config.learning_rate_at(p) for p in progress], 1e-3 * 0.1**progress, rtol=1e-12)
    assert PolicyConfig().learning_rate_at(1.0) == PolicyConfig().learning_rate  # the library default: constant
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=r"learning_rate_decay must be in \(0, 1\]"):
            PolicyConfig(learning_rate_decay=bad)
