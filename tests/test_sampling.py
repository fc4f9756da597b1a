"""Sampling on the memory-augmented system (memgps.sampling): the memory
bookkeeping ``h_{t+1} = h_t + a_t``, the memory noise, and the teachers' noise."""

import numpy as np
import pytest
from scipy import stats

from memgps.core.lingauss import LinearGaussianController
from memgps.core.memory import MEMORY_NOISE, MemoryLayout, pad_controller
from memgps.sampling import run_policy, sample_teachers
from memgps.tasks.nav2d import Nav2DTask


@pytest.fixture(scope="module")
def setup():
    task = Nav2DTask()
    layout = MemoryLayout(task.state_dim, task.obs_dim, task.action_dim, 3)
    teachers = LinearGaussianController.stack(
        [pad_controller(task.initial_controller(m), layout, 0.04) for m in range(task.num_conditions)]
    )
    return task, layout, teachers


def test_memory_follows_the_memory_actions(setup):
    task, layout, teachers = setup
    batch = sample_teachers(task, teachers, layout, 50, np.random.default_rng(0))
    H, A = batch.states[..., layout.h], batch.actions[..., layout.a]
    np.testing.assert_array_equal(H[:, :, 0], 0.0)  # h_0 = 0
    np.testing.assert_array_equal(batch.observations[..., task.obs_dim :], H)  # the policy reads the same h
    residual = H[:, :, 1:] - H[:, :, :-1] - A[:, :, :-1]  # the noise of each memory transition
    # Small against the writes (variance 0.04), and of the model's variance 1e-6.
    n = residual.size
    sample_var = residual.var()
    assert abs(residual.mean()) < 5 * np.sqrt(MEMORY_NOISE / n)
    lo, hi = stats.chi2.ppf([1e-6, 1 - 1e-6], n) / n * MEMORY_NOISE
    assert lo < sample_var < hi, (sample_var, lo, hi)
    # Independent across steps and dimensions: no correlation between neighbours.
    r = residual.reshape(-1, residual.shape[-1])
    assert abs(np.corrcoef(r[:-1, 0], r[1:, 0])[0, 1]) < 0.05
    assert abs(np.corrcoef(r[:, 0], r[:, 1])[0, 1]) < 0.05


def test_teacher_actions_are_the_linear_gaussian_controller(setup):
    task, layout, teachers = setup
    batch = sample_teachers(task, teachers, layout, 200, np.random.default_rng(1))
    mean = teachers.mean_actions(batch.states)
    noise = np.linalg.solve(teachers.chol[:, None], (batch.actions - mean)[..., None])[..., 0]  # L^-1 (u - mu)
    assert abs(noise.mean()) < 0.02 and abs(noise.var() - 1.0) < 0.03  # white unit noise, as configured
    np.testing.assert_array_equal(batch.states[:, :, 0, : task.state_dim],
                                  np.broadcast_to(np.tile(task.starts, 2)[:, None], (4, 200, 4)))  # [p; s] = [start; start]


def test_policy_rollouts_have_noise_free_memory(setup):
    task, layout, _ = setup
    W = np.random.default_rng(2).normal(size=(layout.aug_obs_dim, layout.aug_action_dim))

    def policy_mean(o):
        return 0.1 * np.tanh(o @ W)

    X, U, O, _ = run_policy(task, policy_mean, layout)
    H, A = X[..., layout.h], U[..., layout.a]
    np.testing.assert_array_equal(H[:, 1:], H[:, :-1] + A[:, :-1])  # exactly, no noise
    np.testing.assert_allclose(U, policy_mean(O))  # the policy saw [o; h] with that h


def test_without_memory_sampling_is_plain(setup):
    task, _, _ = setup
    layout = MemoryLayout(task.state_dim, task.obs_dim, task.action_dim, 0)
    teachers = LinearGaussianController.stack([task.initial_controller(m) for m in range(task.num_conditions)])
    batch = sample_teachers(task, teachers, layout, 3, np.random.default_rng(3))
    assert batch.states.shape == (4, 3, task.horizon, task.state_dim)
    assert batch.actions.shape == (4, 3, task.horizon, task.action_dim)
