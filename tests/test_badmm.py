"""Unit tests of BADMM (memgps.algorithms.badmm) against oracles: the
optimality of the policy targets, the direction of the dual step, the policy
KL against Monte Carlo, the nu update, the ent_reg schedule, the step rule."""

import dataclasses

import numpy as np
import pytest

from memgps.algorithms.badmm import policy_kl
from memgps.algorithms.local_models import evaluate_costs, laplace_cost, layout_for
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import adapt_step_multiplier
from memgps.algorithms.registry import get_method
from memgps.experiments.config import resolve
from memgps.sampling import sample_teachers
from memgps.tasks.registry import build_task


def make_algorithm(badmm=None, iterations=4, policy=None):
    cfg = resolve({"task": "nav2d", "method": "memory", "iterations": iterations,
                   "badmm": badmm or {}, "policy": {"train_iterations": 20, **(policy or {})}})
    task = build_task(cfg.task, cfg.task_options)
    layout = layout_for(task, cfg.memory_dim)
    algorithm = get_method(cfg.method).build(cfg, task, layout)
    return algorithm, task, layout


def samples_of(algorithm, task, layout, seed=0, n=5):
    return sample_teachers(task, algorithm.controllers, layout, n, np.random.default_rng(seed))


class FixedPolicy:
    """A stand-in network whose mean at the samples is a given table."""

    def __init__(self, table, variance):
        self.table, self.variance = table, variance

    def mean(self, obs):
        assert obs.shape[:-1] == self.table.shape[:-1]
        return self.table


# --------------------------------------------------------------------------- #
# Policy targets
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("mode", ["exact", "reference"])
def test_policy_targets_shift_the_teacher_mean_by_the_multipliers(mode):
    algorithm, task, layout = make_algorithm({"target_mean_correction": mode})
    samples = samples_of(algorithm, task, layout)
    rng = np.random.default_rng(1)
    algorithm.lam = rng.normal(size=algorithm.lam.shape)
    algorithm.nu = rng.uniform(0.01, 2.0, size=algorithm.nu.shape)
    teachers = algorithm.controllers
    M, N, T, _ = samples.states.shape
    targets = algorithm.policy_targets(samples, teachers)
    assert [a.shape[:3] for a in targets] == [(M, N, T)] * 4  # per sample trajectory
    obs, target, precision, weight = (np.reshape(a, (M * N * T,) + a.shape[3:]) for a in targets)
    for r in rng.choice(M * N * T, size=40, replace=False):
        m, n, t = np.unravel_index(r, (M, N, T))
        x = samples.states[m, n, t]
        mu_p = teachers.K[m, t] @ x + teachers.k[m, t]
        P, lam, nu = teachers.precision[m, t], algorithm.lam[m, t], algorithm.nu[m, t]
        np.testing.assert_array_equal(obs[r], samples.observations[m, n, t])
        np.testing.assert_allclose(precision[r], P)
        assert weight[r] == nu
        if mode == "exact":
            # The minimizer of nu KL(pi || p) + lam^T mu over the policy mean mu:
            # the gradient nu P (mu - mu_p) + lam vanishes at the target.
            np.testing.assert_allclose(nu * P @ (target[r] - mu_p) + lam, 0.0, atol=1e-9 * (1 + np.abs(lam).max()))
        else:
            np.testing.assert_allclose(target[r], mu_p - nu * np.linalg.solve(P, lam), rtol=1e-9, atol=1e-12)


