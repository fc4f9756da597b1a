r"""Why a run did not train: a diagnosis of a run folder, per condition, in plain words.

A run that fails a condition can fail in three places, and each needs a
different setting changed:

* **the teachers** (the linear-Gaussian controllers, one per condition) do
  not reach the goal: then no policy trained on them can. The diagnosis
  rolls each teacher out noise-free and looks for the cause: actions at the
  actuator limits for much of the horizon (torque limits), the metric site
  still approaching the target at the last step (the horizon, or a target
  out of reach with these limits), joints pushing into the end of their
  range (a target out of reach), initial teachers built on a wrong guess of the
  action-to-acceleration gains, a cost that prefers stopping short (the
  same actions scaled up end closer but cost more), an exploration variance
  far from the actuators' range, or KL steps that stopped paying off in a
  BADMM run (the teachers held toward the policy: check with
  ``--method trajopt``);
* **the policy** does not imitate them: from the run's per-iteration
  diagnostics (:mod:`memgps.experiments.diagnostics`: whitened errors, 1 =
  one teacher standard deviation), it imitates loosely even on the
  teachers' samples, or imitates there but drifts on its own rollout;
* **the memory**: in the policy's own noise-free rollout, a failing
  condition's memory states stay next to another condition's after step 0,
  so the policy treats the two alike.

It also judges the task itself, by rollouts: a task whose conditions look
the same to the policy at every step under identical actions cannot be
solved by any policy (the cue never reaches it); one whose conditions look
the same after step 0, or whose teachers meet one observation with
different actions, needs memory; any other can be solved without it
(``--method feedforward``). And it says whether the run stopped improving
(success and distances flat over the last third of the iterations), or
lost late a condition it had held for most of that third; and, of the
conditions that succeed at the end, which failed in that third all the
same (*unsteady*: tips far off and back, or near misses at the threshold).

From all of that it picks the one or two settings most likely to help, with
the values to try, as the lines to add to a task file's ``[training]`` table
(or to a file given with ``--config``), or to the task file itself.

::

    from memgps.experiments.diagnose import diagnose
    report = diagnose("runs/puck_goals-memory-seed1")
    print(report.text())

Every threshold below is a named constant, with the runs it was chosen on
(the task files of ``examples/task_suite`` and ``examples/reacher_cue.toml``,
memory and trajopt runs, seeds 0-4, default and tuned settings).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memgps.core.lqr import SolveStatus
from memgps.errors import RunFolderError
from memgps.experiments.sweep import STABLE_LAST

# --------------------------------------------------------------------------- #
# Thresholds
# --------------------------------------------------------------------------- #
# "The task-suite runs" below are the memory runs (BADMM, seeds 0-4) of
# examples/task_suite/puck_goals.toml, pusher_reach.toml (measured gains)
# and examples/reacher_cue.toml without its [training] table, with the
# default settings and with the Reacher's tuned ones: 30 runs, 110
# conditions, of which 82 with teachers that reached their goals.

SATURATION_LEVEL = 0.98
"""An action saturates when it is within 2% of an actuator's half-range of
its limit, or beyond it (the simulator clips it)."""

SATURATED_SHARE = 0.5
"""The teachers saturate "for much of the horizon" when at least this share
of the applied steps has an actuator at its limit. In the task-suite runs,
teachers that reached their goals saturated on at most 39% of the steps
(the puck's 2 N motors push at the limit while accelerating), those that did
not on at most 18%; a puck whose goal is 10 m away saturates on 78%."""

LATE_FRACTION = 0.1
"""The last tenth of the horizon, where a teacher that has arrived no longer
moves toward the target."""

STILL_APPROACHING = 0.05
"""A teacher is still approaching at the end when it makes at least this
share of its whole progress toward the target during the last tenth of the
horizon. A steady approach makes 10%; none of the 82 teachers that reached
their goals in the task-suite runs made more than 3%, and 24 of the 28 that
did not made at most 1% (they had stopped short)."""

JOINT_AT_LIMIT = 0.02
"""A joint ends "at its limit" within 2% of its range of either end."""

PUSHING_INTO = 0.1
"""... and pushes into it when its actuator's mean action over the last
tenth of the horizon points at that end with a tenth of its half-range or
more. (The Pusher's elbow and wrist start at the end of their range; the
teachers that stopped short there pushed into it with 2-4%, or away from
it, and trajectory optimization alone took the same conditions to their
goals: resting at a limit is no sign of a target out of reach.)"""

GAINS_OFF = 5.0
"""The initial teachers' guess of the action-to-acceleration gains
(``teacher.gains``) is wrong when it is this factor or more away from the
model's own, measured at the start: the Reacher's 200 on the Pusher arm
(whose gains are 1-25) is 8-190 times off and left 2 of 3 trajectory
optimizations short after 30 iterations; gains measured from the model
(within 1.5 times of these) reached all 3 in 10."""

EXPLORATION_NARROW = 0.02
"""``teacher.init_var`` explores too little when its standard deviation is
below 2% of an actuator's half-range (the task files here explore at 20-45%)."""

STEP_FLOOR_SHARE = 0.5
"""The KL steps of a failing teacher have stopped paying off when its step
multiplier sat at ``trajopt.min_step_mult`` for half of the last third of
the iterations or more. The Pusher's teacher of "low" sat there from
iteration 6 on, 0.21 from its goal, in every BADMM run, while trajectory
optimization alone (``--method trajopt``, seeds 0 and 1) took it to the
goal in 11-12 iterations, its multiplier at the ceiling. No single setting
freed it (``trajopt.min_step_mult`` 0.1 and 1, ``trajopt.kl_step`` 1,
``badmm.init_policy_weight`` 0.001, ``badmm.max_policy_weight`` 0.03,
seeds 0-1). Mirror-descent GPS, whose teachers no policy weight holds
(only a KL step around the policy), was stable on all 11 Pusher seeds it
ran (tuning seeds 0-9 and 17; BADMM: 26 of seeds 0-29, this teacher in
most failures; 2026-12-24, docs/tasks/mujoco_task.md): a difference the
seeds alone could give, but the one algorithm without that pull. So the
diagnosis proposes it (at twice the samples per iteration) and the check.
What froze that teacher was the step rule: BADMM's judges a step on the
cost plus the KL to a policy that moves in between, and it had cut the
multiplier to its floor within 3 iterations; judged on the cost alone
(``badmm.step_measure = "cost"``, the task files' default since) the four
failing seeds were stable. So the diagnosis proposes that first, to runs
with the reference's rule. (Teachers that reach their goals sit at the
floor too, once converged: the sign counts only for a teacher that fails.)"""

UNUSED_ALLOWANCE_MIN = 5
"""A failing BADMM teacher at its step floor was *held by the policy* when, in
at least this many iterations, its step stayed inside its KL allowance (the
constraint inactive): the optimum of its cost plus ``nu_t KL(p || pi)`` lay
inside the allowance, so no larger step would have moved it further. The
Pusher's "low" teacher on the second machine's seed 101 (2026-12-25,
docs/tasks/mujoco_task.md): allowed 150-300 nats in iterations 1-7, it took
20-113 and stayed at the start, 11 such iterations in all; with ``nu`` held
at 1e-4 it reached the goal by iteration 6. Conditions that were solved had
2-4 such iterations on average (398 of them, task-file runs of that
machine), mostly early, while their allowance was largest: hence 5."""

SET_UP_CAUSES = ("gains", "joint_limits", "torque_limits", "cost_scale")
"""Causes in the task's set-up that also leave a teacher's steps at the floor:
with one of them found, the fix is the set-up, not another algorithm."""

STEP_CEILING_SHARE = 0.5
"""A teacher is held back by the size of its KL steps when its multiplier
sat at ``trajopt.max_step_mult`` for half of the last third of the
iterations or more while it was still improving."""

IMPROVING = 0.2
"""A distance is still improving when its median over the last third of the
iterations is at least 20% below its median over the third before."""

STALL_MIN_ITERATIONS = 6
"""Fewer iterations than this are too few to call a run flat."""

LOST_LATE_FRACTION = 0.5
"""A condition that fails at the last iteration but was solved at this
fraction of the last third of the iterations or more was *lost late*: the
run is unsteady, not flat (on the task-file suite, seeds that held a
condition for 10-30 iterations and lost it in the last 1-3,
docs/results.md), and more iterations would not fix it."""

DRIFT_ERROR = 10.0
"""The policy drifts on its own rollout when its imitation error there is
at least 10 teacher standard deviations (and :data:`DRIFT_RATIO` times its
error on the samples). In the task-suite runs the 65 conditions the policy
solved had errors of 0.5-9.1 on its own rollout; of the 18 it failed
although the teachers reached, 13 had 12-166, and 4 of the other 5 (3.4-8.0)
were near misses, within twice the threshold."""

DRIFT_RATIO = 3.0
"""... and at least 3 times its error on the teachers' samples (which was
1.4-3.6 in those 13)."""

LOOSE_IMITATION = 2.5
"""The policy imitates loosely when its error on the teachers' own samples
is above 2.5 teacher standard deviations: with the tuned settings the
solved conditions' errors were 0.7-2.3; with the defaults 1.9-4.3, failing
and succeeding alike."""

MEMORY_MERGED = 0.25
"""Two conditions' memories have merged when their mean distance after
step 0 is below a quarter of the memory's RMS size. In the task-suite runs
that solved every condition, every pair of conditions stayed 1.0 or more
apart; each of the 18 pairs below 0.25 included a failing condition (in 6
one was solved and one failed: the policy took both to the same goal)."""

MEMORY_SILENT = 1e-3
"""Memory states whose RMS size stays below this are not used at all."""

SAME_OBSERVATION = 1e-6
"""Two observations are the same when they differ by less than a
millionth of each entry's spread (identical simulations give equal bits)."""

OBSERVATIONS_APART = 0.1
"""Two observations are told apart when some entry differs by a tenth of
its spread over the teachers' rollouts (the policy standardizes its inputs
per entry). With :data:`ACTIONS_DIFFER` it finds nav2d's conflict (two
starts' teachers at the shared target, about to head back to different
starts) and none on the point mass, whose conditions share their goal."""

ACTIONS_DIFFER = 0.5
"""Two teacher actions differ when some entry differs by half of its
spread over the teachers' rollouts."""

COST_PROBE_FACTORS = (0.5, 0.75, 1.25, 1.5, 2.0, 3.0, 5.0)
"""A failing teacher's actions are replayed scaled by these factors to see
whether the cost prefers where it stopped."""

COST_PROBE_CLOSER = 0.7
"""A scaled replay counts as closer when its distance is below 70% of the teacher's."""

COST_MARGIN = 0.1
"""... and the cost prefers where the teacher stopped when the closer
replay costs 10% (of the teacher's cost's size) more. A replay is open
loop, so a poor trajectory, and small differences say nothing: in 60-odd
Pusher memory runs (seeds 0-4, a dozen settings), the closer replays of
the teachers that stopped short cost between 2% less and 1% more, and
trajectory optimization alone (seeds 0 and 1 checked) took those teachers
to their goals under the same cost. (A puck whose action weight was raised 200-fold stopped
0.23 short; its replays near the goal cost 2-3 times more.)"""

NEAR_MISS = 2.0
"""A condition missed by less than twice its threshold is a near miss."""

TIP_RATIO = 3.0
"""A condition that succeeds at the end but failed at iterations of the
last third is *unsteady*; a failure there farther than this many
thresholds from the goal is a *tip* (the Reacher's seed 101 of issue 25's
round 8, docs/results.md: two conditions 10.4 and 10.6 thresholds off at
one iteration each, within half a threshold at every other of the last
15; on the task files such tips were a condition's memory tipping into
another's on the policy's own rollout), one closer a near miss at the edge
of the threshold (seeds 102 and 103: one condition 1.0-2.6 and 1.0-1.6
thresholds off at 6 and 4 of the last 15, and that condition's teachers
drifting out to 2.2 and 1.6 thresholds over the same iterations)."""

TEACHER_DRIFT = 0.5
"""An unsteady condition's teachers drifted with it when they ended more
than half a threshold from the goal at an iteration of the last third
(the Reacher's seeds 102 and 103 above: 2.2 and 1.6; the teachers of the
conditions that held at every one of those iterations, at most 0.0-0.27)."""

CODES_TRY = 2.0
"""The ``memory.initial_codes`` to try when a condition tips: with it the
task files' memory runs were stable on 196 of 200 tuning runs against 189
and on 30 of 30 fresh evaluation runs (round 8, docs/results.md)."""

KL_STEP_TRY = 1.0
"""The ``trajopt.kl_step`` to try when the teachers reach but the policy
drifts from them or merges conditions: with it and twice the iterations,
puck_goals memory runs solved 19 of 20 conditions on seeds 0-4 (4 of 5
seeds all), against 12 of 20 (no seed all) with the default 0.2 and 15
iterations. It alone solved 15 of 20 (one seed all); twice the iterations
alone, ``memory.action_cost`` 0.1, ``badmm.max_policy_weight`` 1 or
``policy.train_iterations`` 1000 alone left conditions failing on both
seeds tried (1, 2). The Reacher's tuned settings use it too. Runs already
at 1 or more get no such suggestion."""

MEMORY_ACTION_COST_TRY = 0.1
"""The ``memory.action_cost`` to try when the policy's memory drifts from
the teachers': the Reacher's tuned settings use it (docs/robustness.md
found it on nav2d); on puck_goals, with ``trajopt.kl_step`` 1, it solved 17
of 20 conditions where twice the iterations solved 19, so it comes after them."""


# --------------------------------------------------------------------------- #
# Results
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Suggestion:
    """A setting to try.

    Attributes:
        setting: its dotted name: a run setting (``trajopt.kl_step``,
            ``iterations``) or, with ``in_task_file``, a key of the task
            file (``time.horizon``, ``teacher.gains``).
        value: the value to try.
        current: the run's value.
        reason: why, in a few words.
        in_task_file: a key of the task file rather than a run setting.
    """

    setting: str
    value: Any
    current: Any
    reason: str
    in_task_file: bool = False

    def line(self) -> str:
        """The TOML line that sets it (a run setting: in the ``[training]``
        table or a ``--config`` file; a task-file key: in its table, see :meth:`table`)."""
        key = self.setting.rsplit(".", 1)[-1] if self.in_task_file else self.setting
        return f"{key} = {_toml_value(self.value)}"

    @property
    def table(self) -> str | None:
        """The task file's table of a task-file key (``"time"``), else None."""
        return self.setting.rsplit(".", 1)[0] if self.in_task_file and "." in self.setting else None


@dataclass(frozen=True)
class ConditionDiagnosis:
    """One condition's findings.

    Attributes:
        name: the condition's name.
        success: whether the run's final evaluation succeeded on it.
        distance: its final distance.
        threshold: its success threshold.
        teacher_distance: the teachers' noise-free distance (None: no teachers).
        teacher_reaches: whether it is below the threshold (None: no teachers).
        causes: short codes of what was found. The teachers' first (a
            wrong set-up: ``gains``; what their rollout shows:
            ``joint_limits``, ``torque_limits``, ``cost_scale``,
            ``not_found``, ``still_approaching``, ``exploration``; how
            their optimization went: ``steps_stopped``, ``step_size``,
            ``still_learning``, ``short_run``, ``teacher_stuck``), then the
            policy's (``no_memory``, ``drift``, ``loose_imitation``,
            ``near_miss``), then the memory's (``memory_merged``,
            ``memory_silent``); ``unexplained`` when none of them applies. Only a failing condition has these; the
            policy's and the memory's only when its teachers reach. A
            condition that succeeds at the end but failed at iterations of
            the last third has ``unsteady`` (:data:`TIP_RATIO`).
        findings: the same in plain words, one sentence each.
        measurements: the numbers behind them.
    """

    name: str
    success: bool
    distance: float
    threshold: float
    teacher_distance: float | None
    teacher_reaches: bool | None
    causes: tuple[str, ...]
    findings: tuple[str, ...]
    measurements: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Diagnosis:
    """What :func:`diagnose` found in a run folder.

    Attributes:
        run_dir: the folder.
        task: the task's name; method, seed, status: the run's.
        iterations: finished iterations (of ``planned``).
        conditions: one :class:`ConditionDiagnosis` each.
        task_kind: ``"indistinguishable"`` (no policy can tell some
            conditions apart), ``"memory_needed"`` (some look alike after
            step 0, or the teachers meet one observation with different
            actions), ``"reactive"`` (a policy without memory can tell them
            apart wherever the teachers act differently), or None (one
            condition).
        task_findings: what the rollouts say about the task, in plain words.
        memory: whether the conditions' memories separate after step 0 in
            the policy's own rollout, in words (None: no memory states).
        stalled: the run stopped improving, or lost late a condition it had
            held, while a condition fails (None: too few iterations, or
            nothing fails).
        progress: the progress over the run, in plain words.
        suggestions: the one or two settings most likely to help.
        checks: commands that tell causes apart (e.g. ``--method trajopt``).
        apply: how to apply the suggestions (lines and a command).
    """

    run_dir: str
    task: str
    method: str
    seed: int
    status: str
    iterations: int
    planned: int
    conditions: tuple[ConditionDiagnosis, ...]
    task_kind: str | None
    task_findings: tuple[str, ...]
    memory: str | None
    stalled: bool | None
    progress: str
    suggestions: tuple[Suggestion, ...]
    checks: tuple[str, ...]
    apply: tuple[str, ...]

    @property
    def all_success(self) -> bool:
        return all(c.success for c in self.conditions)

    @property
    def failing(self) -> tuple[ConditionDiagnosis, ...]:
        return tuple(c for c in self.conditions if not c.success)

    def condition(self, name: str) -> ConditionDiagnosis:
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(f"no condition {name!r}; the run's conditions: {[c.name for c in self.conditions]}")

    def text(self) -> str:
        """The diagnosis as plain text (what ``memgps diagnose`` prints)."""
        ok = sum(c.success for c in self.conditions)
        lines = [f"diagnosis of {self.run_dir}: task {self.task}, method {self.method}, seed {self.seed}, "
                 f"{self.iterations} of {self.planned} iterations ({self.status})",
                 f"result: {ok} of {len(self.conditions)} conditions succeed"
                 + (f"; failing: {', '.join(c.name for c in self.failing)}" if self.failing else "")]
        lines += [f"task: {line}" for line in self.task_findings]
        if self.memory:
            lines.append(f"memory: {self.memory}")
        width = max(len(c.name) for c in self.conditions)
        for c in self.conditions:
            verdict = "succeeds" if c.success else "FAILS"
            lines.append(f"{c.name:{width}s}  {verdict}: distance {c.distance:.4g} (threshold {c.threshold:.4g})")
            lines += [f"{'':{width}s}    {finding}" for finding in c.findings]
        lines.append(f"progress: {self.progress}")
        if self.suggestions:
            lines.append("what to try, most likely first:")
            for k, s in enumerate(self.suggestions, 1):
                if s.setting == "method":
                    lines.append(f"  {k}. --method {s.value}   (now {s.current}): {s.reason}")
                    continue
                where = f"[{s.table}] " if s.table else ""
                lines.append(f"  {k}. {where}{s.line()}   (now {_toml_value(s.current)}): {s.reason}")
            lines += [f"  {line}" for line in self.apply]
        elif self.failing and self.task_kind != "indistinguishable":
            lines.append("what to try: no setting stands out from these signs"
                         + ("; first run the check below" if self.checks else ""))
        if self.checks:
            lines.append("to tell the causes apart:")
            lines += [f"  {check}" for check in self.checks]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (``memgps diagnose --json``), with the text."""
        return {**dataclasses.asdict(self), "all_success": self.all_success, "text": self.text()}


# --------------------------------------------------------------------------- #
# Entry points
# --------------------------------------------------------------------------- #
def diagnose(run_dir: str | Path) -> Diagnosis:
    """The :class:`Diagnosis` of the run in ``run_dir``.

    Rebuilds the run's task from the folder (a task file's copy), loads the
    teachers from ``checkpoint.npz`` and the policy's last evaluation
    rollout from ``final_rollouts.npz``; a few dozen noise-free rollouts, a
    second or two.

    Raises:
        RunFolderError: ``run_dir`` is not a run folder, or holds no
            finished iteration; the message names the path.
    """
    from memgps.experiments.evaluation import run_folder_argument
    from memgps.experiments.run_folder import CONFIG_FILE, RESULTS_FILE, load_folder_config, load_results, load_run_config

    path = run_folder_argument(run_dir)
    if not path.exists():
        raise RunFolderError(f"run folder {str(path)!r} does not exist")
    if not path.is_dir():
        raise RunFolderError(f"{str(path)!r} is not a folder: give a run folder")
    if not (path / RESULTS_FILE).is_file() and (path / CONFIG_FILE).is_file():
        raise RunFolderError(f"{path} holds a run that has not finished its first iteration (no {RESULTS_FILE}): "
                             f"there is nothing to diagnose yet (continue it with: memgps train --resume {path})")
    results = load_results(path)
    if not results["iterations"]:
        raise RunFolderError(f"{path} holds no finished iteration (status {results.get('status')!r}): "
                             "the run stopped before its first iteration; there is nothing to diagnose")
    config = load_folder_config(path)
    source = _task_source(load_run_config(path), results)
    task, layout, teachers = _rebuild(path, config)
    return _diagnose(str(path), config, source, results, task, layout, teachers, _policy_memory(path, layout))


def diagnose_finished_run(run) -> Diagnosis:
    """The :class:`Diagnosis` of a :class:`~memgps.experiments.runner.Run`
    that has just finished (the end of ``memgps train``): its task and
    teachers are already built, so nothing is loaded but the policy's last
    rollout."""
    path = Path(run.folder.path)
    teachers = getattr(run.algorithm, "controllers", None)
    return _diagnose(str(path), run.task_config, _task_source(run.config, run.results), run.results, run.task,
                     run.layout, teachers, _policy_memory(path, run.layout))


def _task_source(config, results: dict) -> str | None:
    """The task file the run was made from (None: a registered task)."""
    from memgps.tasks.registry import FILE_TASK

    if config.task != FILE_TASK:
        return None
    recorded = results.get("task_file")
    if isinstance(recorded, dict) and recorded.get("source"):
        return shown_path(recorded["source"])
    file = config.task_options.get("file")
    return shown_path(file) if file else None


def shown_path(path: str) -> str:
    """``path`` as a user would type it here: relative to the working folder
    when it lies inside it (runs record task files with absolute paths)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except (ValueError, OSError):
        return str(path)


