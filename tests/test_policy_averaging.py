"""The delivered policy: a bias-corrected exponential moving average of the
trained network's weights over BADMM iterations."""

import numpy as np
import pytest

from memgps.algorithms.badmm import BADMMAlgorithm
from memgps.algorithms.config import BADMMConfig
from memgps.policies import GaussianMLPPolicy, PolicyConfig


class _Shell(BADMMAlgorithm):
    """Only the averaging state of the algorithm (no task, no teachers)."""

    def __init__(self, policy, beta):
        self.policy = policy
        self.config = BADMMConfig(policy_averaging=beta)
        self.delivered_policy = policy.clone() if beta > 0 else policy
        self._average_mass = 0.0


@pytest.mark.parametrize("beta", [0.5, 0.7])
def test_delivered_policy_is_the_normalized_weighted_average(beta):
    rng = np.random.default_rng(0)
    policy = GaussianMLPPolicy(3, 2, 0, PolicyConfig(hidden_sizes=(4,)), seed=1)
    alg = _Shell(policy, beta)
    history = []
    for _ in range(6):
        policy.set_parameters([rng.normal(size=p.shape) for p in policy.get_parameters()])
        policy.variance = rng.uniform(0.1, 1.0, size=2)
        history.append(policy.get_parameters())
        alg.update_delivered_policy()
        k = len(history)
        w = beta ** np.arange(k - 1, -1, -1)
        expected = [sum(wj * h[i] for wj, h in zip(w, history)) / w.sum() for i in range(len(history[0]))]
        for got, want in zip(alg.delivered_policy.get_parameters(), expected):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(alg.delivered_policy.variance, policy.variance)
    assert alg.delivered_policy is not policy


def test_no_averaging_delivers_the_trained_network():
    policy = GaussianMLPPolicy(3, 2, 0, PolicyConfig(hidden_sizes=(4,)), seed=1)
    alg = _Shell(policy, 0.0)
    alg.update_delivered_policy()
    assert alg.delivered_policy is policy


def test_clone_is_independent():
    policy = GaussianMLPPolicy(3, 2, 1, PolicyConfig(hidden_sizes=(4,)), seed=1)
    other = policy.clone()
    obs = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(other.mean(obs), policy.mean(obs))
    other.set_parameters([p + 1.0 for p in other.get_parameters()])
    assert not np.allclose(other.mean(obs), policy.mean(obs))
