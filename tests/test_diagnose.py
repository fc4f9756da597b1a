"""Issue 25, items 3-4: ``memgps diagnose RUN`` says per condition why a run
fails (the teachers, the policy's imitation, its memory, the task itself)
and what to try; ``memgps train`` prints the same when a condition fails.

The runs here are a puck on two slides (docs/architecture.md's task file,
20 steps), trained for a few iterations, mostly by trajectory optimization
alone: the teachers are what most findings are about, and they train in a
fraction of a second."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from test_validation import one_line_error

from memgps.experiments.cli import main as cli_main
from memgps.experiments.diagnose import diagnose, model_gains

EXAMPLES = Path(__file__).parent.parent / "examples"

PUCK = '''name = "{name}"

[model]
xml = """
<mujoco model="puck">
  <option timestep="0.02" gravity="0 0 0"/>
  <worldbody>
    <body name="puck">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1"/>
      <geom type="sphere" size="0.03" mass="0.5"/>
      <site name="center"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" ctrlrange="-2 2" ctrllimited="true"/>
    <motor joint="y" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
"""

[time]
horizon = 20
substeps = 2

[state]
sites = ["center"]

[observation]
state = ["qpos", "qvel"]
cue = "{cue}"

[[conditions]]
name = "east"
cue = {east_cue}
targets = {{ center = [{east_x}, 0.0, 0.0] }}

[[conditions]]
name = "west"
cue = {west_cue}
targets = {{ center = [-0.3, 0.0, 0.0] }}

[[cost.points]]
sites = ["center"]
weights = [1.0, 1.0, 0.0]
penalty = "{penalty}"
l2 = 10.0
l1 = {l1}

[cost.action]
weights = {action_weight}

[metric]
site = "center"
threshold = 0.03

[teacher]
init_var = 0.5
gains = 2.0
'''


def puck_file(folder: Path, name: str, *, cue: str = "first_step", east_cue: str = "[0.3, 0.0]",
              west_cue: str = "[-0.3, 0.0]", east_x: float = 0.3, penalty: str = "l1l2", l1: float = 0.1,
              action_weight: float = 0.01) -> Path:
    path = folder / f"{name}.toml"
    path.write_text(PUCK.format(name=name, cue=cue, east_cue=east_cue, west_cue=west_cue, east_x=east_x,
                                penalty=penalty, l1=l1, action_weight=action_weight))
    return path


def train(folder: Path, task: Path, method: str, iterations: int) -> tuple[Path, str]:
    """Train through the CLI; the run folder and what ``memgps train`` printed."""
    out = folder / f"{task.stem}-{method}"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = cli_main(["train", "--task-file", str(task), "--method", method, "--iterations", str(iterations),
                       "--seed", "0", "--out", str(out), "--no-plots", "--no-progress"])
    assert rc == 0, printed.getvalue()
    return out, printed.getvalue()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The runs several tests read: trained once."""
    folder = tmp_path_factory.mktemp("diagnose")
    return {
        # East's goal is 10 m away and the motors give 2 N: no teacher gets there.
        "far": train(folder, puck_file(folder, "far", east_x=10.0), "trajopt", 8),
        # Both conditions show the same cue: nothing tells them apart.
        "same": train(folder, puck_file(folder, "same", east_cue="[1.0, 0.0]", west_cue="[1.0, 0.0]"), "trajopt", 3),
        # The cue at every step: a policy without memory sees which goal.
        "always": train(folder, puck_file(folder, "always", cue="always"), "trajopt", 3),
        # The cue at the first step only, an easy task: every condition succeeds.
        "cue": train(folder, puck_file(folder, "cue"), "trajopt", 5),
    }


def test_unreachable_goal_the_teachers_saturate_and_still_approach(runs):
    run, _ = runs["far"]
    report = diagnose(run)
    east, west = report.condition("east"), report.condition("west")
    assert not east.success and east.teacher_reaches is False
    assert east.causes[0] == "torque_limits", east.causes
    assert east.measurements["saturation"] >= 0.5 and east.measurements["late_progress"] >= 0.05
    assert east.findings[0].startswith("teachers: do not reach the goal")
    assert "actuator limits" in east.findings[1] and "out of reach" in east.findings[1]
    assert west.success and west.causes == () and west.teacher_reaches
    assert report.memory is None  # trajectory optimization: no memory states
    settings = {s.setting: s for s in report.suggestions}
    assert settings["model.torque_limits"].value == 4.0 and settings["model.torque_limits"].in_task_file
    assert "[model] torque_limits = 4.0" in report.text()