def test_dual_step_pulls_the_teacher_and_the_policy_together():
    algorithm, task, layout = make_algorithm({"policy_dual_rate": 1.0, "init_policy_weight": 1.0})
    samples = samples_of(algorithm, task, layout)
    teachers = algorithm.controllers
    mu_p = teachers.mean_actions(samples.states)
    delta = np.zeros(mu_p.shape[-1])
    delta[:2] = [0.3, -0.2]  # the policy's velocity is off by delta: mu_pi = mu_p - delta
    algorithm.policy = FixedPolicy(mu_p - delta, np.full(mu_p.shape[-1], 0.05))
    cost, _ = evaluate_costs(task, samples, algorithm.memory_action_cost)
    dynamics = algorithm.dynamics_models.fit(samples)
    for m, lin in enumerate(algorithm.linearizations):
        lin.add_samples(samples.states[m], samples.observations[m])
    policy_lin = algorithm.linearize_policy(samples)
    without, _ = algorithm.optimize_teachers(cost, dynamics, teachers, policy_lin)

    algorithm.dual_step(samples, teachers, update_nu=False)
    # The policy's target moves beyond the teacher's mean, away from where the policy is ...
    _, target, _, _ = algorithm.policy_targets(samples, teachers)
    moved = (target.reshape(mu_p.shape) - mu_p) @ delta
    assert np.all(moved > 0)
    # ... and the teacher, re-optimized, moves towards the policy.
    with_lam, _ = algorithm.optimize_teachers(cost, dynamics, teachers, policy_lin)
    shift = with_lam.mean_actions(samples.states) - without.mean_actions(samples.states)
    towards_policy = -(shift @ delta).mean(axis=(1, 2))
    assert np.all(towards_policy > 0), towards_policy


# --------------------------------------------------------------------------- #
# Policy KL
# --------------------------------------------------------------------------- #
def test_policy_kl_matches_monte_carlo():
    rng = np.random.default_rng(3)
    M, N, T, dU, S = 2, 3, 4, 3, 20000
    A = rng.normal(size=(M, T, dU, dU))
    covar = A @ np.swapaxes(A, -1, -2) + 0.3 * np.eye(dU)
    teachers = LinearGaussianController.from_covariance(np.zeros((M, T, dU, 1)), np.zeros((M, T, dU)), covar)
    mu_p = rng.normal(size=(M, N, T, dU))
    mu_pi = mu_p + 0.5 * rng.normal(size=(M, N, T, dU))
    var = rng.uniform(0.3, 2.0, size=dU)
    kl = policy_kl(mu_p, teachers, mu_pi, var)
    assert kl.shape == (M, T)
    eps = rng.normal(size=(S, M, N, T, dU))
    u = mu_p + np.einsum("mtij,smntj->smnti", teachers.chol, eps)
    log_p = -0.5 * np.sum(eps**2, axis=-1) - np.log(np.diagonal(teachers.chol, axis1=-2, axis2=-1)).sum(-1)[:, None]
    log_pi = -0.5 * np.sum((u - mu_pi) ** 2 / var, axis=-1) - 0.5 * np.log(var).sum()
    ratio = (log_p - log_pi).mean(axis=2)  # (S, M, T): averaged over the samples n, as policy_kl
    estimate, stderr = ratio.mean(axis=0), ratio.std(axis=0) / np.sqrt(S)
    assert np.all(np.abs(estimate - kl) < 5 * stderr), (estimate, kl, stderr)


# --------------------------------------------------------------------------- #
# nu
# --------------------------------------------------------------------------- #
def test_exp_step_update_doubles_high_kl_steps_and_halves_low_ones():
    algorithm, _, _ = make_algorithm()
    c = algorithm.config
    kl = np.array([[0.0, 5.0, 5.0, 5.0, 5.0, 5.0], [1.0, 1.0, 1.0, 1.0, 1.0, 20.0]])
    algorithm.nu = np.full(kl.shape, 0.1)
    nu = algorithm._updated_nu(kl)
    for m in range(2):
        mean, std = kl[m].mean(), kl[m].std()
        for t in range(6):
            factor = 1.0
            if kl[m, t] < mean - c.exp_step_lower * std:
                factor = c.exp_step_decrease
            if kl[m, t] >= mean + c.exp_step_upper * std:
                factor = c.exp_step_increase
            assert nu[m, t] == pytest.approx(0.1 * factor)
    assert nu[0, 0] == pytest.approx(0.05) and nu[1, 5] == pytest.approx(0.2)  # the rule is not vacuous


def test_constant_kl_doubles_every_nu():
    # Degenerate case: zero spread over time, every step is ">= mean + 0.5 std".
    algorithm, _, _ = make_algorithm()
    algorithm.nu = np.full((4, 40), 0.1)
    for value in (0.3, 0.0):
        np.testing.assert_allclose(algorithm._updated_nu(np.full((4, 40), value)), 0.2)


