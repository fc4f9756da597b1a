"""Tests of MDGPS (memgps.algorithms.mdgps): the C-step's KL to the policy's
linearization, the step rule on hand-computed improvements, the S-step's
targets, and whole runs (deterministic, resumable, every policy kind)."""

import numpy as np
import pytest

from memgps.algorithms.badmm import _Previous
from memgps.algorithms.local_models import evaluate_costs, laplace_cost, layout_for
from memgps.algorithms.mdgps import MDGPSAlgorithm, total_sample_costs
from memgps.algorithms.registry import METHODS, MDGPS, Method, get_method
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import QuadraticTerm, SolveStatus, controller_kl, forward_pass
from memgps.experiments import runner
from memgps.experiments.config import ConfigError, RunConfig, build_run_task, load_config, resolve
from conftest import interrupted_then_resumed, numbers

FAST = {"policy": {"train_iterations": 20}}


def make_algorithm(task="nav2d", **overrides) -> tuple[MDGPSAlgorithm, RunConfig]:
    cfg = resolve({"task": task, "method": "mdgps", **FAST, **overrides})
    task_ = build_run_task(cfg)
    algorithm = get_method(cfg.method).build(cfg, task_, layout_for(task_, cfg.memory_dim, cfg.memory.noise_var))
    return algorithm, cfg


# --------------------------------------------------------------------------- #
# C-step
# --------------------------------------------------------------------------- #
def test_c_step_reaches_the_kl_target_to_the_policy_linearization():
    # The point mass is linear; two memory states make the system augmented.
    algorithm, cfg = make_algorithm("pointmass", memory={"dim": 2})
    samples = algorithm.sample(np.random.default_rng(0))
    cost, _ = evaluate_costs(algorithm.task, samples, algorithm.memory_action_cost)
    dynamics = algorithm.dynamics_models.fit(samples)
    sampled = algorithm.controllers
    algorithm.train_policy(samples, sampled, 0.0)
    for m, lin in enumerate(algorithm.linearizations):
        lin.add_samples(samples.states[m], samples.observations[m])
    policy_lin = algorithm.linearize_policy(samples)
    T = sampled.T
    for step_mult in (0.3, 1.0, 3.0):
        algorithm.step_mult = np.full(4, step_mult)
        teachers, reports = algorithm.c_step(cost, dynamics, policy_lin)
        epsilon = cfg.trajopt.kl_step * step_mult * T
        kl = controller_kl(teachers, policy_lin, forward_pass(teachers, dynamics)).sum(axis=-1)
        assert all(r.status == SolveStatus.CONVERGED for r in reports), [r.status for r in reports]
        np.testing.assert_allclose([r.kl for r in reports], kl, rtol=1e-9)
        assert np.all(np.abs(kl - epsilon) <= cfg.trajopt.eta_tol * epsilon), (kl, epsilon)
        # The constraint is the policy's linearization, not the sampled teachers ...
        to_sampled = controller_kl(teachers, sampled, forward_pass(teachers, dynamics)).sum(axis=-1)
        assert np.all(np.abs(to_sampled - epsilon) > cfg.trajopt.eta_tol * epsilon), to_sampled
        # ... and the step improves on it under the local model.
        assert np.all(laplace_cost(cost, dynamics, teachers) < laplace_cost(cost, dynamics, policy_lin))


def test_s_step_targets_are_the_new_teachers_at_the_samples_with_equal_weights():
    algorithm, _ = make_algorithm()
    samples = algorithm.sample(np.random.default_rng(1))
    teachers = algorithm.controllers
    obs, mean, precision, weight = algorithm.policy_targets(samples, teachers)
    M, N, T, _ = samples.states.shape
    np.testing.assert_array_equal(obs, samples.observations)
    m, n, t = 2, 3, 17
    np.testing.assert_allclose(mean[m, n, t], teachers.K[m, t] @ samples.states[m, n, t] + teachers.k[m, t])
    np.testing.assert_array_equal(precision[m, n, t], teachers.precision[m, t])
    assert weight.shape == (M, N, T) and np.all(weight == 1.0)


def test_the_first_iteration_trains_the_policy_on_the_initial_teachers_first():
    algorithm, _ = make_algorithm()
    calls = []
    real = algorithm.train_policy

    def spy(samples, teachers, ent_reg):
        calls.append((algorithm.iteration_count, teachers))
        return real(samples, teachers, ent_reg)

    algorithm.train_policy = spy
    initial = algorithm.controllers
    rng = np.random.default_rng(2)
    algorithm.iteration(algorithm.sample(rng))
    algorithm.iteration(algorithm.sample(rng))
    assert [c[0] for c in calls] == [0, 0, 1]
    assert calls[0][1] is initial and calls[1][1] is not initial