def test_a_run_whose_failing_condition_stays_flat_stopped_improving(runs):
    run, _ = runs["far"]
    report = diagnose(run)
    assert report.stalled is True
    assert "stopped improving" in report.progress
    assert not any(s.setting == "iterations" for s in report.suggestions)  # more of the same would not help


def test_a_cue_that_is_never_shown_cannot_be_told_apart(runs):
    report = diagnose(runs["same"][0])
    assert report.task_kind == "indistinguishable"
    assert "no policy can tell east and west apart" in report.text()
    assert "cue never reaches the policy" in report.text()
    assert report.suggestions == ()  # no run setting helps; the task must change


def test_a_cue_shown_at_every_step_needs_no_memory(runs):
    report = diagnose(runs["always"][0])
    assert report.task_kind == "reactive"
    assert "memory is not needed" in report.text() and "--method feedforward can succeed" in report.text()
    # The same task with the cue at the first step only needs memory.
    first_step = diagnose(runs["cue"][0])
    assert first_step.task_kind == "memory_needed"
    assert "only the cue at step 0 tells them apart" in first_step.task_findings[0]


def test_train_prints_the_diagnosis_when_a_condition_fails_and_not_otherwise(runs):
    _, failed = runs["far"]
    assert "diagnosis of" in failed and "east  FAILS" in failed and "[model] torque_limits = 4.0" in failed
    _, succeeded = runs["cue"]
    assert "success 2/2" in succeeded and "diagnosis" not in succeeded


