"""The robustness protocol of issue 7: random condition sets, the stable flag,
the paper's nav2d observation, and (slow) the issue's bar on the evaluation
seeds."""

import os

import gymnasium as gym
import numpy as np
import pytest

from memgps.experiments.robustness import (
    CASES, RESULTS_BEGIN, RESULTS_END, case_jobs, case_summary, render_markdown, run_cases, write_results_section,
)
from memgps.experiments.sweep import summary_row
from memgps.tasks.nav2d import Nav2DTask
from memgps.tasks.registry import random_task_options


def test_random_nav2d_conditions_follow_the_protocol():
    for seed in range(20):
        opts = random_task_options("nav2d", seed)
        starts, target = np.array(opts["starts"]), np.array(opts["target"])
        assert starts.shape == (4, 2) and np.all(np.abs(target) <= 1.0)
        radius = np.linalg.norm(starts - target, axis=1)
        assert np.all((radius >= 0.5 - 1e-3) & (radius <= 1.5 + 1e-3))
        Nav2DTask(**opts)  # a valid task
    assert random_task_options("nav2d", 3) == random_task_options("nav2d", 3)
    assert random_task_options("nav2d", 3) != random_task_options("nav2d", 4)


def test_random_peg_holes_move_by_at_most_5_cm():
    default = np.array([(0.75, 0.25, -0.52), (0.75, -0.25, -0.52)])
    shifts = []
    for seed in range(20):
        holes = np.array(random_task_options("peg_sort", seed)["hole_positions"])
        shift = holes - default
        assert np.all(shift[:, 2] == 0) and np.all(np.linalg.norm(shift[:, :2], axis=1) <= 0.05 + 1e-4)
        shifts.append(np.linalg.norm(shift[:, :2], axis=1))
    assert np.max(shifts) > 0.03  # they do move


def test_evaluation_and_tuning_seeds_never_overlap(tmp_path):
    for name in CASES:
        tune = {cfg.seed for _, cfg in case_jobs(name, "tune", tmp_path, {})}
        evaluation = {cfg.seed for _, cfg in case_jobs(name, "eval", tmp_path, {})}
        assert max(tune) < 100 <= min(evaluation)
    jobs = case_jobs("nav2d_memory_random", "eval", tmp_path, {})
    assert [cfg.task_options["starts"] for _, cfg in jobs] == [
        random_task_options("nav2d", seed)["starts"] for seed in range(100, 110)
    ]


def test_stable_means_every_condition_at_each_of_the_last_three_iterations():
    def results(counts, M=2):
        its = [{"success": [i < c for i in range(M)], "samples": 10 * (k + 1)} for k, c in enumerate(counts)]
        final = {"distance": [0.0] * M, "success": its[-1]["success"], "all_success": counts[-1] == M}
        return {"method": "memory", "seed": 0, "iterations": its, "final": final}

    assert summary_row(results([0, 2, 2, 2]), "x")["stable"]
    assert not summary_row(results([2, 1, 2, 2]), "x")["stable"]
    assert summary_row(results([2, 1, 2, 2]), "x")["all_success"]
    assert summary_row(results([0, 2, 2, 2]), "x")["success_per_iteration"] == [0, 2, 2, 2]


def test_results_block_is_rewritten_from_a_report_and_the_rest_kept(tmp_path):
    def row(seed, counts, M=2):
        return {"seed": seed, "success_per_iteration": counts, "distance": [0.01] * M,
                "all_success": counts[-1] == M, "stable": all(c == M for c in counts[-3:]), "wall_s": 5.0}

    memory = case_summary([row(100, [0, 2, 2, 2]), row(101, [0, 1, 2, 1])])
    control = case_summary([row(100, [0, 1, 1, 1]), row(101, [0, 0, 1, 2])])
    report = {"split": "eval", "settings": {}, "workers": 2, "backend": "local",
              "cases": {"nav2d_memory": memory, "nav2d_feedforward": control}}
    page = tmp_path / "results.md"
    page.write_text(f"# Head\n{RESULTS_BEGIN}\nold table\n{RESULTS_END}\n## Tail\n")
    write_results_section(page, render_markdown(report))
    text = page.read_text()
    assert text.startswith("# Head\n") and text.endswith(f"{RESULTS_END}\n## Tail\n") and "old table" not in text
    # 1 of 2 memory runs stable (< 0.95), and the control succeeded once: both bars unmet.
    assert "| `nav2d_memory` | 2 | 0.50 | 0.50 | stable >= 0.95 | **not met** |" in text
    assert "| `nav2d_feedforward` | 2 | 0.50 | 0.00 | fails on every run | **not met** |" in text
    assert "| 100 | `0 2 2 2` | 0.010 0.010 | stable |" in text
    with pytest.raises(ValueError, match="no generated robustness block"):
        write_results_section(_plain(tmp_path), "x")


def test_samples_to_first_all_condition_success(tmp_path):
    from memgps.experiments.robustness import case_jobs, first_all_success_samples

    row = {"success_per_iteration": [0, 1, 2, 1, 2], "success": [True, True], "iterations": 5, "samples": 200}
    assert first_all_success_samples(row) == 120  # the third iteration, 40 samples each
    assert first_all_success_samples({**row, "success_per_iteration": [0, 1, 1, 1, 1]}) is None
    summary = case_summary([{**row, "seed": 0, "distance": [0.0, 0.0], "all_success": True, "stable": False,
                             "wall_s": 1.0}, {**row, "seed": 1, "success_per_iteration": [2, 2, 2, 2, 2],
                                              "distance": [0.0, 0.0], "all_success": True, "stable": True,
                                              "wall_s": 1.0}])
    assert summary["first_all_success_samples_median"] == 80 and summary["first_all_success_runs"] == 2
    # The same case with mirror-descent GPS: the same policy, the other algorithm.
    [(_, badmm)], [(_, mdgps)] = (case_jobs("nav2d_feedforward", "eval", tmp_path, {}, [100], a)
                                  for a in ("badmm", "mdgps"))
    assert (badmm.method, mdgps.method, mdgps.memory_dim) == ("feedforward", "mdgps_feedforward", 0)
    with pytest.raises(ValueError, match="algorithm must be one of 'badmm', 'mdgps'"):
        case_jobs("nav2d_memory", "eval", tmp_path, {}, [100], "admm")