def _rebuild(path: Path, config):
    """The run's task (its last conditions), layout and teachers (None when
    the method has none or the checkpoint cannot be read)."""
    from memgps.algorithms.local_models import layout_for
    from memgps.algorithms.registry import get_method
    from memgps.core.state import load_tree
    from memgps.experiments.config import build_run_task
    from memgps.experiments.run_folder import CHECKPOINT_FILE
    from memgps.tasks.registry import build_task

    task = build_run_task(config)
    checkpoint = path / CHECKPOINT_FILE
    state = None
    if checkpoint.is_file():
        try:
            state = load_tree(checkpoint)
        except ValueError:
            state = None
    if isinstance(state, dict) and state.get("task_options") is not None:  # fresh conditions: the last set
        options = dict(state["task_options"])
        if "file" in config.task_options:
            options["file"] = config.task_options["file"]
        task = build_task(config.task, options)
    layout = layout_for(task, config.memory_dim, config.memory.noise_var)
    teachers = None
    if isinstance(state, dict) and "algorithm" in state:
        algorithm = get_method(config.method).build(config, task, layout)
        if getattr(algorithm, "controllers", None) is not None:
            try:
                algorithm.load_state_dict(state["algorithm"])
                teachers = algorithm.controllers
            except (KeyError, IndexError, TypeError, ValueError, RuntimeError):
                teachers = None
    return task, layout, teachers


