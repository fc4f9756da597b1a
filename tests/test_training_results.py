"""What the issues require of training, as tests.

Fast (default suite): the trajectory-only demo on the point mass, and a short
peg-sorting training run. Slow (``pytest -m slow``): the seed sweeps of nav2d
and peg sorting, with the issues' thresholds.
"""

import json

import pytest

from memgps.experiments import runner
from memgps.experiments.config import resolve
from memgps.experiments.sweep import run_sweep


def test_trajectory_optimization_solves_the_point_mass_within_10_iterations(tmp_path):
    # Issue 2, section 4: 4 conditions, 5 samples each, final distance < 0.05.
    cfg = resolve({"task": "pointmass", "method": "trajopt", "iterations": 10})
    assert cfg.sampling.samples_per_condition == 5
    results = runner.train(cfg, tmp_path, progress=False, plots=False)
    assert len(results["final"]["distance"]) == 4
    assert max(results["final"]["distance"]) < 0.05, results["final"]
    costs = [it["sample_cost"] for it in results["iterations"]]
    assert all(last < first for first, last in zip(costs[0], costs[-1]))
    # What the numbers depend on beyond the config: the same seed on another CPU
    # (other BLAS kernels) rounds differently, so the run records both.
    recorded = json.loads((tmp_path / "results.json").read_text())["environment"]
    assert recorded["cpu"] and recorded["cpu"] != "unknown"
    assert recorded["blas_kernels"] != "unknown", recorded  # e.g. "openblas 0.3.31 Haswell"


def test_short_peg_sort_memory_run_learns(tmp_path):
    cfg = resolve({"task": "peg_sort", "method": "memory", "iterations": 3, "policy": {"train_iterations": 20}})
    assert cfg.memory_dim == 7 and cfg.policy.hidden_sizes == (40, 40)
    results = runner.train(cfg, tmp_path, progress=False)
    rows = results["iterations"]
    assert [r["samples"] for r in rows] == [10, 20, 30]  # 2 holes x 5 samples
    assert (tmp_path / "trajectories.png").is_file()
    assert results["thresholds"] == pytest.approx([0.12, 0.12])  # the hole depth
    # Learning, not only bookkeeping: the teachers' cost falls in both conditions, by more than
    # a tenth of its size (measured: about -320 to -550), and the policy was trained to imitate them.
    first, last = rows[0]["sample_cost"], rows[-1]["sample_cost"]
    assert all(b < a - 0.1 * abs(a) for a, b in zip(first, last)), (first, last)
    assert all(r["policy_loss"] < r["policy_loss_start"] for r in rows[1:])


def _sweep(tmp_path, task, methods, seeds, overrides=None):
    rows = run_sweep(task=task, methods=methods, seeds=seeds, out_dir=tmp_path, workers=2, overrides=overrides)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary) == len(methods) * len(seeds)
    return rows


# The first issues' budgets: nav2d in 20 iterations (400 samples), peg_sort in
# 200 samples. The tasks now default to 30 iterations (docs/robustness.md:
# more runs stable to the end); these tests keep checking the budgets.
@pytest.mark.slow
def test_nav2d_memory_succeeds_and_feedforward_fails_on_every_seed(tmp_path):
    rows = _sweep(tmp_path, "nav2d", ["memory", "feedforward"], range(5), {"iterations": 20})
    for r in rows:
        assert r["status"] == "complete" and r["iterations"] == 20 and r["samples"] <= 400
    memory = [r for r in rows if r["method"] == "memory"]
    feedforward = [r for r in rows if r["method"] == "feedforward"]
    assert all(r["all_success"] for r in memory), [(r["seed"], r["distance"]) for r in memory]
    assert all(not r["all_success"] for r in feedforward), [(r["seed"], r["distance"]) for r in feedforward]


@pytest.mark.slow
def test_peg_sort_memory_succeeds_and_feedforward_fails_on_every_seed(tmp_path):
    rows = _sweep(tmp_path, "peg_sort", ["memory", "feedforward"], range(3), {"iterations": 20})
    for r in rows:
        assert r["status"] == "complete" and r["iterations"] <= 20 and r["samples"] <= 200
    memory = [r for r in rows if r["method"] == "memory"]
    feedforward = [r for r in rows if r["method"] == "feedforward"]
    assert all(r["all_success"] for r in memory), [(r["seed"], r["distance"]) for r in memory]
    assert all(not r["all_success"] for r in feedforward), [(r["seed"], r["distance"]) for r in feedforward]