def test_nu_is_floored_at_1e_12_and_capped():
    algorithm, task, layout = make_algorithm({"max_policy_weight": 1.0})
    kl = np.tile([0.0] + [5.0] * 39, (4, 1))
    algorithm.nu = np.full((4, 40), 1e-11)
    for _ in range(10):
        algorithm.nu = algorithm._updated_nu(kl)
    assert np.all(algorithm.nu[:, 0] == 1e-12)  # halved 10 times from 1e-11: floored, never 0
    algorithm.nu = np.full((4, 40), 0.3)
    for _ in range(5):
        algorithm.nu = algorithm._updated_nu(np.full((4, 40), 1.0))
    assert np.all(algorithm.nu == 1.0)
    # At the floor the target shift Sigma lambda / nu is huge but finite.
    algorithm.nu = np.full((4, 40), 1e-12)
    algorithm.lam = np.ones_like(algorithm.lam)
    _, target, _, _ = algorithm.policy_targets(samples_of(algorithm, task, layout), algorithm.controllers)
    assert np.all(np.isfinite(target)) and np.abs(target).max() > 1e9


def test_dual_gradient_update():
    algorithm, _, _ = make_algorithm(
        {"policy_weight_update": "dual_gradient", "policy_weight_step": 0.5, "max_policy_weight": 1e6}
    )
    algorithm.nu = np.full((4, 40), 0.1)
    kl = np.random.default_rng(0).uniform(0, 1, size=(4, 40))
    np.testing.assert_allclose(algorithm._updated_nu(kl), 0.1 + 0.5 * kl)
    assert np.all(algorithm._updated_nu(-np.ones((4, 40))) == 1e-12)  # never 0: targets divide by nu


# --------------------------------------------------------------------------- #
# ent_reg
# --------------------------------------------------------------------------- #
def schedule(values, iterations):
    algorithm, _, _ = make_algorithm({"ent_reg_schedule": list(values)}, iterations=iterations)
    out = []
    for i in range(iterations):
        algorithm.iteration_count = i
        out.append(algorithm.ent_reg())
    return np.array(out)


def test_ent_reg_schedule_is_log_linear_over_the_run():
    values = (1e-3, 1e-3, 1e-2, 1e-1)
    sched = schedule(values, 20)
    assert np.all(np.diff(sched) >= 0) and np.all((sched >= 1e-3 * (1 - 1e-12)) & (sched <= 1e-1 * (1 + 1e-12)))
    assert sched[-1] == pytest.approx(1e-1, rel=1e-12)
    a, b = 1e-4, 1e-1
    two = schedule((a, b), 10)
    tau = np.minimum((np.arange(10) + 1) / 9, 1.0)
    np.testing.assert_allclose(two, a ** (1 - tau) * b**tau, rtol=1e-12)  # geometric interpolation
    assert np.all(schedule((0.05,), 5) == 0.05)
    np.testing.assert_allclose(schedule((0.0, 1.0), 5), np.minimum((np.arange(5) + 1) / 4, 1.0))  # with a zero: linear


# --------------------------------------------------------------------------- #
# Step size
# --------------------------------------------------------------------------- #
def test_step_multiplier_is_the_maximizer_of_the_quadratic_improvement_model():
    rng = np.random.default_rng(4)
    for _ in range(200):
        step = rng.uniform(0.05, 5.0)
        predicted_gain = rng.uniform(0.1, 10.0)
        actual_gain = predicted_gain - rng.uniform(0.01, 20.0)  # the model over-promised
        previous = rng.normal()
        # I(s) = a s + b s^2 through the predicted (linear) and actual gains at s = step.
        a = predicted_gain / step
        b = (actual_gain - predicted_gain) / step**2
        best = float(np.clip(-a / (2 * b), 0.1 * step, 5 * step))
        got = adapt_step_multiplier(previous, previous - predicted_gain, previous - actual_gain, step,
                                    min_multiplier=1e-3, max_multiplier=1e3)
        assert got == pytest.approx(best, rel=1e-9)
    # The model delivered (or better): grow 5x; no predicted gain: shrink 10x; bounds hold.
    assert adapt_step_multiplier(0.0, -1.0, -2.0, 1.0) == pytest.approx(5.0)
    assert adapt_step_multiplier(0.0, 1.0, 0.5, 1.0) == pytest.approx(0.1)
    assert adapt_step_multiplier(0.0, -1.0, -1.0, 9.0, max_multiplier=10.0) == 10.0
    assert adapt_step_multiplier(0.0, 1.0, 3.0, 0.05, min_multiplier=0.01) == 0.01