def _policy_memory(path: Path, layout) -> np.ndarray | None:
    """``(M, T, dH)``: the memory of the policy's last noise-free evaluation rollout."""
    from memgps.experiments.run_folder import ROLLOUTS_FILE

    file = path / ROLLOUTS_FILE
    if not layout.memory_dim or not file.is_file():
        return None
    try:
        with np.load(file, allow_pickle=False) as data:
            memory = np.asarray(data["memory"], dtype=float)
    except (OSError, ValueError, KeyError):
        return None
    return memory if memory.ndim == 3 and memory.shape[-1] == layout.memory_dim else None


# --------------------------------------------------------------------------- #
# The diagnosis
# --------------------------------------------------------------------------- #
@dataclass
class _Condition:
    """What is being gathered about one condition."""

    causes: list[str] = field(default_factory=list)
    findings: list[str] = field(default_factory=list)
    measurements: dict[str, Any] = field(default_factory=dict)
    suggestions: list[tuple[int, Suggestion]] = field(default_factory=list)

    def add(self, cause: str, finding: str) -> None:
        self.causes.append(cause)
        self.findings.append(finding)

    def suggest(self, priority: int, suggestion: Suggestion | None) -> None:
        if suggestion is not None:
            self.suggestions.append((priority, suggestion))