# --------------------------------------------------------------------------- #
# Step rule
# --------------------------------------------------------------------------- #
def action_cost_model(algorithm) -> tuple[QuadraticTerm, LinearGaussianDynamics]:
    """A local model whose Laplace cost of a controller with ``K = 0`` is
    ``mean_t k_t[0]`` (cost ``u_0 / T`` per step, no state dependence)."""
    M, T, dU, dX = algorithm.controllers.K.shape
    D = dX + dU
    c = np.zeros((M, T, D))
    c[..., dX] = 1.0 / T
    cost = QuadraticTerm(np.zeros((M, T, D, D)), c, np.zeros((M, T)))
    eye = np.broadcast_to(np.eye(dX), (M, T, dX, dX))
    dynamics = LinearGaussianDynamics(np.zeros((M, T, dX, D)), np.zeros((M, T, dX)), 1e-6 * eye,
                                      np.zeros((M, dX)), 1e-6 * np.eye(dX)[None].repeat(M, 0))
    return cost, dynamics


def constant_action(algorithm, values) -> LinearGaussianController:
    """Controllers ``(M, ...)`` with ``K = 0`` and ``k_t[0] = values[m]``."""
    M, T, dU, dX = algorithm.controllers.K.shape
    k = np.zeros((M, T, dU))
    k[..., 0] = np.asarray(values, dtype=float)[:, None]
    covar = np.broadcast_to(0.1 * np.eye(dU), (M, T, dU, dU))
    return LinearGaussianController.from_covariance(np.zeros((M, T, dU, dX)), k, covar)


def step(algorithm, previous_policy, teachers, current_policy, start=1.0, fresh=()):
    """The multipliers after the step rule (``laplace``), every condition starting at ``start``."""
    cost, dynamics = action_cost_model(algorithm)
    algorithm.previous = _Previous(cost, dynamics, algorithm.controllers, constant_action(algorithm, previous_policy))
    algorithm.controllers = constant_action(algorithm, teachers)
    algorithm.step_mult = np.broadcast_to(np.asarray(start, dtype=float), (4,)).copy()
    algorithm.fresh = list(fresh)
    gains = algorithm.adapt_step_size(cost, dynamics, constant_action(algorithm, current_policy))
    return algorithm.step_mult, gains


def test_step_rule_on_hand_computed_improvements():
    algorithm, cfg = make_algorithm()
    prev = [2.0, 3.0, 4.0, 3.0]  # mean 3: the previous policy's cost, averaged over the conditions
    teachers = [1.5, 2.5, 2.0, 2.0]  # mean 2: predicted gain 1
    # The policy delivered 0.8 of the predicted 1: r = 1 / (2 (1 - 0.8)) = 2.5, the step grows.
    mult, gains = step(algorithm, prev, teachers, [2.0, 2.4, 2.2, 2.2])
    assert gains == pytest.approx((1.0, 0.8))
    np.testing.assert_allclose(mult, 2.5)
    # It delivered 0.1: r = 1 / (2 * 0.9), the step shrinks.
    mult, _ = step(algorithm, prev, teachers, [2.9, 2.9, 2.9, 2.9])
    np.testing.assert_allclose(mult, 1 / 1.8)
    # It got worse by 1: r = 1 / (2 * 2) = 0.25, the same factor for every condition.
    mult, gains = step(algorithm, prev, teachers, [4.0] * 4, start=[1.0, 2.0, 0.5, 4.0])
    assert gains == pytest.approx((1.0, -1.0))
    np.testing.assert_allclose(mult, [0.25, 0.5, 0.125, 1.0])
    # The factor is clipped to [0.1, 5], the multiplier to [min_step_mult, max_step_mult].
    mult, _ = step(algorithm, prev, teachers, [1.8] * 4, start=[1.0, 1.9, 3.0, 0.05])  # delivered more than predicted
    np.testing.assert_allclose(mult, [5.0, 9.5, cfg.trajopt.max_step_mult, 0.25])
    mult, _ = step(algorithm, prev, teachers, [100.0] * 4, start=[1.0, 0.05, 0.01, 2.0])  # far worse
    np.testing.assert_allclose(mult, [0.1, cfg.trajopt.min_step_mult, cfg.trajopt.min_step_mult, 0.2])