def test_badmm_step_rule_reacts_to_the_new_local_model():
    algorithm, task, layout = make_algorithm()
    samples = samples_of(algorithm, task, layout)
    algorithm.iteration(samples)
    prev = algorithm.previous
    nu = algorithm.nu
    predicted_gain = (laplace_cost(prev.cost, prev.dynamics, prev.controllers, prev.policy, nu)
                      - laplace_cost(prev.cost, prev.dynamics, algorithm.controllers, prev.policy, nu))
    start = algorithm.step_mult.copy()
    # The new model agrees with the old one: the predicted gain was real.
    algorithm.adapt_step_size(prev.cost, prev.dynamics, prev.policy)
    np.testing.assert_allclose(algorithm.step_mult, np.clip(start * np.where(predicted_gain > 0, 5.0, 0.1),
                                                            algorithm.trajopt.min_step_mult,
                                                            algorithm.trajopt.max_step_mult))
    # The new model says the step made things far worse: shrink 10x.
    algorithm.step_mult = start.copy()
    worse = dataclasses.replace(prev.cost, cc=prev.cost.cc + 1e6)
    algorithm.adapt_step_size(worse, prev.dynamics, prev.policy)
    np.testing.assert_allclose(algorithm.step_mult, np.maximum(0.1 * start, algorithm.trajopt.min_step_mult))


@pytest.mark.parametrize("measure", ["cost_and_policy_kl", "cost"])
def test_the_step_rule_judges_a_step_by_the_cost_alone_when_asked(measure):
    """A policy that moved far from the teachers makes the cost-plus-KL sum
    worse than predicted (the step shrinks tenfold), but not the cost: the
    ``"cost"`` measure sees a gain as predicted and grows the step fivefold."""
    algorithm, task, layout = make_algorithm(badmm={"step_measure": measure})
    algorithm.iteration(samples_of(algorithm, task, layout))
    prev = algorithm.previous
    predicted_gain = (laplace_cost(prev.cost, prev.dynamics, prev.controllers)
                      - laplace_cost(prev.cost, prev.dynamics, algorithm.controllers))
    assert np.all(predicted_gain > 0)
    moved = LinearGaussianController.from_covariance(prev.policy.K, prev.policy.k + 50.0, prev.policy.covar)
    start = algorithm.step_mult.copy()
    algorithm.adapt_step_size(prev.cost, prev.dynamics, moved)
    factor = 5.0 if measure == "cost" else 0.1
    np.testing.assert_allclose(algorithm.step_mult, np.clip(start * factor, algorithm.trajopt.min_step_mult,
                                                            algorithm.trajopt.max_step_mult))


def test_nu_is_capped_by_default_on_every_task():
    """The cap of docs/robustness.md (0.3) is the default of every task."""
    from memgps.experiments.config import resolve

    for task in ("nav2d", "peg_sort", "cubby"):
        assert resolve({"task": task}).badmm.max_policy_weight == 0.3


def test_the_policy_learning_rate_falls_over_the_run_and_reaches_the_network():
    algorithm, task, layout = make_algorithm(iterations=5, policy={"learning_rate": 1e-3, "learning_rate_decay": 0.1})
    rates = []
    for i in range(5):
        algorithm.iteration_count = i
        rates.append(algorithm.policy_learning_rate())
    np.testing.assert_allclose(rates, 1e-3 * 0.1 ** (np.arange(5) / 4), rtol=1e-12)
    algorithm.iteration_count = 4  # the last iteration trains the network at a tenth of the step size
    algorithm.iteration(samples_of(algorithm, task, layout))
    assert algorithm.policy.optimizer.lr == pytest.approx(1e-4, rel=1e-12)
    constant, _, _ = make_algorithm(iterations=5)
    constant.iteration_count = 4
    assert constant.policy_learning_rate() == constant.policy.config.learning_rate