def _diagnose(run_dir: str, config, source: str | None, results: dict, task, layout, teachers,
              policy_memory: np.ndarray | None) -> Diagnosis:
    from memgps.algorithms.registry import get_method

    iterations = results["iterations"]
    last = iterations[-1]
    names = list(results.get("conditions") or task.condition_names())
    M = len(names)
    thresholds = np.asarray(results.get("thresholds") or task.thresholds(np.arange(M)), dtype=float)
    distance = np.asarray(last["distance"], dtype=float)
    success = np.asarray(last["success"], dtype=bool)
    method = get_method(config.method)
    has_policy = method.policy_kind(config) is not None
    badmm_like = "nu_mean" in last
    diagnostics = last.get("diagnostics", {})
    gathered = [_Condition() for _ in range(M)]
    checks: list[str] = []

    teacher = _teacher_rollout(task, layout, teachers) if teachers is not None else None
    if teacher is not None:
        teacher_distance = teacher["distance"]
    elif "teacher_distance" in diagnostics:
        teacher_distance = np.asarray(diagnostics["teacher_distance"], dtype=float)
    elif not has_policy:
        teacher_distance = distance  # trajopt: the evaluation rollout is the teachers'
    else:
        teacher_distance = None
    teacher_series = _teacher_series(iterations, has_policy)

    kind, task_findings = _judge_task(task, teacher, names)
    stalled, progress = _progress(iterations, success, names)

    no_memory = has_policy and not method.memory and method.policy_kind(config) == "mlp"
    for m in range(M):
        g = gathered[m]
        if success[m]:
            _unsteady(g, m, iterations, thresholds[m], teacher_series, config, layout.memory_dim)
            continue
        reaches = None if teacher_distance is None else bool(teacher_distance[m] < thresholds[m])
        if reaches is False:
            _teacher_causes(g, m, task, config, teacher, teacher_distance[m], thresholds[m], teacher_series,
                            iterations, badmm_like, checks, source)
        elif reaches:
            g.findings.append(f"teachers: reach the goal ({teacher_distance[m]:.4g})")
        if kind == "memory_needed" and no_memory:
            g.add("no_memory", "policy: it has no memory, and the task needs it")
            g.suggest(0, Suggestion("method", _with_memory(config.method), config.method, "a policy with memory states"))
        if reaches is not False and has_policy:  # (a policy cannot be expected to do better than its teachers)
            _policy_causes(g, m, diagnostics, config, distance[m], thresholds[m], stalled)
            if layout.memory_dim and policy_memory is not None:
                _memory_causes(g, m, names, policy_memory, success, config)
        if not g.causes:
            g.add("unexplained", f"none of the signs above explains why it ends {distance[m]:.4g} from the goal")

    conditions = tuple(
        ConditionDiagnosis(
            name=names[m], success=bool(success[m]), distance=float(distance[m]), threshold=float(thresholds[m]),
            teacher_distance=None if teacher_distance is None else float(teacher_distance[m]),
            teacher_reaches=None if teacher_distance is None else bool(teacher_distance[m] < thresholds[m]),
            causes=tuple(g.causes), findings=tuple(g.findings), measurements=g.measurements)
        for m, g in enumerate(gathered))
    if kind == "indistinguishable":
        suggestions: tuple[Suggestion, ...] = ()
    else:
        if not success.all() and stalled is not True:
            reason = "the run was still improving at its end" if stalled is False else "a short run"
            for m in np.flatnonzero(~success):
                gathered[m].suggest(2, _times("iterations", config.iterations, 2, reason, integer=True))
        suggestions = _pick([s for g in gathered for s in g.suggestions])
    apply = _how_to_apply(suggestions, config, source, run_dir)
    return Diagnosis(
        run_dir=run_dir, task=getattr(task, "name", config.task), method=config.method, seed=int(config.seed),
        status=str(results.get("status")), iterations=len(iterations), planned=int(config.iterations),
        conditions=conditions, task_kind=kind, task_findings=tuple(task_findings),
        memory=_memory_summary(policy_memory, names) if layout.memory_dim else None, stalled=stalled,
        progress=progress, suggestions=suggestions, checks=tuple(dict.fromkeys(checks)), apply=apply,
    )


def _unsteady(g: _Condition, m: int, iterations: list[dict], threshold: float, teacher_series: np.ndarray | None,
              config, memory_dim: int) -> None:
    """Whether condition ``m``, which succeeds at the end, failed at
    iterations of the last third (*unsteady*), and of which kind: tips far
    off and back, or near misses at the edge of the threshold (see
    :data:`TIP_RATIO`)."""
    n = len(iterations)
    if n < STALL_MIN_ITERATIONS:
        return
    late, _ = _thirds(n)
    D, solved_all = _history(iterations)
    solved = solved_all[late, m]
    if solved.all():
        return
    missed = D[late, m][~solved] / threshold
    tips = int(np.sum(missed > TIP_RATIO))
    last = (f"but at none of the last {STABLE_LAST}" if solved[-STABLE_LAST:].all()
            else f"including one of the last {STABLE_LAST}, so the run is not stable")
    where = f"failed at {int((~solved).sum())} of the last {solved.size} iterations, {last}"
    g.causes.append("unsteady")
    g.measurements.update(unsteady_failures=int((~solved).sum()), unsteady_tips=tips,
                          unsteady_worst=float(np.nanmax(missed)))
    if tips:
        g.findings.append(
            f"unsteady: it {where}; {tips} of them {'a tip' if tips == 1 else 'tips'}, up to {np.nanmax(missed):.1f} "
            "thresholds off and back, the kind that on the task files was its memory tipping into another "
            "condition's on the policy's own rollout")
        if memory_dim and config.memory.initial_codes == 0.0:
            g.suggest(1, Suggestion("memory.initial_codes", CODES_TRY, config.memory.initial_codes,
                                    "a distinct memory code per condition from the start, so that they do not tip"))
        return
    text = (f"unsteady: it {where}, each a near miss ({np.nanmin(missed):.1f}-{np.nanmax(missed):.1f} thresholds "
            "off): the policy holds it only at the edge of the threshold")
    if teacher_series is not None:
        teachers = teacher_series[late, m] / threshold
        g.measurements["unsteady_teacher_worst"] = float(np.nanmax(teachers))
        text += (f"; its teachers drifted out to {np.nanmax(teachers):.1f} thresholds over the same iterations, "
                 "so the policy is as imprecise as they are there"
                 if np.nanmax(teachers) > TEACHER_DRIFT else
                 f"; its teachers stayed within {np.nanmax(teachers):.2f} thresholds: the policy is the imprecise one")
    g.findings.append(text)


# ------------------------------------------------------------- teachers
def _teacher_rollout(task, layout, teachers) -> dict[str, np.ndarray]:
    """The teachers' noise-free rollouts: states, actions, observations,
    extras, distances (and over time, for a final-state metric)."""
    from memgps.sampling import run_augmented

    M = task.num_conditions
    X, U, O, extras = run_augmented(task, np.arange(M), lambda t, x, o: teachers.act(t, x), layout)
    dX, dU, dO = task.state_dim, task.action_dim, task.obs_dim
    out = {"states": X[..., :dX], "actions": U[..., :dU], "observations": O[..., :dO], "extras": extras,
           "distance": np.asarray(task.distance(X[..., :dX], np.arange(M)), dtype=float)}
    out["curve"] = _distance_curve(task, out["states"])
    return out


def _mujoco_task(task):
    """``task`` if it is a MuJoCo task (metric at the last state, a model to inspect), else None."""
    module = sys.modules.get("memgps.tasks.mujoco_task")
    return task if module is not None and isinstance(task, module.MujocoTask) else None


def _distance_curve(task, X: np.ndarray) -> np.ndarray | None:
    """``(M, T)``: the metric as if the episode ended at each step (tasks
    whose metric is the last state's: the MuJoCo tasks)."""
    if _mujoco_task(task) is None:
        return None
    M, T = X.shape[:2]  # every step as the last state of a one-step episode
    return task.distance(X.reshape(M * T, 1, -1), np.repeat(np.arange(M), T)).reshape(M, T)


def _teacher_series(iterations: list[dict], has_policy: bool) -> np.ndarray | None:
    """``(iterations, M)``: the teachers' distance after each iteration."""
    rows = []
    for it in iterations:
        d = it.get("diagnostics", {}).get("teacher_distance") if has_policy else it.get("distance")
        if d is None:
            return None
        rows.append([np.nan if v is None else v for v in d])
    return np.asarray(rows, dtype=float)