def test_step_rule_leaves_fresh_conditions_out_of_the_average():
    algorithm, _ = make_algorithm()
    # Condition 1 was replaced: its numbers belong to two different conditions.
    mult, gains = step(algorithm, [3.0, -50.0, 3.0, 3.0], [2.0, 40.0, 2.0, 2.0], [2.2, 0.0, 2.2, 2.2], fresh=[1])
    assert gains == pytest.approx((1.0, 0.8))
    np.testing.assert_allclose(mult, 2.5)  # the caller resets the fresh one's multiplier
    mult, gains = step(algorithm, [3.0] * 4, [2.0] * 4, [2.2] * 4, fresh=[0, 1, 2, 3])
    assert gains is None and np.all(mult == 1.0)


def test_mc_step_rule_starts_from_the_sample_costs():
    algorithm, _ = make_algorithm(mdgps={"step_rule": "mc"})
    cost, dynamics = action_cost_model(algorithm)
    algorithm.previous = _Previous(cost, dynamics, algorithm.controllers, constant_action(algorithm, [9.0] * 4))
    algorithm.controllers = constant_action(algorithm, [2.0] * 4)  # predicted: 3 - 2 = 1
    algorithm.previous_sample_cost = np.array([2.5, 3.5, 3.0, 3.0])
    algorithm.step_mult = np.ones(4)
    # Actual: 3 - 2.6 = 0.4, r = 1 / (2 * 0.6); the policies' Laplace costs play no part.
    gains = algorithm.adapt_step_size(cost, dynamics, constant_action(algorithm, [-9.0] * 4), np.full(4, 2.6))
    assert gains == pytest.approx((1.0, 0.4))
    np.testing.assert_allclose(algorithm.step_mult, 1 / 1.2)


def test_mc_cost_includes_the_memory_writes():
    algorithm, _ = make_algorithm()
    samples = algorithm.sample(np.random.default_rng(3))
    cost, physical = evaluate_costs(algorithm.task, samples, algorithm.memory_action_cost)
    total = total_sample_costs(physical, samples, algorithm.memory_action_cost)
    a = samples.actions[..., samples.layout.a]
    np.testing.assert_allclose(total - physical, 0.5 * algorithm.memory_action_cost * (a**2).sum(axis=(-1, -2)))
    assert np.all(total > physical)


def test_teacher_cost_rule_judges_each_teacher_by_its_own_step():
    algorithm, cfg = make_algorithm(mdgps={"step_rule": "teacher_cost"})
    cost, dynamics = action_cost_model(algorithm)
    # Under the model of the action cost, L(c) is c's k_t[0].
    previous_policy = [3.0, 3.0, 3.0, 3.0]
    algorithm.previous = _Previous(cost, dynamics, algorithm.controllers, constant_action(algorithm, previous_policy))
    algorithm.controllers = constant_action(algorithm, [2.0, 2.0, 2.5, 1.0])  # predicted gains 1, 1, 0.5, 2
    # The constant term of the current model moves each teacher's estimate by
    # T * c0: + 0, 0.6, 0.4, 1.0; so the delivered gains are 1, 0.4, 0.1, 1.
    T = algorithm.controllers.T
    current_model = QuadraticTerm(cost.C, cost.c, cost.cc + np.array([0.0, 0.6, 0.4, 1.0])[:, None] / T)
    algorithm.step_mult = np.ones(4)
    # The policy's linearization now plays no part: a wild one changes nothing.
    gains = algorithm.adapt_step_size(current_model, dynamics, constant_action(algorithm, [50.0] * 4))
    # r = pred / (2 (pred - actual)): 1 / 0 -> 5 (clipped), 1 / 1.2, 0.5 / 0.8, 2 / 2
    expected = np.clip([5.0, 1 / 1.2, 0.5 / 0.8, 1.0], cfg.trajopt.min_step_mult, cfg.mdgps.max_step_mult)
    np.testing.assert_allclose(algorithm.step_mult, expected)
    assert gains == pytest.approx((np.mean([1, 1, 0.5, 2]), np.mean([1, 0.4, 0.1, 1])))


