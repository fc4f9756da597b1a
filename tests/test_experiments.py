"""Runs, their folders, configs, loading policies and the CLI (short runs only)."""

import json

import gymnasium as gym
import numpy as np
import pytest

import memgps
from memgps.algorithms import local_models
from memgps.experiments import runner
from memgps.tasks.registry import build_task
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import ConfigError, RunConfig, load_config, resolve

FAST = {"iterations": 2, "policy": {"train_iterations": 20}}


def fast_config(**kw) -> RunConfig:
    overrides = {"task": "nav2d", "method": "memory", **FAST}
    overrides.update(kw)
    return resolve(overrides)


def test_short_memory_run_writes_a_valid_folder(tmp_path):
    results = runner.train(fast_config(), tmp_path, progress=False)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(results))
    assert on_disk["task"] == "nav2d" and on_disk["method"] == "memory" and on_disk["seed"] == 0
    assert on_disk["status"] == "complete"
    rows = on_disk["iterations"]
    assert [r["iteration"] for r in rows] == [0, 1]
    assert [r["samples"] for r in rows] == [20, 40]  # 4 conditions x 5 samples per iteration
    for r in rows:
        assert len(r["distance"]) == 4 and len(r["success"]) == 4
        assert all(isinstance(s, bool) for s in r["success"])
    final = on_disk["final"]
    assert final["distance"] == rows[-1]["distance"]
    assert final["all_success"] == all(final["success"])
    assert on_disk["wall_s"] > 0
    assert set(on_disk["timing_s"]) >= {"sampling", "dynamics", "trajopt", "policy_training"}
    for name in ("config.toml", "progress.csv", "policy.npz", "final_rollouts.npz",
                 "distance_vs_samples.png", "trajectories.png", "cost_vs_samples.png"):
        assert (tmp_path / name).is_file(), name
    assert load_config(tmp_path / "config.toml") == fast_config()


def test_loaded_policy_reproduces_the_reported_distance_and_runs_on_other_starts(tmp_path):
    results = runner.train(fast_config(), tmp_path, progress=False, plots=False)
    policy = memgps.load_policy(tmp_path)
    assert policy.memory_dim == 4
    env = gym.make("memgps/Nav2D-v0")
    for m in range(4):
        ep = memgps.rollout_policy_in_env(policy, env, condition=m)
        assert ep.distance == pytest.approx(results["final"]["distance"][m], rel=1e-9, abs=1e-12)
        assert ep.states.shape == (40, 4) and ep.memory.shape == (40, 4)
    other = gym.make("memgps/Nav2D-v0", starts=[(0.5, 0.9), (-1.0, 0.2)], target=(0.1, 0.0))
    ep = memgps.rollout_policy_in_env(policy, other, condition=1)
    assert np.isfinite(ep.distance) and isinstance(ep.success, bool)
    np.testing.assert_allclose(ep.states[0, :2], [-1.0, 0.2])


def test_same_seed_same_numbers_and_another_seed_differs(tmp_path):
    a = runner.train(fast_config(seed=3), tmp_path / "a", progress=False, plots=False)
    b = runner.train(fast_config(seed=3), tmp_path / "b", progress=False, plots=False)
    c = runner.train(fast_config(seed=4), tmp_path / "c", progress=False, plots=False)
    strip = lambda r: [{k: v for k, v in it.items() if k != "iteration_s"} for it in r["iterations"]]  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a) != strip(c)


