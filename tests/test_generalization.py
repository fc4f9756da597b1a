"""Condition distributions, training on drawn conditions, and `memgps evaluate`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from memgps.errors import ConfigError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import build_run_task, resolve
from memgps.experiments.generalization import evaluate_run, wilson_interval
from memgps.tasks.registry import TASKS, build_task, draw_conditions, task_distribution

ROOT = Path(__file__).resolve().parents[1]
ANNULUS = ROOT / "examples" / "reacher_annulus.toml"


def test_every_task_declares_a_distribution():
    for name in TASKS:
        options = {"file": str(ANNULUS)} if name == "mujoco" else {}
        assert task_distribution(name, options) is not None, name


def test_nav2d_draws_starts_in_its_annulus_and_the_streams_differ():
    a = draw_conditions("nav2d", 50, 3, {"target": [0.5, -0.2]})
    starts = np.array(a["starts"])
    r = np.linalg.norm(starts - [0.5, -0.2], axis=1)
    assert starts.shape == (50, 2) and a["target"] == [0.5, -0.2]
    assert r.min() >= 0.5 - 1e-4 and r.max() <= 1.5 + 1e-4 and np.ptp(r) > 0.8
    assert a == draw_conditions("nav2d", 50, 3, {"target": [0.5, -0.2]})  # seeded
    assert a != draw_conditions("nav2d", 50, 4, {"target": [0.5, -0.2]})
    evaluation = draw_conditions("nav2d", 50, 3, {"target": [0.5, -0.2]}, purpose="evaluate")
    assert not set(map(tuple, starts.tolist())) & set(map(tuple, evaluation["starts"]))  # never the training draws
    task = build_task("nav2d", a)
    np.testing.assert_array_equal(task_distribution("nav2d").coordinates(task), starts)


def test_farthest_choices_follow_their_definition():
    from memgps.tasks.base import farthest_choices

    line = np.array([[0.0], [1.0], [2.0], [3.0], [10.0]])
    assert farthest_choices(line, np.array([[0.0]]), 3) == [4, 3, 1]  # 10, then 3, then 1 (ties: the lower index)
    assert farthest_choices(line, np.zeros((0, 1)), 2) == [0, 4]  # nothing kept: candidate 0 first
    rng = np.random.default_rng(0)
    candidates, kept = rng.normal(size=(40, 3)), rng.normal(size=(5, 3))
    chosen = farthest_choices(candidates, kept, 6)
    held = list(kept)
    for pick in chosen:  # brute force: each pick maximizes its distance to everything held before it
        nearest = [min(np.linalg.norm(c - h) for h in held) if i not in chosen[:chosen.index(pick)] else -1
                   for i, c in enumerate(candidates)]
        assert pick == int(np.argmax(nearest))
        held.append(candidates[pick])
    with pytest.raises(ValueError, match="cannot choose 41 of 40"):
        farthest_choices(candidates, kept, 41)


def test_spread_draws_cover_the_annulus_without_wide_gaps():
    def widest_angle_gap(starts):
        angles = np.sort(np.degrees(np.arctan2(starts[:, 1], starts[:, 0])) % 360)
        return np.diff(np.r_[angles, angles[0] + 360]).max()

    independent, spread = [], []
    for seed in range(20):
        drawn = np.array(draw_conditions("nav2d", 16, seed, design="spread")["starts"])
        radius = np.linalg.norm(drawn, axis=1)
        assert radius.min() >= 0.5 - 1e-4 and radius.max() <= 1.5 + 1e-4
        assert all(((radius >= lo) & (radius < lo + 0.25)).sum() >= 2 for lo in (0.5, 0.75, 1.0, 1.25))
        spread.append(widest_angle_gap(drawn))
        independent.append(widest_angle_gap(np.array(draw_conditions("nav2d", 16, seed)["starts"])))
    assert max(spread) < 70 and np.mean(spread) < 0.8 * np.mean(independent)  # 45-112 degrees independently
    assert draw_conditions("nav2d", 16, 3, design="spread") == draw_conditions("nav2d", 16, 3, design="spread")
    with pytest.raises(ConfigError, match="condition_draws must be one of 'independent', 'spread'"):
        draw_conditions("nav2d", 4, 0, design="even")
    with pytest.raises(ConfigError, match="declares no coordinates to spread its conditions in"):
        resolve({"task": "cubby", "train_conditions": 4, "condition_draws": "spread"})
    with pytest.raises(ConfigError, match="condition_draws"):
        resolve({"task": "nav2d", "condition_draws": "spread"})  # nothing drawn to spread


@pytest.mark.parametrize("count", [0, -2, 1.5, True])
def test_the_count_to_draw_is_checked(count):
    with pytest.raises(ConfigError, match="number of conditions to draw must be an integer >= 1"):
        draw_conditions("nav2d", count, 0)


def test_a_task_file_without_a_distribution_cannot_draw():
    with pytest.raises(ConfigError, match="declares no distribution"):
        draw_conditions("mujoco", 3, 0, {"file": str(ROOT / "examples" / "reacher_cue.toml")})


def test_the_mujoco_tasks_build_what_their_distributions_draw():
    peg = draw_conditions("peg_sort", 4, 0)
    task = build_task("peg_sort", peg)
    for m, c in enumerate(peg["conditions"]):
        hole = np.array(c["hole_positions"][("left", "right").index(c["hole"])])
        np.testing.assert_array_equal(task.cues[m], hole)  # the cue is the condition's hole
        np.testing.assert_allclose(task.targets[m, :3], hole)  # and the peg bottom's target
        np.testing.assert_array_equal(task.models[m].body("hole_right").pos, c["hole_positions"][1])
    region = build_task("peg_region", draw_conditions("peg_region", 5, 1))
    assert region.num_conditions == 5 and np.all((region.cues[:, 0] >= 0.65) & (region.cues[:, 0] <= 0.85))
    np.testing.assert_allclose(region.targets[:, :3], region.cues)
    cubby = draw_conditions("cubby", 6, 2)
    task = build_task("cubby", cubby)
    for m, c in enumerate(cubby["conditions"]):
        np.testing.assert_allclose(task.models[m].body("cubby").pos, c["slot_center"])
        assert task.condition_names()[m] == f"{c['object']}, {c['slot']} slot"
    centres = task_distribution("cubby").coordinates(task)
    np.testing.assert_allclose(centres, np.array([c["slot_center"] for c in cubby["conditions"]])[:, 1:])


def test_a_task_file_distribution_sets_the_target_and_the_cue():
    options = draw_conditions("mujoco", 8, 0, {"file": str(ANNULUS)})
    task = build_task("mujoco", options)
    r = np.linalg.norm(task.cues, axis=1)
    assert task.num_conditions == 8 and r.min() >= 0.08 - 1e-4 and r.max() <= 0.18 + 1e-4
    np.testing.assert_array_equal(task.initial_qpos[:, 2:4], task.cues)  # the target's slides
    np.testing.assert_allclose(task.targets[:, :2], task.cues, atol=1e-12)  # the tip's target is the target body


def test_wilson_interval_against_its_formula():
    low, high = wilson_interval(5, 10)
    assert (round(low, 4), round(high, 4)) == (0.2366, 0.7634)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    assert wilson_interval(90, 100)[0] == pytest.approx(0.8256, abs=1e-4)


def test_train_on_drawn_conditions_then_evaluate(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli_main(["train", "--task", "nav2d", "--train-conditions", "6", "--iterations", "2", "--out", str(out),
                     "--no-progress", "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "unseen conditions" in text
    config = runner.load_run_config(out)
    assert config.train_conditions == 6 and build_run_task(config).num_conditions == 6
    results = runner.load_results(out)
    assert len(results["conditions"]) == 6 and results["generalization"]["conditions"] == 100
    low, high = results["generalization"]["interval_95"]
    assert low <= results["generalization"]["success_rate"] <= high
    report_file = tmp_path / "gen.json"
    assert cli_main(["evaluate", str(out), "--conditions", "30", "--seed", "5", "--json", str(report_file)]) == 0
    report = json.loads(report_file.read_text())
    assert report["conditions"] == 30 and len(report["distance"]) == 30
    # the picture marks every condition met: the 6 drawn and nav2d's fresh ones (an eighth of 6: none)
    assert config.fresh_conditions == 0 and len(report["training_coordinates"]) == 6
    assert report["success_rate"] == np.mean(report["success"])
    assert (out / "generalization.png").is_file()
    assert evaluate_run(out, conditions=30, seed=5)["distance"] == report["distance"]  # the same from Python


def test_evaluate_needs_a_policy(tmp_path, capsys):
    runner.train(resolve({"task": "pointmass", "method": "trajopt", "iterations": 1}), tmp_path / "t",
                 progress=False, plots=False)
    assert cli_main(["evaluate", str(tmp_path / "t")]) == 2
    assert "no policy" in capsys.readouterr().err


@pytest.mark.parametrize("draws", ["independent", "spread"])
def test_fresh_conditions_replace_some_each_iteration_and_resume_identically(tmp_path, monkeypatch, draws):
    from conftest import interrupted_then_resumed, numbers

    config = resolve({"task": "nav2d", "train_conditions": 6, "fresh_conditions": 2, "iterations": 5,
                      "fresh_until": 0.8, "policy": {"train_iterations": 20}, "condition_draws": draws})
    uninterrupted, resumed = interrupted_then_resumed(config, tmp_path, monkeypatch)
    assert numbers(resumed) == numbers(uninterrupted)
    # the conditions were refreshed before iterations 1-3 (not 4 = 0.8 x 5): 2 x 3 starts differ from the first draw
    first = np.array(build_run_task(config).starts)
    from memgps.core.state import load_tree

    last = np.array(load_tree(tmp_path / "a" / "checkpoint.npz")["task_options"]["starts"])
    assert (np.abs(first - last).sum(axis=1) > 0).sum() == 6
    from memgps.experiments.generalization import conditions_met

    met = np.array(conditions_met(config).starts)  # what `memgps evaluate` marks: the 6 drawn and the 6 fresh
    assert len(met) == 12 and all(np.isclose(met, start).all(axis=1).any() for start in last)


def _nav2d_algorithm_and_new_starts():
    """A BADMM algorithm on 4 drawn nav2d starts, its layout and config, and
    the same task with starts 1 and 3 moved (for replace_conditions)."""
    from memgps.algorithms.registry import get_method
    from memgps.experiments.runner import layout_for

    config = resolve({"task": "nav2d", "train_conditions": 4, "fresh_conditions": 0, "iterations": 2})
    task = build_run_task(config)
    layout = layout_for(task, config.memory_dim, config.memory.noise_var)
    options = dict(draw_conditions("nav2d", 4, 0))
    options["starts"] = [options["starts"][0], [0.3, 1.1], options["starts"][2], [-0.9, -0.6]]
    return (lambda: get_method("memory").build(config, task, layout)), layout, config, build_task("nav2d", options)


def test_a_fresh_condition_starts_from_the_policy_linearization():
    from memgps.sampling import sample_policy

    build, layout, config, new_task = _nav2d_algorithm_and_new_starts()
    algorithm = build()
    before = algorithm.controllers
    algorithm.replace_conditions(new_task, [1, 3], np.random.default_rng(0), config.fresh_teacher_samples)
    after = algorithm.controllers
    for m in (0, 2):  # untouched
        np.testing.assert_array_equal(after.K[m], before.K[m])
        np.testing.assert_array_equal(after.k[m], before.k[m])
    # every sample starts from the same state and observation: there the teacher's mean is the policy's
    probe = sample_policy(new_task, algorithm.policy, layout, 2, np.random.default_rng(1), conditions=[1, 3])
    x0 = probe.states[:, 0, 0]
    teacher_mean = np.einsum("mij,mj->mi", after.K[[1, 3], 0], x0) + after.k[[1, 3], 0]
    np.testing.assert_allclose(teacher_mean, algorithm.policy.mean(probe.observations[:, 0, 0]), atol=1e-8)
    assert algorithm.fresh == [1, 3] and np.all(algorithm.nu[[1, 3]] == config.badmm.init_policy_weight)


def test_a_fresh_teacher_from_more_samples_is_closer_to_the_policy():
    from memgps.sampling import sample_policy

    build, layout, config, new_task = _nav2d_algorithm_and_new_starts()
    assert config.fresh_teacher_samples == 20

    def teacher_error(sample_count, seed):  # RMS of teacher mean - policy mean over fresh rollouts of the policy
        algorithm = build()
        algorithm.replace_conditions(new_task, [1, 3], np.random.default_rng(seed), sample_count)
        probe = sample_policy(new_task, algorithm.policy, layout, 10, np.random.default_rng(100), conditions=[1, 3])
        mean = algorithm.controllers[[1, 3]].mean_actions(probe.states)
        return np.sqrt(np.mean((mean - algorithm.policy.mean(probe.observations)) ** 2))

    for seed in range(3):
        assert teacher_error(20, seed) < 0.8 * teacher_error(5, seed)


def test_runs_on_drawn_conditions_get_the_tasks_generalization_settings():
    drawn = resolve({"task": "nav2d", "train_conditions": 16})
    assert drawn.fresh_conditions == 2 and drawn.iterations == 45 and drawn.policy.weight_decay == 0.05
    assert drawn.condition_draws == "spread" and drawn.fresh_until == 0.78
    plain_run = resolve({"task": "nav2d"})  # the paper's 4 starts keep their settings
    assert plain_run.fresh_conditions == 0 and plain_run.iterations == 30 and plain_run.policy.weight_decay == 5e-3
    assert plain_run.fresh_until == 0.67
    assert plain_run.condition_draws == "independent"
    assert resolve({"task": "nav2d", "train_conditions": 16, "fresh_conditions": 0}).fresh_conditions == 0
    assert resolve({"task": "nav2d", "train_conditions": 16, "policy": {"weight_decay": 0.0}}).policy.weight_decay == 0.0
    rwr = resolve({"task": "nav2d", "train_conditions": 16, "method": "rwr"})
    assert rwr.fresh_conditions == 0 and rwr.iterations == 50  # no teachers to start afresh; its own iterations
    drawn_holes = resolve({"task": "peg_region", "train_conditions": 8})
    assert drawn_holes.fresh_conditions == 0  # fresh draws hurt it
    assert drawn_holes.method == "mdgps" and drawn_holes.policy.hidden_sizes == (80, 80)
    assert drawn_holes.memory.code_basis == "first_observation" and drawn_holes.memory.initial_codes == 2.0
    own_holes = resolve({"task": "peg_region"})
    assert own_holes.memory.initial_codes == 0.0 and own_holes.policy.hidden_sizes == (40, 40)
    # A task file's codes follow the cue on drawn conditions, one axis per condition on its own.
    annulus = {"task": "mujoco", "task_options": {"file": str(ANNULUS)}}
    drawn_file = resolve({**annulus, "train_conditions": 16})
    assert drawn_file.memory.code_basis == "first_observation" and drawn_file.policy.hidden_sizes == (80, 80)
    own_file = resolve(annulus)
    assert own_file.memory.code_basis == "conditions" and own_file.policy.hidden_sizes == (40, 40)


def test_fresh_conditions_need_drawn_conditions_and_teachers(tmp_path):
    with pytest.raises(ConfigError, match="fresh_conditions must be at most train_conditions"):
        resolve({"task": "nav2d", "fresh_conditions": 2})
    with pytest.raises(ConfigError, match=r"fresh_until must be a fraction of the iterations in \(0, 1\]"):
        resolve({"task": "nav2d", "train_conditions": 4, "fresh_until": 0.0})
    with pytest.raises(ConfigError, match="needs a method with teachers and a policy"):
        runner.train(resolve({"task": "nav2d", "method": "rwr", "train_conditions": 4, "fresh_conditions": 1,
                              "iterations": 2}), tmp_path / "run", progress=False, plots=False)


# --------------------------------------------------------------------------- #
# Issue 24's bar, from benchmarks/generalization.py on the evaluation seeds
# (about an hour on a quiet 2-core machine). MEMGPS_GENERALIZATION_RUNS keeps
# the run folders (and resumes them).
# --------------------------------------------------------------------------- #
def _benchmark():
    import importlib.util

    spec = importlib.util.spec_from_file_location("generalization_benchmark", ROOT / "benchmarks" / "generalization.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_the_benchmark_verdict_follows_the_bar():
    bench = _benchmark()
    case = {"median": 0.92, "lowest": 0.85, "per_run": [{"unseen_success": 0.85}, {"unseen_success": 0.92}]}
    assert bench.verdict("nav2d_memory", case) == "met"
    assert bench.verdict("nav2d_memory", {**case, "lowest": 0.75}) == "**not met**"
    assert bench.verdict("peg_region_memory", {**case, "median": 0.79}) == "**not met**"
    assert bench.verdict("nav2d_feedforward", case) == "**not met**"  # a control at 0.85 means no memory is needed
    assert bench.verdict("nav2d_feedforward", {**case, "per_run": [{"unseen_success": 0.3}]}) == "met"


def test_the_benchmark_runs_each_tasks_own_method_and_reports_the_ks_it_ran():
    bench = _benchmark()
    assert [bench.case_method(task, role) for task, role in
            (("nav2d", "memory"), ("nav2d", "feedforward"), ("peg_region", "memory"), ("mujoco", "feedforward"))] == \
        ["memory", "feedforward", "mdgps", "mdgps_feedforward"]
    assert bench.case_method("mujoco", "memory", "badmm") == "memory"
    run = {"seed": 0, "status": "complete", "unseen_success": 0.5, "training_success": [True, False]}
    case = {"runs": 1, "median": 0.5, "lowest": 0.5, "per_run": [run]}
    report = {"split": "tune", "cases": {"reacher_memory": {**case, "train_conditions": 64}}}
    assert "| `reacher_memory` | 64 | 1 |" in bench.render_markdown(report)  # --set train_conditions=64
    report["cases"]["reacher_memory"] = case  # a report from before K was recorded: read from its runs
    assert "| `reacher_memory` | 2 | 1 |" in bench.render_markdown(report)


def test_combined_reports_show_each_case_as_last_measured(tmp_path):
    bench = _benchmark()
    run = {"seed": 100, "status": "complete", "unseen_success": 0.5, "training_success": [True] * 4}
    case = {"runs": 1, "median": 0.5, "lowest": 0.5, "per_run": [run]}
    old = {"split": "eval", "settings": {}, "cases": {"peg_region_memory": case, "nav2d_memory": case}}
    new = {"split": "eval", "settings": {}, "cases": {"peg_region_memory": {**case, "median": 0.9, "train_conditions": 32}}}
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "new.json").write_text(json.dumps(new))
    combined = bench.combine_reports([tmp_path / "old.json", tmp_path / "new.json"])
    assert list(combined["cases"]) == ["nav2d_memory", "peg_region_memory"]  # the benchmark's order
    assert combined["cases"]["peg_region_memory"]["median"] == 0.9
    assert combined["sources"] == {"nav2d_memory": "old.json", "peg_region_memory": "new.json"}
    text = bench.render_markdown(combined)
    assert "| `peg_region_memory` | 32 | 1 | 0.90 |" in text and "`nav2d_memory`: `old.json`" in text
    (tmp_path / "tune.json").write_text(json.dumps({**old, "split": "tune"}))
    with pytest.raises(SystemExit, match="takes evaluation reports"):
        bench.combine_reports([tmp_path / "tune.json"])


@pytest.fixture(scope="module")
def generalization(tmp_path_factory):
    import os

    runs = Path(os.environ.get("MEMGPS_GENERALIZATION_RUNS") or tmp_path_factory.mktemp("generalization"))
    bench = _benchmark()
    return bench, bench.run_cases(list(bench.CASES), "eval", runs, {})


@pytest.mark.slow
@pytest.mark.parametrize("case", ["nav2d_memory", "peg_region_memory", "reacher_memory"])
def test_memory_generalizes_on_the_evaluation_seeds(generalization, case):
    bench, report = generalization
    summary = report[case]
    assert bench.verdict(case, summary) == "met", [(r["seed"], r.get("unseen_success")) for r in summary["per_run"]]


@pytest.mark.slow
@pytest.mark.parametrize("case", ["nav2d_feedforward", "peg_region_feedforward", "reacher_feedforward"])
def test_feedforward_stays_below_half_on_unseen_conditions(generalization, case):
    bench, report = generalization
    assert bench.verdict(case, report[case]) == "met", [r.get("unseen_success") for r in report[case]["per_run"]]


def test_the_benchmark_keeps_every_repeated_set(tmp_path, monkeypatch):
    """``--set a=1 --set b=2`` reaches the runs as both settings (a repeated
    ``--set`` once replaced the earlier ones, silently)."""
    bench = _benchmark()
    seen = {}

    class Stop(Exception):
        pass

    def fake_run_cases(cases, split, runs, overrides, *rest):
        seen.update(overrides)
        raise Stop

    monkeypatch.setattr(bench, "run_cases", fake_run_cases)
    with pytest.raises(Stop):
        bench.main(["--json", str(tmp_path / "g.json"), "--cases", "nav2d_memory", "--set", "policy.weight_decay=0.1",
                    "--set", "iterations=3", "fresh_until=0.5"])
    assert seen == {"policy": {"weight_decay": 0.1}, "iterations": 3, "fresh_until": 0.5}