def test_cli_diagnose_prints_each_condition_and_writes_json(runs, capsys, tmp_path):
    run, _ = runs["far"]
    out = tmp_path / "diagnosis.json"
    assert cli_main(["diagnose", str(run), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    lines = printed.splitlines()
    assert lines[0].startswith(f"diagnosis of {run}")
    assert any(line.startswith("east  FAILS") for line in lines)
    assert any(line.startswith("west  succeeds") for line in lines)
    data = json.loads(out.read_text())
    assert [c["name"] for c in data["conditions"]] == ["east", "west"]
    assert data["conditions"][0]["causes"][0] == "torque_limits" and data["text"] in printed


def test_cli_diagnose_bad_run_folders_are_one_line_errors(capsys, tmp_path, runs):
    missing = tmp_path / "nothing"
    assert str(missing) in one_line_error(capsys, ["diagnose", str(missing)])
    empty = tmp_path / "empty"
    empty.mkdir()
    assert f"{empty / 'results.json'} does not exist" in one_line_error(capsys, ["diagnose", str(empty)])
    started = tmp_path / "started"  # killed during its first iteration: only config.toml
    started.mkdir()
    (started / "config.toml").write_text((runs["cue"][0] / "config.toml").read_text())
    assert "has not finished its first iteration" in one_line_error(capsys, ["diagnose", str(started)])
    stopped = tmp_path / "stopped"
    stopped.mkdir()
    (stopped / "results.json").write_text(json.dumps({"status": "failed", "iterations": []}))
    err = one_line_error(capsys, ["diagnose", str(stopped)])
    assert str(stopped) in err and "no finished iteration" in err
    results = runs["cue"][0] / "results.json"
    assert "give the run folder" in one_line_error(capsys, ["diagnose", str(results)])


def test_a_costly_action_makes_the_teachers_stop_short(tmp_path):
    # An action 200 times dearer and no l1 term: pushing to the goal costs more than stopping short.
    task = puck_file(tmp_path, "costly", penalty="l2", l1=0.0, action_weight=2.0)
    run, _ = train(tmp_path, task, "trajopt", 4)
    report = diagnose(run)
    for name in ("east", "west"):
        c = report.condition(name)
        assert not c.success and "cost_scale" in c.causes, c.findings
        assert c.measurements["cost_probe"]["cost"] > c.measurements["cost_probe"]["teacher_cost"]
    assert report.suggestions[0].setting == "cost.action.weights" and report.suggestions[0].value == 0.2


def test_a_policy_without_memory_on_a_memory_task(tmp_path):
    run, printed = train(tmp_path, puck_file(tmp_path, "cue"), "feedforward", 3)
    report = diagnose(run)
    assert report.task_kind == "memory_needed" and report.failing
    for c in report.failing:
        assert "no_memory" in c.causes
    assert report.suggestions[0].setting == "method" and report.suggestions[0].value == "memory"
    assert "--method memory" in printed  # the end of train printed it too


def test_the_policy_findings_are_the_runs_own_diagnostics(tmp_path):
    """A short run of the task files' method (mirror-descent GPS with
    memory): what a failing condition's findings quote is what results.json
    recorded, and the memory of a condition is compared with the others'."""
    run, _ = train(tmp_path, puck_file(tmp_path, "cue"), "mdgps", 3)
    report = diagnose(run)
    last = json.loads((run / "results.json").read_text())["iterations"][-1]["diagnostics"]
    assert report.memory.startswith(("the conditions' memories separate", "some conditions' memories merge"))
    checked = [m for m, c in enumerate(report.conditions) if not c.success and c.teacher_reaches]
    assert checked, "3 iterations: the teachers reach, the policy not yet (the test needs such a condition)"
    for m in checked:
        c = report.conditions[m]
        assert c.measurements["imitation_error_samples"] == pytest.approx(last["imitation_error_samples"][m])
        assert c.measurements["imitation_error_rollout"] == pytest.approx(last["imitation_error_rollout"][m])
        assert any(f.startswith("policy:") for f in c.findings)
        assert any(f.startswith("memory:") for f in c.findings)
        assert c.measurements["memory_nearest"] in {"east", "west"} - {c.name}


def test_model_gains_are_the_models_acceleration_per_unit_of_action(tmp_path):
    from memgps.tasks.registry import build_task

    task = build_task("mujoco", {"file": str(puck_file(tmp_path, "cue"))})
    np.testing.assert_allclose(model_gains(task), [2.0, 2.0], rtol=1e-6)  # 1 / mass


# --------------------------------------------------------------------------- #
# Slow: full runs of the task suite
# --------------------------------------------------------------------------- #
@pytest.mark.slow
@pytest.mark.parametrize("task_file", sorted((EXAMPLES / "task_suite").glob("*.toml")), ids=lambda p: p.stem)
def test_diagnose_a_full_run_of_each_suite_task(task_file, tmp_path):
    out = tmp_path / "run"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli_main(["train", "--task-file", str(task_file), "--seed", "0",  # the task files' method
                         "--out", str(out), "--no-plots", "--no-progress"]) == 0
    report = diagnose(out)
    assert report.task_kind == "memory_needed"
    for c in report.conditions:
        if c.success:
            assert c.teacher_reaches and c.causes == () and c.findings == (), c
        else:
            assert c.findings and c.causes, c
    if report.failing:
        assert report.suggestions or report.checks
        assert "diagnosis of" in printed.getvalue()
    else:
        assert "diagnosis" not in printed.getvalue()


def test_suggested_commands_name_the_task_file_as_typed_here(tmp_path, monkeypatch):
    from memgps.experiments.diagnose import shown_path

    (tmp_path / "tasks").mkdir()
    monkeypatch.chdir(tmp_path)
    assert shown_path(str(tmp_path / "tasks" / "my_task.toml")) == "tasks/my_task.toml"
    assert shown_path("/elsewhere/my_task.toml") == "/elsewhere/my_task.toml"  # outside the working folder


def test_a_condition_held_for_most_of_the_last_third_and_lost_at_the_end_was_lost_late():
    # The Reacher's seed 117 of round 4 (docs/results.md): solved from
    # iteration 10 to 43, lost at 44. Its distance is flat at the end only
    # because it was below the threshold; "stopped improving" was wrong.
    from memgps.experiments.diagnose import _progress

    n, names = 45, ["east", "west"]
    solved_west = [10 <= i < n - 1 for i in range(n)]
    iterations = [{"distance": [0.001, 0.001 if ok else 0.3], "success": [True, ok]} for ok in solved_west]
    stalled, text = _progress(iterations, np.array([True, False]), names)
    assert stalled is True
    assert "lost west late" in text and "at 14 of 15" in text
    assert "stayed flat" not in text

    # A condition solved at only a few late iterations is not "lost late".
    flicker = [i in (40, 42) for i in range(n)]
    iterations = [{"distance": [0.001, 0.001 if ok else 0.3], "success": [True, ok]} for ok in flicker]
    stalled, text = _progress(iterations, np.array([True, False]), names)
    assert "lost" not in text


def test_a_condition_that_succeeds_at_the_end_but_failed_late_is_unsteady_tip_or_near_miss():
    # The Reacher's seeds 101 and 102 of issue 25's round 8 (docs/results.md):
    # all 4 targets at the last iteration, one lost at one of the two before.
    from types import SimpleNamespace

    from memgps.experiments.diagnose import _Condition, _progress, _unsteady

    n, threshold = 45, 0.02
    config = SimpleNamespace(memory=SimpleNamespace(initial_codes=0.0))

    def run(distances):  # distances of one condition per iteration
        return [{"distance": [d], "success": [d < threshold]} for d in distances]

    tip = run([0.3] * 10 + [0.001] * 33 + [0.21, 0.001])  # far off at iteration 43, back at 44
    g = _Condition()
    _unsteady(g, 0, tip, threshold, None, config, memory_dim=4)
    assert g.causes == ["unsteady"] and g.measurements["unsteady_tips"] == 1
    assert "not stable" in g.findings[0] and "a tip, up to 10.5 thresholds off" in g.findings[0]
    assert [s.setting for _, s in g.suggestions] == ["memory.initial_codes"]  # the runs without codes
    g = _Condition()
    _unsteady(g, 0, tip, threshold, None, SimpleNamespace(memory=SimpleNamespace(initial_codes=2.0)), memory_dim=4)
    assert g.suggestions == [] and g.causes == ["unsteady"]
    stalled, text = _progress(tip, np.array([True]), ["east"])
    assert stalled is None and "not stable" in text

    hover = run([0.3] * 30 + [0.03, 0.05, 0.01, 0.011, 0.012] * 3)  # near misses, at none of the last 3
    teachers = np.r_[np.full(30, 0.001), np.linspace(0.002, 0.04, 15)][:, None]
    g = _Condition()
    _unsteady(g, 0, hover, threshold, teachers, config, memory_dim=4)
    assert g.measurements["unsteady_failures"] == 6 and g.measurements["unsteady_tips"] == 0
    assert "but at none of the last 3" in g.findings[0] and "near miss (1.5-2.5 thresholds off)" in g.findings[0]
    assert "teachers drifted out to 2.0 thresholds" in g.findings[0] and g.suggestions == []
    assert "not stable" not in _progress(hover, np.array([True]), ["east"])[1]

    steady = run([0.3] * 10 + [0.001] * 35)
    g = _Condition()
    _unsteady(g, 0, steady, threshold, None, config, memory_dim=4)
    assert g.causes == [] and g.findings == []


@pytest.mark.parametrize("method, proposed", [("memory", "mdgps"), ("feedforward", "mdgps_feedforward"),
                                              ("hybrid", None)])
def test_a_badmm_teacher_stuck_at_the_step_floor_gets_mirror_descent_proposed(method, proposed):
    # The Pusher's "low" in BADMM runs: its step multiplier at the floor, its
    # distance flat; MDGPS (no policy weight on its teachers) freed it.
    from memgps.experiments.config import resolve
    from memgps.experiments.diagnose import _Condition, _teacher_causes

    config = resolve({"task": "nav2d", "method": method})
    floor = config.trajopt.min_step_mult
    iterations = [{"step_mult": [floor, 1.0]} for _ in range(30)]
    series = np.full((30, 2), 0.2)
    g, checks = _Condition(), []
    _teacher_causes(g, 0, None, config, None, 0.2, 0.05, series, iterations, True, checks, None)
    assert "steps_stopped" in g.causes
    methods = [s.value for _, s in g.suggestions if s.setting == "method"]
    assert methods == ([proposed] if proposed else [])
    assert any("--method trajopt" in c for c in checks)  # the check stays
    # First proposed: the steps judged on the cost alone (the reference's rule, not the task files', ran here).
    assert [(p, s.value) for p, s in g.suggestions if s.setting == "badmm.step_measure"] == [(1, "cost")]
    judged_on_cost = resolve({"task": "nav2d", "method": method, "badmm": {"step_measure": "cost"}})
    g, checks = _Condition(), []
    _teacher_causes(g, 0, None, judged_on_cost, None, 0.2, 0.05, series, iterations, True, checks, None)
    assert "steps_stopped" in g.causes and not [s for _, s in g.suggestions if s.setting == "badmm.step_measure"]
    # With a set-up cause found first (the initial teachers' gains off), the set-up is the fix.
    g, checks = _Condition(), []
    g.add("gains", "the initial teachers were built on the wrong gains")
    _teacher_causes(g, 0, None, config, None, 0.2, 0.05, series, iterations, True, checks, None)
    proposed_settings = [s.setting for _, s in g.suggestions]
    assert "steps_stopped" in g.causes and not {"method", "badmm.step_measure"} & set(proposed_settings)


def test_a_stuck_badmm_teacher_that_left_its_kl_allowance_unused_is_named_held_by_the_policy():
    # The Pusher's "low" on the second machine's seed 101 (docs/tasks/mujoco_task.md):
    # allowed 150-300 nats early on, its step took 20-113 (constraint inactive),
    # then its multiplier sat at the floor. No step size would have moved it.
    from memgps.experiments.config import resolve
    from memgps.experiments.diagnose import _Condition, _teacher_causes

    config = resolve({"task": "nav2d", "method": "memory", "badmm": {"step_measure": "cost"}})
    floor = config.trajopt.min_step_mult

    def report(status, kl, target):
        return {"status": [status, "converged"], "kl": [kl, 3.0], "kl_target": [target, 3.0]}

    early = [report("constraint_inactive", kl, target) for kl, target in ((113.0, 150.0), (63.0, 300.0), (47.0, 300.0),
                                                                         (28.0, 168.0), (22.0, 115.0))]
    late = [report("converged", 3.0, 3.0) for _ in range(25)]
    iterations = [{"iteration": i, "step_mult": [floor if i >= 5 else 5.0, 1.0], "trajopt": r}
                  for i, r in enumerate(early + late)]
    series = np.full((30, 2), 0.2)
    g, checks = _Condition(), []
    _teacher_causes(g, 0, None, config, None, 0.2, 0.05, series, iterations, True, checks, None)
    text = " ".join(g.findings)
    assert "steps_stopped" in g.causes and g.measurements["unused_step_iterations"] == 5
    assert "from iteration 0 on" in text and "up to 300 nats, they took at most 113" in text
    assert "the pull toward the policy held them" in text

    # Four such iterations are what solved conditions have too (2-4 on average): the hedged wording.
    g, checks = _Condition(), []
    _teacher_causes(g, 0, None, config, None, 0.2, 0.05, series, iterations[1:], True, checks, None)
    assert g.measurements["unused_step_iterations"] == 4
    assert "likely holding them toward the policy" in " ".join(g.findings)

    # With the allowance used in every iteration, the old, hedged wording.
    used = [{"iteration": i, "step_mult": [floor, 1.0], "trajopt": report("converged", 3.0, 3.0)} for i in range(30)]
    g, checks = _Condition(), []
    _teacher_causes(g, 0, None, config, None, 0.2, 0.05, series, used, True, checks, None)
    assert g.measurements["unused_step_iterations"] == 0
    assert "likely holding them toward the policy" in " ".join(g.findings)


def test_the_step_ceiling_of_an_mdgps_run_is_the_smaller_of_its_two():
    from memgps.experiments.config import resolve
    from memgps.experiments.diagnose import _step_ceiling

    assert _step_ceiling(resolve({"task": "nav2d", "method": "mdgps", "mdgps": {"max_step_mult": 2.0}})) == 2.0
    assert _step_ceiling(resolve({"task": "nav2d", "method": "mdgps"})) == 10.0  # trajopt's
    assert _step_ceiling(resolve({"task": "nav2d", "method": "memory", "mdgps": {"max_step_mult": 2.0}})) == 10.0


def test_a_feedforward_run_gets_the_memory_method_of_its_own_algorithm_proposed():
    from memgps.experiments.diagnose import _with_memory

    assert _with_memory("feedforward") == "memory" and _with_memory("mdgps_feedforward") == "mdgps"
    assert _with_memory("lstm") == "memory"  # BADMM's