def test_interrupted_run_leaves_valid_results(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = local_models.sample_teachers

    def interrupt_on_third(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(local_models, "sample_teachers", interrupt_on_third)
    with pytest.raises(KeyboardInterrupt):
        runner.train(fast_config(iterations=5), tmp_path, progress=False)
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["status"] == "interrupted"
    assert len(results["iterations"]) == 2
    assert results["final"]["distance"] == results["iterations"][-1]["distance"]
    assert (tmp_path / "distance_vs_samples.png").is_file()
    memgps.load_policy(tmp_path)  # the policy of the last finished iteration


def test_feedforward_and_trajopt_runs(tmp_path):
    ff = runner.train(fast_config(method="feedforward", iterations=1), tmp_path / "ff", progress=False, plots=False)
    assert len(ff["iterations"]) == 1
    assert memgps.load_policy(tmp_path / "ff").memory_dim == 0
    to = runner.train(resolve({"task": "pointmass", "method": "trajopt", "iterations": 2}), tmp_path / "to", progress=False)
    assert len(to["final"]["distance"]) == 4
    with pytest.raises(ValueError, match="trajopt run"):
        memgps.load_policy(tmp_path / "to")


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="policy.hiden_sizes is not a known key; did you mean 'hidden_sizes'"):
        resolve({"policy": {"hiden_sizes": [10]}})
    with pytest.raises(ConfigError, match="trajopt.kl_step must be a finite number; got 'big'"):
        resolve({"trajopt": {"kl_step": "big"}})
    with pytest.raises(ConfigError, match=r"trajopt.kl_step must be a finite number > 0; got -1.0"):
        resolve({"trajopt": {"kl_step": -1.0}})
    with pytest.raises(ConfigError, match="method must be one of"):
        resolve({"method": "gru"})
    with pytest.raises(ConfigError, match="unknown task 'nav3d'"):
        resolve({"task": "nav3d"})
    with pytest.raises(ConfigError, match="task 'nav2d': task_options.startz is not a known key; did you mean 'starts'"):
        build_task("nav2d", {"startz": [[1, 1]]})


def test_toml_file_and_cli_flags_layer(tmp_path):
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('iterations = 7\n[policy]\ntrain_iterations = 11\n[task_options]\ntarget = [0.1, 0.2]\n')
    cfg = resolve({"seed": 5, "iterations": 3}, cfg_file)
    assert cfg.iterations == 3 and cfg.seed == 5  # flags win over the file
    assert cfg.policy.train_iterations == 11  # the file wins over the task's defaults
    assert cfg.policy.hidden_sizes == (10,)  # the task's default (the paper's nav2d network)
    assert dict(cfg.task_options) == {"target": [0.1, 0.2]}


def test_cli_train_and_refusal_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--task", "pointmass", "--method", "trajopt", "--iterations", "1", "--out", str(out), "--no-progress"]
    assert cli_main(args) == 0
    assert "final distance per condition" in capsys.readouterr().out
    assert cli_main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert cli_main([*args, "--overwrite"]) == 0
    assert cli_main(["train", "--task", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown task" in capsys.readouterr().err


def test_env_conformance():
    from gymnasium.utils.env_checker import check_env

    for env_id in ("memgps/Nav2D-v0", "memgps/PointMass-v0"):
        env = gym.make(env_id)
        check_env(env.unwrapped, skip_render_check=True)
    env = gym.make("memgps/Nav2D-v0", render_mode="rgb_array")
    env.reset(seed=0)
    assert env.render().shape == (128, 128, 3)


def test_nav2d_observation_hides_the_start_and_the_metric():
    env = gym.make("memgps/Nav2D-v0", starts=[(1.0, 0.0)], target=(0.0, 0.0))
    obs, info = env.reset(seed=0)
    assert obs.shape == (3,) and obs[2] == 0.0
    np.testing.assert_allclose(info["state"], [1.0, 0.0, 1.0, 0.0])  # the start is in the full state only
    for t in range(40):
        # Straight to the target in the first half, back in the second.
        obs, r, term, trunc, info = env.step(np.array([-1.0, 0.0]) if t < 10 else (np.array([1.0, 0.0]) if 20 <= t < 30 else np.zeros(2)))
        if t == 19:
            assert obs[2] == 1.0  # the phase flag turns on for the second half
    assert trunc and info["distance"] == pytest.approx(0.0, abs=1e-12) and info["success"]


def test_configuration_doc_lists_every_setting():
    from pathlib import Path

    from memgps.experiments.config import describe_settings

    doc = (Path(__file__).parent.parent / "docs" / "configuration.md").read_text()
    assert describe_settings() in doc, "regenerate the table: memgps config --describe"