def test_mdgps_ceiling_is_the_smaller_of_its_own_and_trajopts():
    for mdgps_ceiling, trajopt_ceiling, expected in ((2.0, 10.0, 2.0), (10.0, 3.0, 3.0)):
        algorithm, _ = make_algorithm(mdgps={"step_rule": "teacher_cost", "max_step_mult": mdgps_ceiling},
                                      trajopt={"max_step_mult": trajopt_ceiling})
        cost, dynamics = action_cost_model(algorithm)
        algorithm.previous = _Previous(cost, dynamics, algorithm.controllers, constant_action(algorithm, [3.0] * 4))
        algorithm.controllers = constant_action(algorithm, [2.0] * 4)  # delivered as predicted: factor 5
        algorithm.step_mult = np.ones(4)
        algorithm.adapt_step_size(cost, dynamics, constant_action(algorithm, [3.0] * 4))
        np.testing.assert_allclose(algorithm.step_mult, expected)
        # The reference rule is held below the same ceiling.
        algorithm.mdgps = type(algorithm.mdgps)(step_rule="laplace", max_step_mult=mdgps_ceiling)
        algorithm.controllers = constant_action(algorithm, [2.0] * 4)
        algorithm.adapt_step_size(cost, dynamics, constant_action(algorithm, [2.0] * 4))
        np.testing.assert_allclose(algorithm.step_mult, expected)


def test_step_rule_setting_is_checked():
    with pytest.raises(ConfigError,
                       match=r"mdgps.step_rule must be one of 'laplace', 'mc', 'teacher_cost'; got 'exact'"):
        resolve({"method": "mdgps", "mdgps": {"step_rule": "exact"}})
    with pytest.raises(ConfigError, match=r"mdgps.max_step_mult"):
        resolve({"method": "mdgps", "mdgps": {"max_step_mult": 0.0}})


# --------------------------------------------------------------------------- #
# Whole runs
# --------------------------------------------------------------------------- #
def test_run_is_deterministic_and_steps_to_the_policy(tmp_path):
    config = resolve({"task": "nav2d", "method": "mdgps", "iterations": 3, **FAST})
    a = runner.train(config, tmp_path / "a", progress=False, plots=False)
    b = runner.train(config, tmp_path / "b", progress=False, plots=False)
    assert numbers(a) == numbers(b)
    assert a["status"] == "complete" and len(a["iterations"]) == 3
    rows = a["iterations"]
    assert "predicted_improvement" not in rows[0] and all("predicted_improvement" in r for r in rows[1:])
    for r in rows:
        kl, target = np.array(r["trajopt"]["kl"]), np.array(r["trajopt"]["kl_target"])
        assert np.all(np.abs(kl - target) <= config.trajopt.eta_tol * target)
        assert np.all(np.isfinite(r["policy_kl"])) and np.isfinite(r["policy_loss"])
    assert load_config(tmp_path / "a" / "config.toml") == config


@pytest.mark.parametrize("rule", ["laplace", "mc"])
def test_resume_after_an_interruption_gives_the_same_numbers_with_fresh_conditions(tmp_path, monkeypatch, rule):
    # Drawn conditions, one replaced before every iteration: replace_conditions
    # and the step rule's fresh conditions are in the checkpoint too.
    config = resolve({"task": "nav2d", "method": "mdgps", "iterations": 3, "train_conditions": 4,
                      "fresh_conditions": 1, "fresh_until": 1.0, "mdgps": {"step_rule": rule}, **FAST})
    a, b = interrupted_then_resumed(config, tmp_path, monkeypatch)
    assert numbers(a) == numbers(b)
    assert len(b["iterations"]) == 3


@pytest.mark.parametrize("method", ["mdgps_feedforward", "mdgps_lstm", "mdgps_hybrid"])
def test_every_policy_kind_trains(tmp_path, monkeypatch, method):
    monkeypatch.setitem(METHODS, "mdgps_hybrid", Method("mdgps_hybrid", MDGPS, "hybrid", False, "MDGPS, hybrid policy"))
    config = resolve({"task": "nav2d", "method": method, "iterations": 2,
                      "policy": {"train_iterations": 5, "lstm_size": 4}})
    results = runner.train(config, tmp_path, progress=False, plots=False)
    assert len(results["iterations"]) == 2 and np.isfinite(results["final"]["distance"]).all()


def test_a_run_config_without_mdgps_settings_still_loads(tmp_path):
    import tomli_w

    from memgps.experiments.config import to_dict

    config = resolve({"task": "nav2d", "method": "memory"})
    old = to_dict(config)
    del old["mdgps"]
    (tmp_path / "config.toml").write_text(tomli_w.dumps(old))
    assert load_config(tmp_path / "config.toml") == config