def _thirds(n: int) -> tuple[slice, slice]:
    """The last third of ``n`` iterations and the third before it."""
    k = max(1, n // 3)
    return slice(n - k, n), slice(max(0, n - 2 * k), n - k)


def _still_improving(series: np.ndarray) -> bool:
    n = len(series)
    if n < 4:
        return bool(n >= 2 and series[-1] < (1 - IMPROVING) * series[0])
    late, before = _thirds(n)
    a, b = np.nanmedian(series[late]), np.nanmedian(series[before])
    return bool(a < (1 - IMPROVING) * b)


def _teacher_causes(g: _Condition, m: int, task, config, teacher, td: float, threshold: float,
                    series: np.ndarray | None, iterations: list[dict], badmm_like: bool,
                    checks: list[str], source: str | None) -> None:
    """Why condition ``m``'s teacher does not reach its goal: a wrong set-up
    first (the gains guess), then what the rollout shows (the joints' range,
    the actuator limits, the cost, the horizon), then how the optimization
    went (its step sizes, its progress)."""
    g.findings.append(f"teachers: do not reach the goal: their noise-free rollout ends {td:.4g} from it "
                      f"(threshold {threshold:.4g})")
    improving = series is not None and _still_improving(series[:, m])
    g.measurements["teacher_improving"] = improving
    if teacher is not None:
        gains = _gains_mismatch(task, m)
        if gains is not None:
            guess, measured = gains
            g.add("gains", f"the initial teachers were built on teacher.gains = {_short(guess)}, but the model's "
                  f"acceleration per unit of action is {_short(measured)} at the start (off by "
                  f"{_off_by(guess, measured):.0f}x)")
            if hasattr(type(task), "teacher_gains"):  # this version measures them itself
                fix = Suggestion("teacher.gains", "model", _plain_gains(guess), "measured from the model at each start",
                                 True)
            else:
                fix = Suggestion("teacher.gains", [float(f"{v:.3g}") for v in measured], _plain_gains(guess),
                                 "the model's own action-to-acceleration gains", True)
            g.suggest(0, fix)
        saturation = _saturation(task, teacher["actions"][m])
        g.measurements["saturation"] = saturation
        saturated = saturation is not None and saturation >= SATURATED_SHARE
        late = _late_progress(teacher["curve"][m]) if teacher["curve"] is not None else None
        g.measurements["late_progress"] = late
        approaching = late is not None and late >= STILL_APPROACHING
        joints = [] if approaching else _joints_at_limit(task, m, teacher["states"][m], teacher["actions"][m])
        probe = None if saturated or joints else _cost_probe(task, m, teacher)
        if probe is not None:
            g.measurements["cost_probe"] = dict(zip(("factor", "distance", "cost", "teacher_cost"), probe))
        if joints:
            g.add("joint_limits", f"they end pushing {_words(joints)} into the end of "
                  f"{'its' if len(joints) == 1 else 'their'} range: the target is out of reach from this start "
                  "(move the target, or the start: conditions[].qpos)")
            if saturated:
                g.add("torque_limits", f"their actions are at the actuator limits for {100 * saturation:.0f}% of the "
                      "steps, pushing against the end of the range")
        elif saturated:
            tail = (", and they are still approaching the target at the last step: the target is out of reach "
                    "within the horizon with these limits" if approaching else "")
            g.add("torque_limits", f"their actions are at the actuator limits for {100 * saturation:.0f}% of the "
                  f"steps{tail}")
            high = _torque_limits(task)
            if high is not None:
                g.suggest(1, Suggestion("model.torque_limits", _round(2 * high), _round(high),
                                        "the teachers push at the actuator limits", True))
            if approaching:
                g.suggest(2, _horizon(task, "the teachers are still approaching at the last step"))
        elif probe is not None:
            factor, closer, cost_closer, cost_teacher = probe
            scaled = (f"their actions scaled by {factor:g} end {closer:.4g} from the goal and cost {cost_closer:.4g} "
                      f"against their {cost_teacher:.4g}")
            if cost_closer - cost_teacher > COST_MARGIN * abs(cost_teacher) and not improving:
                g.add("cost_scale", f"the cost prefers stopping short: {scaled}"
                      + (" (they are still approaching at the last step)" if approaching else ""))
                action = _action_weights(task)
                if action is not None:
                    g.suggest(1, Suggestion("cost.action.weights", _round(action / 10), _round(action),
                                            "a cheaper action lets the teachers reach", True))
            elif cost_closer - cost_teacher <= COST_MARGIN * abs(cost_teacher):
                cheaper = "and cheaper" if cost_closer <= cost_teacher else "at about the same cost"
                g.add("not_found", f"a trajectory closer to the goal {cheaper} exists ({scaled}): the teachers have "
                      "not found it")
                if improving:
                    g.suggest(2, _times("iterations", config.iterations, 2, "the teachers were still improving",
                                        integer=True))
        elif approaching:
            g.add("still_approaching", f"they are still approaching the target at the last step "
                  f"({100 * late:.0f}% of their progress in the last tenth of the horizon): the horizon is too short "
                  "for them" + (", or they are still learning" if improving else ""))
            if improving:
                g.suggest(1, _times("iterations", config.iterations, 2, "the teachers were still improving", integer=True))
            g.suggest(1 if not improving else 2, _horizon(task, "the teachers are still approaching at the last step"))
        _exploration(g, task)
    floor = _share_at(iterations, m, "step_mult", config.trajopt.min_step_mult, below=True)
    ceiling = _share_at(iterations, m, "step_mult", _step_ceiling(config), below=False)
    g.measurements["step_floor_share"], g.measurements["step_ceiling_share"] = floor, ceiling
    if floor is not None and floor >= STEP_FLOOR_SHARE and not improving:
        if badmm_like:
            count, first, allowed, taken = _unused_allowance(iterations, m)
            g.measurements["unused_step_iterations"] = count
            held = (f" and in {count} iterations, from iteration {first} on, their step stayed inside the KL "
                    f"allowance (up to {allowed:.0f} nats, they took at most {taken:.0f}): there the pull toward the "
                    "policy held them, not the size of their steps" if count >= UNUSED_ALLOWANCE_MIN
                    else ": BADMM is likely holding them toward the policy")
            g.add("steps_stopped", f"their KL steps stopped paying off (step multiplier at its floor "
                  f"{config.trajopt.min_step_mult:g} for {100 * floor:.0f}% of the last third of the run)" + held)
            mirror_descent = _mirror_descent_method(config.method)
            set_up_cause = any(c in SET_UP_CAUSES for c in g.causes)
            if config.badmm.step_measure != "cost" and not set_up_cause:
                g.suggest(1, Suggestion("badmm.step_measure", "cost", config.badmm.step_measure,
                                        "judge the teachers' steps on their cost alone, not on their KL to a "
                                        "policy that moves (it freed the Pusher's stuck teacher)"))
            if mirror_descent is not None and not set_up_cause:
                g.suggest(2, Suggestion("method", mirror_descent, config.method,
                                        "mirror-descent GPS holds its teachers by a KL step around the policy, "
                                        "not a policy weight (it freed the Pusher's stuck teacher; twice the "
                                        "samples per iteration)"))
            checks.append(f"do the teachers alone reach it? {_command(config, source, 'trajopt')}")
        else:
            g.add("steps_stopped", f"their KL steps stopped paying off (step multiplier at its floor "
                  f"{config.trajopt.min_step_mult:g}): the fitted dynamics may be poor there")
            g.suggest(3, _times("sampling.samples_per_condition", config.sampling.samples_per_condition, 2,
                                "more samples for the local dynamics", integer=True))
    if ceiling is not None and ceiling >= STEP_CEILING_SHARE and improving:
        g.add("step_size", f"they improve at the largest KL step allowed (multiplier at its ceiling "
              f"{_step_ceiling(config):g}): larger steps or more iterations")
        g.suggest(1, _times("trajopt.kl_step", config.trajopt.kl_step, 5, "larger teacher steps"))
        g.suggest(2, _times("iterations", config.iterations, 2, "the teachers were still improving", integer=True))
    if not any(c in g.causes for c in ("torque_limits", "still_approaching", "step_size")) and improving:
        g.add("still_learning", "they were still improving at the end of the run")
        g.suggest(2, _times("iterations", config.iterations, 2, "the teachers were still improving", integer=True))
    if not g.causes and len(iterations) < STALL_MIN_ITERATIONS:
        g.add("short_run", f"the run is short ({len(iterations)} iterations): they may only need more")
        g.suggest(1, _times("iterations", config.iterations, 2, "a short run", integer=True))
    if not g.causes:
        g.add("teacher_stuck", "they stopped short with no sign of the limits, the horizon or the cost")
        g.suggest(2, _raise_to("trajopt.kl_step", config.trajopt.kl_step, KL_STEP_TRY, "larger teacher steps"))
        if badmm_like:
            checks.append(f"do the teachers alone reach it? {_command(config, source, 'trajopt')}")


def _step_ceiling(config) -> float:
    """The largest step multiplier of the run (:func:`memgps.algorithms.mdgps.step_ceiling`
    for mirror-descent GPS, ``trajopt.max_step_mult`` otherwise)."""
    from memgps.algorithms.mdgps import step_ceiling
    from memgps.algorithms.registry import MDGPS, METHODS

    if METHODS[config.method].algorithm == MDGPS:
        return step_ceiling(config.trajopt, config.mdgps)
    return config.trajopt.max_step_mult


def _with_memory(name: str) -> str:
    """The method training an MLP with memory states by the same algorithm as
    method ``name`` (``feedforward`` -> ``memory``, ``mdgps_feedforward`` ->
    ``mdgps``); ``memory`` if that algorithm has none."""
    from memgps.algorithms.registry import counterpart

    return counterpart(name, policy="mlp", memory=True) or "memory"


def _mirror_descent_method(name: str) -> str | None:
    """The registered MDGPS method training the same policy as BADMM method
    ``name`` (``memory`` -> ``mdgps``), or None (none, or not a BADMM method)."""
    from memgps.algorithms.registry import BADMM, MDGPS, METHODS, counterpart

    return counterpart(name, algorithm=MDGPS) if METHODS[name].algorithm == BADMM else None


def _saturation(task, U: np.ndarray) -> float | None:
    """The share of the applied steps ``1 .. T-2`` with an actuator at its limit."""
    from memgps.tasks.env import task_action_bounds

    low, high = task_action_bounds(task)
    bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
    if not bounded.any() or U.shape[0] < 3:
        return None
    u = U[1:-1, bounded]
    half = (high[bounded] - low[bounded]) / 2
    margin = (1 - SATURATION_LEVEL) * half
    at = (u >= high[bounded] - margin) | (u <= low[bounded] + margin)
    return float(at.any(axis=1).mean())


def _late_progress(curve: np.ndarray) -> float | None:
    """The share of the progress toward the target made in the last tenth of the horizon."""
    T = len(curve)
    k = max(1, int(round(LATE_FRACTION * T)))
    total = curve[0] - curve[-1]
    if not total > 0:
        return None
    return float((curve[-1 - k] - curve[-1]) / total)


def _torque_limits(task) -> float | np.ndarray | None:
    from memgps.tasks.env import task_action_bounds

    low, high = task_action_bounds(task)
    if not np.all(np.isfinite(high)) or _mujoco_task(task) is None:
        return None
    high = np.maximum(np.abs(low), np.abs(high))
    return float(high[0]) if np.allclose(high, high[0]) else high


def _horizon(task, reason: str) -> Suggestion:
    T = int(task.horizon)
    return Suggestion("time.horizon", int(round(1.5 * T)), T, reason, True)


def _joints_at_limit(task, m: int, X: np.ndarray, U: np.ndarray) -> list[str]:
    """The state's joints that end within :data:`JOINT_AT_LIMIT` of an end
    of their range while their actuators push into it (:data:`PUSHING_INTO`)."""
    mt = _mujoco_task(task)
    if mt is None:
        return []
    model = mt.condition_model(m)
    k = max(1, int(round(LATE_FRACTION * len(U))))
    out = []
    for j, name in enumerate(mt.joints):
        jid = model.joint(name).id
        if not model.jnt_limited[jid]:
            continue
        low, high = model.jnt_range[jid]
        q = X[-1, mt.layout.indices([f"qpos:{name}"])[0]]
        c_low, c_high = model.actuator_ctrlrange[j]
        half = (c_high - c_low) / 2 if model.actuator_ctrllimited[j] and c_high > c_low else np.inf
        push = float(np.mean(U[-1 - k: -1, j])) / half if np.isfinite(half) else 0.0
        near = JOINT_AT_LIMIT * (high - low)
        if (high - q <= near and push >= PUSHING_INTO) or (q - low <= near and push <= -PUSHING_INTO):
            out.append(name)
    return out


def model_gains(task, m: int = 0) -> np.ndarray | None:
    """``(dU,)``: the acceleration of each state joint per unit of its
    actuator's action at condition ``m``'s start
    (:meth:`~memgps.tasks.mujoco_task.MujocoTask.model_gains`, what
    ``teacher.gains = "model"`` uses), or None for a task without a MuJoCo model."""
    mt = _mujoco_task(task)
    return None if mt is None else mt.model_gains(m)


def _gains_mismatch(task, m: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The task file's guess of the gains and the model's, when they are
    :data:`GAINS_OFF` apart (None: no guess, e.g. ``gains = "model"``)."""
    mt = _mujoco_task(task)
    if mt is None or mt.spec.teacher.kind != "lqr" or isinstance(mt.spec.teacher.gains, str):
        return None
    measured = model_gains(task, m)
    guess = np.broadcast_to(np.asarray(mt.spec.teacher.gains, dtype=float), measured.shape)
    if np.any(measured <= 0) or _off_by(guess, measured) < GAINS_OFF:
        return None
    return guess, measured


def _off_by(a: np.ndarray, b: np.ndarray) -> float:
    ratio = np.abs(a) / np.maximum(np.abs(b), 1e-12)
    return float(np.max(np.maximum(ratio, 1 / np.maximum(ratio, 1e-12))))


def _plain_gains(guess: np.ndarray) -> Any:
    return float(guess[0]) if np.allclose(guess, guess[0]) else [float(v) for v in guess]


def _cost_probe(task, m: int, teacher: dict) -> tuple[float, float, float, float] | None:
    """Condition ``m``'s teacher actions replayed scaled by each of
    :data:`COST_PROBE_FACTORS` (clipped to the actuator limits): the closest
    replay's factor, distance and cost, and the teacher's own cost; None
    when no replay comes :data:`COST_PROBE_CLOSER` closer."""
    from memgps.tasks.base import rollout
    from memgps.tasks.env import task_action_bounds

    U = teacher["actions"][m]
    factors = np.asarray(COST_PROBE_FACTORS)
    low, high = task_action_bounds(task)
    sequences = np.clip(factors[:, None, None] * U[None], low, high)  # what the actuators apply (and cost)
    r = rollout(task, np.full(len(factors), m), lambda t, x, o: sequences[:, t])
    d = np.asarray(task.distance(r.states, np.full(len(factors), m)), dtype=float)
    best = int(np.argmin(d))
    if not d[best] < COST_PROBE_CLOSER * teacher["distance"][m]:
        return None
    cost = task.cost(m)
    replay = float(cost.value(r.states[best: best + 1], r.actions[best: best + 1],
                              {k: v[best: best + 1] for k, v in r.extras.items()}).sum())
    own = float(cost.value(teacher["states"][m: m + 1], U[None],
                           {k: v[m: m + 1] for k, v in teacher["extras"].items()}).sum())
    return float(factors[best]), float(d[best]), replay, own


def _action_weights(task) -> float | np.ndarray | None:
    mt = _mujoco_task(task)
    action = None if mt is None else mt.spec.cost.action
    if action is None:
        return None
    w = np.broadcast_to(np.asarray(action.weights, dtype=float), (mt.action_dim,))
    if not np.any(w > 0):
        return None
    return float(w[0]) if np.allclose(w, w[0]) else w.copy()


def _exploration(g: _Condition, task) -> None:
    """``teacher.init_var`` against the actuators' range."""
    from memgps.tasks.env import task_action_bounds

    mt = _mujoco_task(task)
    if mt is None:
        return
    low, high = task_action_bounds(task)
    bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
    if not bounded.any():
        return
    var = float(mt.spec.teacher.init_var)
    half = float(np.min((high - low)[bounded] / 2))
    std = np.sqrt(var)
    g.measurements["exploration_std_share"] = std / half
    if std < EXPLORATION_NARROW * half:
        g.add("exploration", f"their initial exploration is narrow: teacher.init_var = {var:g} is a standard deviation "
              f"of {std:.3g} against actuator limits of {half:.3g}")
        g.suggest(2, Suggestion("teacher.init_var", _round((0.2 * half) ** 2), var,
                                "explore a fifth of the actuators' range", True))


def _unused_allowance(iterations: list[dict], m: int) -> tuple[int, int, float, float]:
    """The iterations in which condition ``m``'s teacher step left its KL
    constraint inactive (``trajopt.status`` ``"constraint_inactive"``: the
    optimum of its cost plus the policy term lay within the allowance):
    ``(count, first iteration, largest allowance, largest step taken)``;
    ``(0, -1, 0, 0)`` if there was none."""
    rows = []
    for i, it in enumerate(iterations):
        report = it.get("trajopt") or {}
        if report.get("status") and report["status"][m] == SolveStatus.CONSTRAINT_INACTIVE.value:
            rows.append((int(it.get("iteration", i)), float(report["kl_target"][m]), float(report["kl"][m])))
    if not rows:
        return 0, -1, 0.0, 0.0
    return len(rows), rows[0][0], max(r[1] for r in rows), max(r[2] for r in rows)


def _share_at(iterations: list[dict], m: int, key: str, bound: float, below: bool) -> float | None:
    """The share of the last third of the iterations whose ``key[m]`` is at ``bound``."""
    values = [it[key][m] for it in iterations if isinstance(it.get(key), list) and it[key][m] is not None]
    if len(values) < 3:
        return None
    late, _ = _thirds(len(values))
    v = np.asarray(values[late], dtype=float)
    at = v <= 1.5 * bound if below else v >= bound / 1.5
    return float(at.mean())


# --------------------------------------------------------------- policy
def _policy_causes(g: _Condition, m: int, diagnostics: dict, config, distance: float, threshold: float,
                   stalled: bool | None) -> None:
    """Why the policy fails condition ``m`` although its teacher reaches the goal."""
    def value(key: str) -> float | None:
        v = diagnostics.get(key)
        return None if v is None or v[m] is None else float(v[m])

    samples, own = value("imitation_error_samples"), value("imitation_error_rollout")
    state_gap, memory_gap = value("state_gap"), value("memory_gap")
    g.measurements.update({"imitation_error_samples": samples, "imitation_error_rollout": own,
                           "state_gap": state_gap, "memory_gap": memory_gap})
    if samples is None or own is None:
        return
    gaps = f"its states end up {state_gap:.3g} from the teachers' (RMS)" if state_gap is not None else ""
    if memory_gap is not None:
        gaps += f", its memory {memory_gap:.3g} off"
    if own >= DRIFT_ERROR and own >= DRIFT_RATIO * samples:
        g.add("drift", f"policy: imitates the teachers on their samples (error {samples:.2g} teacher std) but drifts on "
              f"its own rollout (error {own:.3g}; {gaps})")
        g.suggest(1, _raise_to("trajopt.kl_step", config.trajopt.kl_step, KL_STEP_TRY,
                               "the teachers follow the policy further each iteration, so they teach it where it goes"))
        if config.memory_dim:
            g.suggest(3, _raise_to("memory.action_cost", config.memory.action_cost, MEMORY_ACTION_COST_TRY,
                                   "smaller, steadier memory writes are easier to reproduce"))
    elif samples > LOOSE_IMITATION:
        g.add("loose_imitation", f"policy: imitates the teachers loosely even on their own samples (error "
              f"{samples:.2g} teacher std; on its own rollout {own:.3g}; {gaps})")
        g.suggest(2, _times("policy.train_iterations", config.policy.train_iterations, 2,
                            "more training of the policy per iteration", integer=True))
        if config.memory_dim:
            g.suggest(3, _raise_to("memory.action_cost", config.memory.action_cost, MEMORY_ACTION_COST_TRY,
                                   "smaller, steadier memory writes are easier to imitate"))
    else:
        g.findings.append(f"policy: imitates the teachers (error {samples:.2g} teacher std on their samples, "
                          f"{own:.3g} on its own rollout; {gaps})")
    if distance < NEAR_MISS * threshold:
        g.add("near_miss", f"a near miss: {distance:.4g} against a threshold of {threshold:.4g}")
        if not stalled:
            g.suggest(1, _times("iterations", config.iterations, 2, "a near miss in a run still improving", integer=True))


def _memory_summary(H: np.ndarray | None, names: list[str]) -> str | None:
    """The closest pair of conditions in the memory of the policy's own rollout after step 0."""
    if H is None or H.shape[0] < 2 or H.shape[1] < 2:
        return None
    later = H[:, 1:]
    scale = float(np.sqrt(np.mean(later**2)))
    if scale < MEMORY_SILENT:
        return f"the policy writes nothing to its memory (RMS {scale:.2g})"
    M = H.shape[0]
    pairs = [(np.linalg.norm(later[a] - later[b], axis=-1).mean() / scale, a, b) for a in range(M) for b in range(a + 1, M)]
    closest, a, b = min(pairs)
    verdict = ("the conditions' memories separate after step 0" if closest >= MEMORY_MERGED
               else "some conditions' memories merge after step 0")
    return f"{verdict} (closest: {names[a]} and {names[b]}, {closest:.2f} of the memory's RMS size {scale:.3g} apart)"


def _memory_causes(g: _Condition, m: int, names: list[str], H: np.ndarray, success: np.ndarray, config) -> None:
    """Whether condition ``m``'s memory stays apart from the other conditions' after step 0."""
    M = H.shape[0]
    if M < 2 or H.shape[1] < 2:
        return
    later = H[:, 1:]
    scale = float(np.sqrt(np.mean(later**2)))
    g.measurements["memory_scale"] = scale
    if scale < MEMORY_SILENT:
        g.add("memory_silent", f"memory: the policy writes nothing to its memory (RMS {scale:.2g}): "
              "it cannot carry the cue past step 0")
        if config.memory.action_cost > 0:
            g.suggest(2, Suggestion("memory.action_cost", _round(config.memory.action_cost / 10),
                                    config.memory.action_cost, "cheaper memory writes"))
        return
    apart = np.array([np.linalg.norm(later[m] - later[k], axis=-1).mean() / scale if k != m else np.inf
                      for k in range(M)])
    nearest = int(np.argmin(apart))
    g.measurements["memory_separation"] = float(apart[nearest])
    g.measurements["memory_nearest"] = names[nearest]
    if apart[nearest] < MEMORY_MERGED:
        other = "which succeeds" if success[nearest] else "which fails too"
        g.add("memory_merged", f"memory: its memory after step 0 stays next to that of {names[nearest]} ({other}; "
              f"{apart[nearest]:.2f} of the memory's size apart): the policy does not keep the two apart")
        g.suggest(1, _raise_to("trajopt.kl_step", config.trajopt.kl_step, KL_STEP_TRY,
                               "the teachers follow the policy's memory further each iteration"))
    else:
        g.findings.append(f"memory: stays apart from the other conditions' after step 0 ({apart[nearest]:.2f} of the "
                          f"memory's size from that of {names[nearest]}, the nearest)")


# ----------------------------------------------------------------- task
def _judge_task(task, teacher: dict | None, names: list[str]) -> tuple[str | None, list[str]]:
    """Whether a policy can tell the conditions apart: never (identical
    observations under identical actions, step 0 included), only by the cue
    of step 0 (then it needs memory), or without memory. Every condition is
    rolled out under the same action sequences: none, a fixed random one,
    and each teacher's."""
    from memgps.tasks.base import rollout
    from memgps.tasks.env import task_action_bounds

    M, T, dU = task.num_conditions, task.horizon, task.action_dim
    if M < 2:
        return None, []
    low, high = task_action_bounds(task)
    bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
    centre = np.where(bounded, (np.where(bounded, low, 0) + np.where(bounded, high, 0)) / 2, 0.0)
    half = np.where(bounded, (np.where(bounded, high, 1) - np.where(bounded, low, 0)) / 2, 1.0)
    sequences = [np.zeros((T, dU)), centre + 0.5 * half * np.random.default_rng(0).uniform(-1, 1, (T, dU))]
    if teacher is not None:
        sequences += [teacher["actions"][k] for k in range(M)]
    U = np.stack(sequences)  # (S, T, dU)
    S = len(U)
    per_copy = np.repeat(U, M, axis=0)
    r = rollout(task, np.tile(np.arange(M), S), lambda t, x, o: per_copy[:, t])
    O = r.observations.reshape(S, M, T, -1)
    flat = O.reshape(-1, O.shape[-1])
    scale = np.maximum(flat.std(axis=0), 1e-12 * (1 + np.abs(flat).max(axis=0)))
    same, same_later = [], []
    for a in range(M):
        for b in range(a + 1, M):
            alike = (np.abs(O[:, a] - O[:, b]) / scale <= SAME_OBSERVATION).all(axis=(0, 2))  # (T,)
            if alike.all():
                same.append((a, b))
            elif alike[1:].all():
                same_later.append((a, b))
    if same:
        return "indistinguishable", [
            f"no policy can tell {_pairs(same, names)} apart: under identical actions they give identical observations "
            "at every step, step 0 included: the cue never reaches the policy (check the conditions' cue and "
            "observation.state)"]
    if same_later:
        return "memory_needed", [
            f"the conditions need memory: under identical actions {_pairs(same_later, names)} look the same after "
            "step 0; only the cue at step 0 tells them apart"]
    if teacher is not None:
        conflict = _reactive_conflict(teacher)
        if conflict is None:
            return "reactive", [
                "memory is not needed: the conditions' observations differ after step 0, and wherever the teachers "
                "act differently they see different observations (--method feedforward can succeed)"]
        a, ta, b, tb = conflict
        where = (f"at step {ta} the teachers of {names[a]} and {names[b]}" if ta == tb else
                 f"at step {ta} of {names[a]} and step {tb} of {names[b]} the teachers")
        return "memory_needed", [
            f"the conditions need memory: {where} see the same observation and act differently"]
    return "reactive", ["the conditions' observations differ after step 0 under identical actions: a policy "
                        "without memory can tell them apart"]


def _pairs(pairs: list[tuple[int, int]], names: list[str]) -> str:
    if len(names) > 2 and len(pairs) == len(names) * (len(names) - 1) // 2:
        return f"all {len(names)} conditions"
    shown = [f"{names[a]} and {names[b]}" for a, b in pairs[:3]]
    more = f" (and {len(pairs) - 3} more pairs)" if len(pairs) > 3 else ""
    return "; ".join(shown) + more


def _reactive_conflict(teacher: dict) -> tuple[int, int, int, int] | None:
    """``(a, t, b, s)``: a step ``t`` of condition ``a`` and a step ``s`` of
    condition ``b`` where the teachers' observations are not told apart but
    their actions differ (a policy without memory would need two actions for
    one observation), the clearest such pair; None if there is none."""
    O, U = teacher["observations"][:, 1:-1], teacher["actions"][:, 1:-1]  # the steps whose actions count
    M, T, dO = O.shape
    if T == 0:
        return None
    o = O.reshape(M * T, dO)
    u = U.reshape(M * T, -1)
    o_scale = np.maximum(o.std(axis=0), 1e-12)
    u_scale = np.maximum(u.std(axis=0), 1e-12)
    condition = np.repeat(np.arange(M), T)
    best = None
    for i in range(M * T):
        others = condition != condition[i]
        d_obs = (np.abs(o[others] - o[i]) / o_scale).max(axis=1)
        d_act = (np.abs(u[others] - u[i]) / u_scale).max(axis=1)
        clash = (d_obs < OBSERVATIONS_APART) & (d_act > ACTIONS_DIFFER)
        if clash.any():
            j = np.flatnonzero(others)[np.flatnonzero(clash)[np.argmax(d_act[clash])]]
            score = float(d_act[clash].max())
            if best is None or score > best[0]:
                best = (score, i, int(j))
    if best is None:
        return None
    _, i, j = best
    return int(condition[i]), int(i % T) + 1, int(condition[j]), int(j % T) + 1


# ------------------------------------------------------------- progress
def _progress(iterations: list[dict], success: np.ndarray, names: list[str]) -> tuple[bool | None, str]:
    """Whether the run stopped improving while a condition fails (None: too
    few iterations to tell, or none fails), and its progress in words."""
    n = len(iterations)
    D, solved = _history(iterations)
    counts = solved.sum(axis=1)
    history = f"success per iteration {_counts(counts)}"
    if success.all():
        if n >= STALL_MIN_ITERATIONS and not solved[-STABLE_LAST:].all():
            return None, (f"every condition succeeds at the last iteration, but not at each of the last {STABLE_LAST}: "
                          f"the run is not stable ({n} iterations; {history}); see the unsteady conditions above")
        return None, f"every condition succeeds ({n} iterations; {history})"
    if n < STALL_MIN_ITERATIONS:
        return None, f"too few iterations to tell ({n}; {history})"
    late, _ = _thirds(n)
    lost = [m for m in np.flatnonzero(~success) if solved[late, m].mean() >= LOST_LATE_FRACTION]
    if lost:
        held = ", ".join(f"{names[m]} at {int(solved[late, m].sum())}" for m in lost)
        return True, (f"the run lost {_names_of(lost, names)} late: solved at most of the last third of its "
                      f"iterations ({held} of {late.stop - late.start}) and failing at the last: the policy is "
                      f"unsteady, not stuck ({history}); more iterations alone will not help")
    more_successes = counts[late].max() > counts[: late.start].max()
    falling = [m for m in np.flatnonzero(~success) if _still_improving(D[:, m])]
    if not more_successes and not falling:
        return True, (f"the run stopped improving: over the last third of its iterations the successes did not "
                      f"rise and the failing conditions' distances stayed flat ({history}); "
                      "more iterations alone will not help")
    what = []
    if more_successes:
        what.append("more conditions succeeded in the last third of the iterations")
    if falling:
        what.append(f"the distance of {_names_of(falling, names)} was still falling")
    return False, f"still improving at the end: {' and '.join(what)} ({history})"


def _history(iterations: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """``(iterations, M)`` each: every condition's distance after each
    iteration (NaN where none was recorded) and whether it succeeded."""
    D = np.asarray([[np.nan if v is None else v for v in it["distance"]] for it in iterations], dtype=float)
    solved = np.asarray([[bool(s) for s in it["success"]] for it in iterations], dtype=bool).reshape(D.shape)
    return D, solved


def _names_of(indices, names: list[str]) -> str:
    chosen = [names[int(m)] for m in indices]
    return chosen[0] if len(chosen) == 1 else ", ".join(chosen[:-1]) + " and " + chosen[-1]


def _counts(counts: np.ndarray) -> str:
    return "".join(str(int(c)) if c < 10 else f"({int(c)})" for c in counts)


# ---------------------------------------------------------- suggestions
def _times(setting: str, current: float, factor: float, reason: str, integer: bool = False) -> Suggestion:
    value = int(round(current * factor)) if integer else _round(current * factor)
    return Suggestion(setting, value, current, reason)


def _raise_to(setting: str, current: float, value: float, reason: str) -> Suggestion | None:
    """``setting = value``, unless the run already has that much or more."""
    return Suggestion(setting, value, current, reason) if current < value else None


def _pick(candidates: list[tuple[int, Suggestion]]) -> tuple[Suggestion, ...]:
    """The two settings most often and most strongly suggested (lower
    priority first, then how many conditions asked for it)."""
    by_setting: dict[str, tuple[int, int, Suggestion]] = {}
    for priority, s in candidates:
        best, count, kept = by_setting.get(s.setting, (priority, 0, s))
        if priority < best:
            kept = s
        by_setting[s.setting] = (min(best, priority), count + 1, kept)
    ranked = sorted(by_setting.values(), key=lambda v: (v[0], -v[1]))
    return tuple(s for _, _, s in ranked[:2])


def _how_to_apply(suggestions: tuple[Suggestion, ...], config, source: str | None, run_dir: str) -> tuple[str, ...]:
    if not suggestions:
        return ()
    settings = [s for s in suggestions if not s.in_task_file and s.setting != "method"]
    in_file = [s for s in suggestions if s.in_task_file]
    method = next((s.value for s in suggestions if s.setting == "method"), config.method)
    out = []
    if in_file:
        out.append(f"in the task file{f' {source}' if source else ''}: "
                   + "; ".join(f"[{s.table}] {s.line()}" for s in in_file))
    if settings:
        where = (f"the [training] table of {source}" if source else "a settings file")
        out.append(f"as lines of {where} (or of a file given with --config FILE):")
        out += [f"    {s.line()}" for s in settings]
    flags = " --config FILE" if settings else ""
    out.append(f"then: {_command(config, source, method, flags, f'{run_dir}-fix')}")
    return tuple(out)


def _command(config, source: str | None, method: str, flags: str = "", out: str | None = None) -> str:
    task = f"--task-file {source}" if source else f"--task {config.task}"
    return (f"memgps train {task} --method {method} --seed {config.seed}{flags}"
            + (f" --out {out}" if out else ""))


def _round(value):
    """3 significant digits (a number or a vector)."""
    if isinstance(value, np.ndarray):
        return [float(f"{v:.3g}") for v in value]
    return float(f"{float(value):.3g}")


def _short(values: np.ndarray) -> str:
    values = np.atleast_1d(values)
    if np.allclose(values, values[0]):
        return f"{values[0]:.3g}"
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def _words(items: list[str]) -> str:
    quoted = [f"joint {items[0]!r}"] if len(items) == 1 else ["joints " + ", ".join(repr(i) for i in items)]
    return quoted[0]


def _toml_value(value: Any) -> str:
    """``value`` as TOML on one line (a list stays on its line)."""
    import tomli_w

    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()