def test_two_algorithms_side_by_side():
    from memgps.experiments.robustness import render_comparison

    def report(stable, first):
        case = {"runs": 2, "all_success_rate": 1.0, "stable_rate": stable, "wall_s_median": 9.87,
                "first_all_success_samples_median": first, "first_all_success_runs": 2 if first else 0}
        return {"cases": {"nav2d_memory": case}}

    table = render_comparison({"BADMM": report(1.0, 220), "MDGPS": report(0.5, None)})
    assert "| `nav2d_memory` | BADMM | 2 | 1.00 | 1.00 | 220 (2) | 9.9 |" in table
    assert "| `nav2d_memory` | MDGPS | 2 | 1.00 | 0.50 | never | 9.9 |" in table


def _plain(tmp_path):
    path = tmp_path / "plain.md"
    path.write_text("# no markers\n")
    return path


def test_benchmark_keeps_every_set_option():
    """``--set a=1 --set b=2`` applies both (a later ``--set`` once replaced the earlier ones)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "robustness.py"
    spec = importlib.util.spec_from_file_location("robustness_benchmark", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    args = bench.build_parser().parse_args(
        ["--json", "x.json", "--set", "memory.action_cost=0.03", "--set", "memory.initial_action_var=0.01", "iterations=5"]
    )
    assert bench.parse_set(args.set) == {"memory": {"action_cost": 0.03, "initial_action_var": 0.01}, "iterations": 5}
    # task_options too, which the config layering replaces whole: two items under it both count
    args = bench.build_parser().parse_args(
        ["--json", "x.json", "--set", "task_options.geometry={mouth_depth=0.1}", "task_options.initial_qpos=[0, 1]",
         "task_options.geometry.mouth_width=0.2"]
    )
    assert bench.parse_set(args.set) == {
        "task_options": {"geometry": {"mouth_depth": 0.1, "mouth_width": 0.2}, "initial_qpos": [0, 1]}
    }


def test_paper_observation_drops_the_phase_flag():
    env = gym.make("memgps/Nav2D-v0", observe_phase=False)
    obs, info = env.reset(seed=0, options={"condition": 1})
    assert obs.shape == (2,) and env.observation_space.shape == (2,)
    np.testing.assert_allclose(obs, info["state"][:2])
    with_flag = gym.make("memgps/Nav2D-v0").reset(seed=0, options={"condition": 1})[0]
    assert with_flag.shape == (3,) and with_flag[2] == 0.0
    with pytest.raises(ValueError, match="observe_phase"):
        Nav2DTask(observe_phase="no")


def test_the_paper_observation_gets_a_1x40_network_by_default():
    """nav2d's ``observe_phase = false`` resolves to a 1 x 40 MLP for the memory
    and feedforward methods (the width its memory needs, docs/robustness.md);
    the flag keeps the paper's 1 x 10, and the user's setting wins."""
    from memgps.experiments.config import resolve

    paper = {"task": "nav2d", "task_options": {"observe_phase": False}}
    assert resolve({"task": "nav2d"}).policy.hidden_sizes == (10,)
    assert resolve({**paper, "task_options": {"observe_phase": True}}).policy.hidden_sizes == (10,)
    assert resolve(paper).policy.hidden_sizes == (40,)
    assert resolve({**paper, "method": "feedforward"}).policy.hidden_sizes == (40,)
    assert resolve({**paper, "policy": {"hidden_sizes": [10]}}).policy.hidden_sizes == (10,)


# --------------------------------------------------------------------------- #
# The bar, on the evaluation seeds (about 12 minutes on a quiet 2-core machine).
# MEMGPS_ROBUSTNESS_RUNS keeps the run folders (and resumes them).
# --------------------------------------------------------------------------- #
BAR = {
    "nav2d_memory": 0.95,
    "nav2d_memory_random": 0.9,
    "peg_memory": 0.9,
    "peg_memory_random": 0.9,
    "nav2d_memory_nophase": 0.9,
}


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    runs = os.environ.get("MEMGPS_ROBUSTNESS_RUNS") or tmp_path_factory.mktemp("robustness")
    return run_cases([*BAR, "nav2d_feedforward", "peg_feedforward"], "eval", runs, progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(BAR))
def test_memory_is_stable_on_the_evaluation_seeds(evaluation, case):
    summary = evaluation[case]
    failing = [(r["seed"], r["success_per_iteration"][-3:]) for r in summary["per_run"] if not r["stable"]]
    assert summary["stable_rate"] >= BAR[case], failing


@pytest.mark.slow
@pytest.mark.parametrize("case", ["nav2d_feedforward", "peg_feedforward"])
def test_feedforward_fails_a_condition_on_every_evaluation_seed(evaluation, case):
    runs = evaluation[case]["per_run"]
    assert not any(r["all_success"] for r in runs), [r["seed"] for r in runs if r["all_success"]]
