"""The paper's baselines: LSTM and hybrid policies trained by GPS through time,
RWR with memory states, and ``memgps reproduce`` (short settings only)."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_one_adam_step_scales_with_the_step_size, interrupted_then_resumed, numbers

import memgps
from memgps.algorithms import local_models
from memgps.algorithms.rwr import ess_temperature
from memgps.errors import ConfigError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.policies.config import PolicyConfig
from memgps.policies.linear import LinearGaussianPolicy
from memgps.policies.recurrent import GaussianRecurrentPolicy, SequenceNet

FAST = {"iterations": 2, "policy": {"train_iterations": 20}}


def sequence_problem(rng, S=3, T=6, dO=2, dU=2):
    obs = rng.normal(size=(S, T, dO))
    target = rng.normal(size=(S, T, dU))
    A = rng.normal(size=(S, T, dU, dU))
    precision = A @ np.swapaxes(A, -1, -2) + 0.5 * np.eye(dU)
    weights = rng.uniform(0.5, 1.5, size=(S, T))
    return obs, target, precision, weights


# --------------------------------------------------------------------------- #
# Recurrent policies
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("architecture", ["lstm", "hybrid"])
def test_bptt_gradient_of_the_sequence_loss_matches_finite_differences(architecture):
    rng = np.random.default_rng(0)
    obs, target, precision, weights = sequence_problem(rng)
    config = PolicyConfig(hidden_sizes=(3, 4), lstm_size=3, init_weight_std=0.5)
    policy = GaussianRecurrentPolicy(2, 2, config, seed=1, architecture=architecture, dtype="float64")
    x, tgt, W = (torch.from_numpy(a) for a in (obs, target, precision * weights[..., None, None]))

    def loss() -> float:
        with torch.no_grad():
            return policy._loss(x, tgt, W).item()

    policy.net.zero_grad()
    policy._loss(x, tgt, W).backward()
    eps = 1e-6
    for name, p in policy.net.named_parameters():
        flat, grad = p.data.view(-1), p.grad.view(-1)
        for i in rng.choice(flat.numel(), size=min(6, flat.numel()), replace=False):
            old = flat[i].item()
            flat[i] = old + eps
            up = loss()
            flat[i] = old - eps
            down = loss()
            flat[i] = old
            assert grad[i].item() == pytest.approx((up - down) / (2 * eps), rel=1e-6, abs=1e-9), name


def test_the_gradient_flows_back_through_time():
    # A loss on the last step only still moves the recurrent weights through
    # every earlier input: perturbing o_0 changes mu_{T-1}.
    config = PolicyConfig(hidden_sizes=(4,))
    policy = GaussianRecurrentPolicy(2, 1, config, seed=0, dtype="float64")
    obs = np.random.default_rng(0).normal(size=(1, 8, 2))
    moved = obs.copy()
    moved[0, 0] += 1.0
    assert abs(policy.mean(moved)[0, -1, 0] - policy.mean(obs)[0, -1, 0]) > 1e-6


def test_hybrid_branch_shapes():
    net = SequenceNet(obs_dim=3, action_dim=2, hidden_sizes=(5, 4), lstm_width=6, architecture="hybrid",
                      dtype=torch.float64)
    x = torch.zeros(7, 11, 3, dtype=torch.float64)
    features, (h, c) = net.first_layer(x)
    assert features.shape == (7, 11, 5 + 6)  # [ReLU branch; LSTM branch]
    assert h.shape == c.shape == (1, 7, 6)
    assert net.branch.weight.shape == (5, 3) and net.lstm.weight_ih_l0.shape == (4 * 6, 3)
    linears = [m for m in net.head if isinstance(m, torch.nn.Linear)]
    assert [tuple(m.weight.shape) for m in linears] == [(4, 11), (2, 4)]  # the rest of the feedforward net
    out, _ = net(x)
    assert out.shape == (7, 11, 2)
    lstm = SequenceNet(3, 2, (5, 4), 6, "lstm", dtype=torch.float64)
    assert lstm.branch is None and lstm.first_layer(x)[0].shape == (7, 11, 6)


@pytest.mark.parametrize("architecture", ["lstm", "hybrid"])
def test_stepping_equals_the_mean_over_whole_trajectories(architecture):
    rng = np.random.default_rng(3)
    obs, target, precision, weights = sequence_problem(rng, S=4, T=9, dO=3, dU=2)
    policy = GaussianRecurrentPolicy(3, 2, PolicyConfig(hidden_sizes=(6,), train_iterations=5), 0, architecture)
    policy.fit(obs, target, precision, weights)
    state, steps = policy.initial_state(4), []
    for t in range(9):
        mu, state = policy.step(obs[:, t], state)
        steps.append(mu)
    np.testing.assert_allclose(np.stack(steps, axis=1), policy.mean(obs), rtol=1e-6, atol=1e-7)
    # BADMM's (M, N, T, dO) arrays: time on the second-to-last axis.
    np.testing.assert_array_equal(policy.mean(obs.reshape(2, 2, 9, 3)), policy.mean(obs).reshape(2, 2, 9, 2))
    with pytest.raises(ValueError, match=r"expects \(\.\.\., T, 3\) sequences"):
        policy.mean(obs[0, 0])


def test_recurrent_training_lowers_the_loss_and_sets_the_closed_form_variance():
    rng = np.random.default_rng(4)
    obs, target, precision, weights = sequence_problem(rng, S=5, T=10)
    policy = GaussianRecurrentPolicy(2, 2, PolicyConfig(hidden_sizes=(8,), train_iterations=200, learning_rate=1e-2), 0)
    report = policy.fit(obs, target, precision, np.ones((5, 10)), ent_reg=0.1)
    assert report.loss_end < report.loss_start and report.rows == 50
    np.testing.assert_allclose(policy.variance, 1.0 / (np.einsum("stii->i", precision) / 50 + 0.2))
    with pytest.raises(ValueError, match=r"weights has shape \(5,\); expected \(5, 10\)"):
        policy.fit(obs, target, precision, np.ones(5))


# --------------------------------------------------------------------------- #
# RWR
# --------------------------------------------------------------------------- #
def test_rwr_weighted_regression_equals_its_closed_form():
    rng = np.random.default_rng(5)
    K, dO, dU, dH = 400, 5, 3, 2
    obs = rng.normal(size=(K, dO)) * [1.0, 2.0, 0.5, 1.0, 1.0] + 3.0
    A, b = rng.normal(size=(dO, dU)), rng.normal(size=dU)
    actions = obs @ A + b + 0.1 * rng.normal(size=(K, dU))
    weights = rng.exponential(size=K)
    policy = LinearGaussianPolicy(dO, dU, dH, np.ones(dU))
    policy.fit_weighted(obs, actions, weights, ridge=0.0, min_variance=1e-12)
    # Weighted least squares in the raw inputs (the standardization is a
    # reparameterization, invisible without a ridge), by its normal equations.
    phi = np.hstack([obs, np.ones((K, 1))])
    coef = np.linalg.solve(phi.T @ (weights[:, None] * phi), phi.T @ (weights[:, None] * actions))
    np.testing.assert_allclose(policy.mean(obs), phi @ coef, rtol=1e-9, atol=1e-9)
    residual = actions - phi @ coef
    np.testing.assert_allclose(policy.variance, (weights[:, None] * residual**2).sum(0) / weights.sum(), rtol=1e-8)
    np.testing.assert_allclose(coef[:dO], A, atol=0.03)  # and it recovers the true gains
    # The floor holds the variance up when the data are exact.
    policy.fit_weighted(obs, obs @ A + b, weights, ridge=0.0, min_variance=0.5)
    np.testing.assert_allclose(policy.variance, 0.5)


def test_ess_temperature_hits_the_target():
    costs = np.array([3.0, 1.0, 7.0, 2.5, 10.0, 4.0])
    w, beta = ess_temperature(costs, 0.5)
    assert beta > 0 and w.sum() == pytest.approx(1.0)
    assert 1.0 / np.sum(w**2) == pytest.approx(3.0, rel=1e-6)
    assert np.argmax(w) == 1 and np.all(np.diff(w[np.argsort(costs)]) <= 0)  # cheaper episodes weigh more
    np.testing.assert_allclose(ess_temperature(costs * 1000 + 5, 0.5)[0], w, rtol=1e-8)  # scale-free
    w, beta = ess_temperature(np.full(4, 2.0), 0.5)
    assert beta == 0.0 and np.all(w == 0.25)


# --------------------------------------------------------------------------- #
# Short runs of every new method
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "method, extra",
    [("lstm", {}), ("hybrid", {}), ("rwr", {}), ("rwr", {"rwr": {"policy": "mlp"}})],
    ids=["lstm", "hybrid", "rwr-linear", "rwr-mlp"],
)
def test_short_run_writes_a_folder_whose_policy_reproduces_the_distance(tmp_path, method, extra):
    config = resolve({"task": "nav2d", "method": method, **FAST, **extra})
    results = runner.train(config, tmp_path, progress=False)
    assert results["status"] == "complete" and len(results["iterations"]) == 2
    for name in ("config.toml", "progress.csv", "policy.npz", "checkpoint.npz", "distance_vs_samples.png",
                 "trajectories.png"):
        assert (tmp_path / name).is_file(), name
    policy = memgps.load_policy(tmp_path)
    assert policy.memory_dim == (4 if method == "rwr" else 0)
    env = gym.make("memgps/Nav2D-v0")
    for m in range(4):  # the hidden state (and memory) carried step by step in the env
        ep = memgps.rollout_policy_in_env(policy, env, condition=m)
        assert ep.distance == pytest.approx(results["final"]["distance"][m], rel=1e-6, abs=1e-9)
    if method == "rwr":
        row = results["iterations"][-1]
        assert "trajopt" not in row and len(row["rwr_beta"]) == 4 and len(row["rwr_ess"]) == 4
        np.testing.assert_allclose(row["rwr_ess"], 2.5, rtol=1e-5)  # ess_fraction 0.5 of 5 samples


@pytest.mark.parametrize("method", ["lstm", "hybrid", "rwr"])
def test_resume_gives_the_uninterrupted_numbers(tmp_path, monkeypatch, method):
    config = resolve({"task": "nav2d", "method": method, "iterations": 3, "policy": {"train_iterations": 10}})
    uninterrupted, resumed = interrupted_then_resumed(config, tmp_path, monkeypatch)
    assert numbers(resumed) == numbers(uninterrupted)


def test_policy_flag_applies_to_rwr_only(capsys):
    assert cli_main(["config", "--task", "nav2d", "--method", "rwr", "--policy", "mlp"]) == 0
    assert 'policy = "mlp"' in capsys.readouterr().out
    assert cli_main(["config", "--task", "nav2d", "--method", "lstm", "--policy", "mlp"]) == 2
    assert "--policy applies to --method rwr only" in capsys.readouterr().err


# --------------------------------------------------------------------------- #
# memgps reproduce
# --------------------------------------------------------------------------- #
def test_reproduce_runs_the_registered_paper_tasks():
    from memgps.tasks.registry import reproduction_tasks

    tasks = reproduction_tasks()
    assert tasks[:2] == ["nav2d", "peg_sort"] and "pointmass" not in tasks


def test_reproduce_on_a_tiny_setting(tmp_path, toml_file, capsys):
    tiny = toml_file("[policy]\ntrain_iterations = 5\n")
    out = tmp_path / "rep"
    from memgps.experiments.reproduce import variants_named

    # The paper's six methods by default; two of them here, to keep the suite fast.
    assert [v.label for v in variants_named(None)] == ["memory", "feedforward", "lstm", "hybrid", "rwr-5", "rwr-25"]
    args = ["reproduce", "--tasks", "nav2d", "--seeds", "0", "--iterations", "1", "--config", str(tiny),
            "--methods", "memory", "rwr-25", "--workers", "1", "--out", str(out)]
    assert cli_main(args) == 0
    for name in ("results_figure.png", "traces.png", "summary.md", "summary.json", "reproduction.json"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    entries = summary["tasks"]["nav2d"]
    assert list(entries) == ["memory", "rwr-25"]
    assert entries["rwr-25"]["samples"] == 100 and entries["memory"]["samples"] == 20  # 4 conditions x N
    for e in entries.values():
        assert len(e["success_rate"]) == len(e["median_final_distance"]) == 4 and e["seeds"] == [0]
    assert summary["failed_runs"] == []
    assert (out / "nav2d" / "memory-seed0" / "policy.npz").is_file()
    capsys.readouterr()
    figure = (out / "results_figure.png").stat().st_mtime_ns
    assert cli_main([*args, "--no-plots"]) == 0  # every run is complete: reused, nothing trains
    assert cli_main(["reproduce", "--out", str(out), "--report-only", "--no-plots"]) == 0
    printed = capsys.readouterr().out
    assert "| rwr-25 |" in printed and "results_figure.png" not in printed
    assert (out / "results_figure.png").stat().st_mtime_ns == figure  # --no-plots: the figure is not redrawn
    # another invocation's request (another method) joins the folder's: the report covers both
    from memgps.experiments.reproduce import add_request

    manifest = json.loads((out / "reproduction.json").read_text())
    rwr5 = {"label": "rwr-5", "method": "rwr", "overrides": {"sampling": {"samples_per_condition": 5}}}
    (out / "reproduction.json").write_text(json.dumps(add_request(manifest, {**manifest["requests"][0], "methods": [rwr5]})))
    assert cli_main(["reproduce", "--out", str(out), "--report-only", "--no-plots"]) == 1  # rwr-5 not trained
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["tasks"]["nav2d"]) == ["memory", "rwr-25"] and summary["expected_runs"] == 3
    assert [(r["method"], r["status"]) for r in summary["missing_runs"]] == [("rwr-5", "not started")]
    assert cli_main(["reproduce", "--tasks", "nav3d", "--out", str(out)]) == 2
    assert cli_main(["reproduce", "--methods", "gru", "--out", str(out)]) == 2


def test_every_invocation_in_a_folder_adds_its_runs_to_the_report(tmp_path):
    from memgps.experiments.reproduce import MANIFEST_FILE, add_request, asked_runs, read_runs

    memory = {"label": "memory", "method": "memory", "overrides": {}}
    hybrid = {"label": "hybrid", "method": "hybrid", "overrides": {}}
    # a folder written before requests accumulated: one request, read as such
    first = {"tasks": ["nav2d", "peg_sort"], "methods": [memory], "seeds": [0, 1]}
    manifest = add_request(first, {"tasks": ["cubby"], "methods": [memory], "seeds": [0, 1]})
    manifest = add_request(manifest, {"tasks": ["nav2d"], "methods": [hybrid], "seeds": [0]})
    manifest = add_request(manifest, {"tasks": ["nav2d"], "methods": [memory], "seeds": [2]})
    assert add_request(manifest, {"tasks": ["nav2d"], "methods": [hybrid], "seeds": [0]}) == manifest  # once
    assert [(t, m["label"], s) for t, m, s in asked_runs(manifest)] == [
        ("nav2d", "memory", 0), ("nav2d", "memory", 1), ("nav2d", "memory", 2), ("nav2d", "hybrid", 0),
        ("peg_sort", "memory", 0), ("peg_sort", "memory", 1), ("cubby", "memory", 0), ("cubby", "memory", 1)]
    # a label that meant other settings would share its run folders: refused, naming it
    with pytest.raises(ConfigError, match="'memory' was run in this folder as"):
        add_request(manifest, {"tasks": ["nav2d"], "seeds": [0],
                               "methods": [{"label": "memory", "method": "memory", "overrides": {"iterations": 3}}]})
    with pytest.raises(ConfigError, match="expected a 'requests' list"):
        asked_runs({"tasks": ["nav2d"]})
    (tmp_path / MANIFEST_FILE).write_text("{damaged")
    with pytest.raises(ConfigError, match="is not JSON"):
        read_runs(tmp_path)


def test_run_folders_from_before_the_new_settings_still_load_and_resume(tmp_path, monkeypatch):
    from memgps.core.state import load_tree, save_tree

    config = resolve({"task": "nav2d", "method": "memory", "iterations": 2, "policy": {"train_iterations": 10}})
    uninterrupted = runner.train(config, tmp_path / "a", progress=False, plots=False)
    real, calls = local_models.sample_teachers, {"n": 0}

    def stop_in_the_second_iteration(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(local_models, "sample_teachers", stop_in_the_second_iteration)
    with pytest.raises(KeyboardInterrupt):
        runner.train(config, tmp_path / "b", progress=False, plots=False)
    monkeypatch.setattr(local_models, "sample_teachers", real)
    # What a run folder of the previous version holds: no rwr table, no recurrent settings.
    old = tmp_path / "b"
    text = (old / "config.toml").read_text()
    text = text[: text.index("[rwr]")] if "[rwr]" in text else text
    lines = [line for line in text.splitlines() if line.split(" =")[0] not in ("lstm_size", "sequence_batch_size", "max_grad_norm")]
    (old / "config.toml").write_text("\n".join(lines) + "\n")
    tree = load_tree(old / "checkpoint.npz")
    del tree["config"]["rwr"]
    for key in ("lstm_size", "sequence_batch_size", "max_grad_norm"):
        del tree["config"]["policy"][key]
    save_tree(old / "checkpoint.npz", tree)
    memgps.load_policy(old)
    resumed = runner.resume(old, progress=False, plots=False)
    assert numbers(resumed) == numbers(uninterrupted)


def test_a_recurrent_fit_takes_adams_step_size_for_the_call():
    rows = sequence_problem(np.random.default_rng(2))
    config = PolicyConfig(hidden_sizes=(3,), lstm_size=3, train_iterations=1, learning_rate=1e-3)
    assert_one_adam_step_scales_with_the_step_size(
        lambda: GaussianRecurrentPolicy(2, 2, config, seed=3, architecture="lstm", dtype="float64"), rows)


def test_a_run_config_written_before_the_newest_settings_still_loads():
    """tests/data holds the config.toml of a run made on 2026-12-24, before
    ``policy.learning_rate_decay``: every setting added since must have its old behaviour in ADDED_SETTINGS,
    else run folders of earlier versions no longer plot, evaluate or resume."""
    from pathlib import Path

    from memgps.experiments.config import load_config

    old = load_config(Path(__file__).parent / "data" / "run_config_before_learning_rate_decay.toml")
    assert old.method == "lstm" and old.seed == 100
    assert old.policy.learning_rate_decay == 1.0  # the constant step size of that version
