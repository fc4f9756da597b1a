"""The registered tasks: one table from a task's name to how it is built,
its options, its Gymnasium id and its default settings.

A task is built from its ``task_options``, read strictly into the task's
options dataclass (:func:`memgps.settings.read_dataclass`: unknown keys and
bad values are errors naming ``task_options.KEY``), then passed to its
builder, which returns a :class:`~memgps.tasks.base.Task` (the Python tasks:
nav2d, pointmass) or a :class:`~memgps.tasks.mujoco_task.MujocoTaskSpec`
(the MuJoCo tasks), which :class:`~memgps.tasks.mujoco_task.MujocoTask` runs.
:func:`register_envs` registers every task's Gymnasium id.

The defaults are the settings the task is known to work with (the paper's,
where it gives them); a method's own defaults, a TOML file and command-line
flags go above them (:func:`memgps.experiments.config.resolve`).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from memgps.errors import ConfigError
from memgps.settings import close_match_hint, read_dataclass
from memgps.tasks.base import Task, farthest_choices

FILE_TASK = "mujoco"
"""The registered task that runs a task file (``memgps train --task-file``)."""

NOT_TRAINING_DEFAULTS = ("task", "task_options", "method", "seed")
"""Run settings a task file's ``[training]`` table cannot set (it holds run
settings for its task; these are the run's own)."""


def _load(target: str):
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class TaskEntry:
    """A registered task.

    Attributes:
        name: the registry name.
        options: ``"module:Class"``, the frozen dataclass its ``task_options`` are read into.
        build: ``"module:function"``, ``function(options) -> Task | MujocoTaskSpec``
            (None: the options dataclass is the task itself).
        env_id: its Gymnasium id (``gym.make(env_id, **task_options)``).
        description: one line for ``memgps tasks``.
        defaults: overrides of :class:`~memgps.experiments.config.RunConfig`
            for every method (a method's own defaults go above them).
        options_defaults: ``"module:function"``, ``function(task_options) ->
            overrides``: defaults that depend on the task's options (a task
            file's ``[training]`` table), above the method's defaults.
        random_conditions: ``"module:function"``, ``function(rng) -> task_options``
            drawing a random condition set (``memgps sweep --random-conditions``).
        distribution: ``"module:NAME"``, the
            :class:`~memgps.tasks.base.ConditionDistribution` its conditions
            come from (``--train-conditions``, ``memgps evaluate``).
        reproduce: whether ``memgps reproduce`` runs the task by default (the
            paper's tasks).
        generalization: overrides for runs on drawn conditions
            (``train_conditions > 0``), above ``defaults`` and below the
            method's: what made policies generalize on this task.
        fresh_share: in those runs, ``fresh_conditions`` defaults to
            ``floor(train_conditions * fresh_share)`` (methods with teachers
            and a policy). Fresh draws helped nav2d, whose teachers converge
            in a few iterations, and hurt the arm tasks and the Reacher file,
            whose teachers need many (docs/generalization.md): 0 unless measured.
        method: the method a run of this task trains when none is given
            (``--method``): ``"memory"``, the paper's BADMM, for the paper's
            tasks and the point mass; ``"mdgps"`` for ``peg_region``
            (:data:`PEG_REGION_GENERALIZATION`) and for task files
            (:data:`FILE_TASK_DEFAULTS`).
    """

    name: str
    options: str
    build: str | None
    env_id: str
    description: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    options_defaults: str | None = None
    random_conditions: str | None = None
    distribution: str | None = None
    reproduce: bool = True
    generalization: Mapping[str, Any] = field(default_factory=dict)
    fresh_share: float = 0.0
    method: str = "memory"

    def read_options(self, options: Mapping[str, Any] | None = None):
        """``options`` as the task's options dataclass (errors name ``task_options.KEY``)."""
        return read_dataclass(_load(self.options), dict(options or {}), "task_options", f"task {self.name!r}")

    def make(self, options: Mapping[str, Any] | None = None, nthread: int | None = None) -> Task:
        """The task with these ``task_options``."""
        from_options = self.read_options(options)
        built = from_options if self.build is None else _load(self.build)(from_options)
        if isinstance(built, Task):
            return built
        from memgps.tasks.mujoco_task import MujocoTask

        return MujocoTask(built, nthread=nthread, source=f"task {self.name!r}")


TASKS: dict[str, TaskEntry] = {}


def register_task(entry: TaskEntry) -> None:
    TASKS[entry.name] = entry


def get_task_entry(name: str) -> TaskEntry:
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}{close_match_hint(name, TASKS)}; registered tasks: {', '.join(TASKS)}")
    return TASKS[name]


def build_task(name: str, options: Mapping[str, Any] | None = None) -> Task:
    return get_task_entry(name).make(options)


def task_defaults(name: str, task_options: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The task's RunConfig defaults: those for any options, and those that
    depend on ``task_options`` (which go above the method's defaults)."""
    entry = get_task_entry(name)
    extra = {} if entry.options_defaults is None else _load(entry.options_defaults)(dict(task_options or {}))
    return dict(entry.defaults), extra


def default_method(name: str) -> str:
    """The method task ``name`` trains when none is given (:attr:`TaskEntry.method`)."""
    return get_task_entry(name).method


def generalization_defaults(name: str) -> tuple[dict[str, Any], float]:
    """The task's overrides for runs on drawn conditions and its share of
    fresh conditions (see :class:`TaskEntry`)."""
    entry = get_task_entry(name)
    return dict(entry.generalization), float(entry.fresh_share)


def reproduction_tasks() -> list[str]:
    """The registered tasks ``memgps reproduce`` runs by default, in registration order."""
    return [name for name, entry in TASKS.items() if entry.reproduce]


def random_task_options(name: str, seed: int) -> dict[str, Any]:
    """``task_options`` of a condition set drawn at random from ``seed``
    (the task's own ``random_conditions(rng)``; see each task's docs)."""
    entry = get_task_entry(name)
    if entry.random_conditions is None:
        raise ConfigError(f"task {name!r} cannot draw random condition sets")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D656D]))
    return _load(entry.random_conditions)(rng)


DRAW_PURPOSES = {"train": 0x747261696E, "evaluate": 0x6576616C, "fresh": 0x6672657368}
"""The generator streams of drawn conditions: a run's training set and the
unseen conditions it is evaluated on never share draws."""


def task_distribution(name: str, task_options: Mapping[str, Any] | None = None):
    """The :class:`~memgps.tasks.base.ConditionDistribution` of the registered
    task ``name`` (with these options), or None."""
    entry = get_task_entry(name)
    if entry.distribution is None:
        return None
    found = _load(entry.distribution)
    return found(dict(task_options or {})) if callable(found) and not hasattr(found, "draw") else found


CONDITION_DRAWS = ("independent", "spread")
"""How a run's training conditions are drawn (``condition_draws``)."""

SPREAD_CANDIDATES = 16
"""With ``condition_draws = "spread"``: each drawn condition is the best of
this many independent draws."""


def draw_conditions(name: str, count: int, seed: int, task_options: Mapping[str, Any] | None = None,
                    purpose: str = "train", index: int = 0, design: str = "independent") -> dict[str, Any]:
    """``task_options`` with ``count`` conditions drawn from the task's
    distribution with ``seed`` (``purpose``: ``"train"``, ``"fresh"`` or
    ``"evaluate"``, separate streams; ``index`` numbers the fresh draws).
    ``design``: ``"independent"`` draws; ``"spread"``, each condition in turn
    the one of :data:`SPREAD_CANDIDATES` independent draws farthest from
    those chosen before it in the distribution's
    :meth:`~memgps.tasks.base.ConditionDistribution.spread_coordinates`."""
    return _draw_options(name, task_options, None, count, seed, purpose, index, design)


def replace_conditions(name: str, task_options: Mapping[str, Any], slots, seed: int, index: int,
                       design: str = "independent") -> dict[str, Any]:
    """``task_options`` (of drawn conditions) with the conditions ``slots``
    replaced by fresh draws (stream ``"fresh"``, ``index`` the iteration);
    with ``design = "spread"`` each is the candidate farthest from the
    conditions that stay and from the ones placed before it."""
    key = task_distribution(name, task_options).key
    listed = list(task_options[key])
    slots = list(slots)
    kept = [entry for i, entry in enumerate(listed) if i not in slots]
    drawn = _draw_options(name, task_options, kept, len(slots), seed, "fresh", index, design)[key]
    for slot, new in zip(slots, drawn):
        listed[slot] = new
    return {**dict(task_options), key: listed}


def _draw_options(name, task_options, kept, count, seed, purpose, index, design) -> dict[str, Any]:
    """``task_options`` whose conditions are ``count`` drawn ones (see
    :func:`draw_conditions`), spread away from the entries ``kept`` too."""
    distribution = task_distribution(name, task_options)
    if distribution is None:
        raise ConfigError(f"task {name!r} declares no distribution of its conditions")
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ConfigError(f"the number of conditions to draw must be an integer >= 1; got {count!r}")
    if design not in CONDITION_DRAWS:
        raise ConfigError(f"condition_draws must be one of {', '.join(map(repr, CONDITION_DRAWS))}; got {design!r}")
    options = dict(task_options or {})
    draws = int(count) * (SPREAD_CANDIDATES if design == "spread" else 1)
    key = [int(seed), DRAW_PURPOSES[purpose], draws] + ([int(index)] if index else [])
    drawn = distribution.draw(np.random.default_rng(np.random.SeedSequence(key)), draws, options)
    if design == "independent":
        return drawn
    candidates = list(drawn[distribution.key])
    where = distribution.spread_coordinates(candidates, options)
    if where is None:
        raise ConfigError(f"condition_draws = 'spread': the distribution of task {name!r} declares no coordinates "
                          f"to spread its conditions in; use 'independent'")
    kept_where = distribution.spread_coordinates(kept, options) if kept else np.zeros((0, where.shape[1]))
    return {**drawn, distribution.key: [candidates[i] for i in farthest_choices(where, kept_where, int(count))]}


def register_envs() -> None:
    """Register every task's Gymnasium id (entry point
    :func:`memgps.tasks.env.make_env`; a no-op for ids already registered)."""
    import gymnasium

    for entry in TASKS.values():
        if entry.env_id not in gymnasium.registry:
            gymnasium.register(entry.env_id, entry_point="memgps.tasks.env:make_env", kwargs={"task": entry.name})


ARM_DEFAULTS = {
    "memory": {"dim": 7, "initial_action_var": 1e-3},
    "policy": {"hidden_sizes": [40, 40]},
}
"""The MuJoCo arm tasks' settings (peg_sort, cubby): 7 memory states, a 2 x 40
network, and memory writes explored with variance 1e-3, not 0.1: the
teachers' write noise stays near its initial level for the whole run, and at
0.1 it drowned the cue's code (docs/robustness.md, docs/tasks/cubby.md)."""

PEG_REGION_GENERALIZATION = {
    "memory": {"code_basis": "first_observation", "initial_codes": 2.0},
    "policy": {"hidden_sizes": [80, 80]},
}
"""``peg_region``'s settings on drawn holes (``train_conditions > 0``),
above :data:`ARM_DEFAULTS`, with the task's method, mirror-descent GPS;
measured on 32 drawn holes, tuning seeds 0-3 (docs/generalization.md):

* ``memory.initial_codes`` 2 with ``memory.code_basis``
  ``"first_observation"`` (no codes): each initial teacher writes, at step
  0, a code that is a linear function of the hole position it is shown, so
  that near holes start with near memories.
* ``policy.hidden_sizes`` 2 x 80 (2 x 40): one network for many holes.

With BADMM and 2 x 80 units but no codes, 32 drawn holes trained badly
(23 and 19 of 32 solved at the end, unseen holes 0.56 and 0.38 on seeds
0-1); with these settings, mirror-descent GPS and peg_region's 30
iterations, every one of the 32 was solved at the end and 0.92 and 1.00 of
200 unseen holes were reached on the same seeds.
"""

FILE_TASK_GENERALIZATION = {
    "memory": {"code_basis": "first_observation"},
    "policy": {"hidden_sizes": [80, 80]},
}
"""A task file's settings on drawn conditions (``train_conditions > 0``),
above :data:`FILE_TASK_DEFAULTS`; measured on the Reacher annulus file
(examples/reacher_annulus.toml, tuning seeds 0-3; docs/generalization.md):

* ``memory.code_basis`` ``"first_observation"``: the initial memory codes
  are a linear function of what each condition shows at step 0 (the cue),
  not one axis per condition, which leaves every condition beyond the
  memory's size without a code: 16 drawn targets, 49 of 64 solved at the
  end against 38, unseen targets 0.235 against 0.16 (median).
* ``policy.hidden_sizes`` 2 x 80 (2 x 40): one network for many
  conditions. 32 drawn targets, 45 iterations, seeds 0-1: 58 of 64 solved
  at the end against 44. 64 drawn targets: 222 of 256 solved and unseen
  0.545 (median), against 153 and 0.385 with 2 x 40 and the 30 iterations
  the file then set; 2 x 128 did no better (0.53).
"""

FILE_TASK_DEFAULTS = {
    "iterations": 45,
    "trajopt": {"kl_step": 1.0, "min_step_mult": 0.1},
    "memory": {"dim": 4, "action_cost": 0.1, "initial_action_var": 0.01, "initial_codes": 2.0},
    "badmm": {"max_policy_weight": 0.1, "step_measure": "cost"},
    "policy": {"hidden_sizes": [40, 40], "learning_rate_decay": 0.1},
    "mdgps": {"step_rule": "teacher_cost", "max_step_mult": 2.0},
}
"""The settings of every task file without a ``[training]`` table: one set,
chosen on the tuning seeds 0-4 of five task files on five models (a 7-joint
Pusher arm, a puck on two slides, a 3-link arm through slots in a wall, a
2-link arm under gravity, the Reacher; docs/tasks/mujoco_task.md, "Settings
that transfer"), none tuned for one file. Against the library defaults:

* the method: a task file trains mirror-descent GPS when no ``--method`` is
  given (:attr:`TaskEntry.method`), with ``mdgps.step_rule``
  ``"teacher_cost"`` and ``mdgps.max_step_mult`` 2 (see
  :class:`~memgps.algorithms.config.MDGPSConfig`): on tuning seeds 30-69 of
  the five files 189 of 200 runs stable, against 183 with BADMM; the Pusher
  40 of 40, against 33, whose BADMM teachers were held short of a goal by
  the pull toward the policy. The BADMM settings below are for ``--method
  memory``.
* ``memory.initial_codes`` 2 (0): each condition's initial teacher writes
  its own code at step 0, so that the conditions' memories start apart.
  The late losses left under MDGPS were policies whose memory of one
  condition tipped into a neighbour's code (0.07 of the memory's size
  apart on a BADMM run): with the codes 196 of 200 tuning runs stable
  (seeds 30-69), against 189. Under BADMM (``--method memory``) the codes
  turned its late losses into teachers stopping short (seeds 50-69: Pusher
  11, slots 18 of 20, against 15 and 16).

* ``badmm.step_measure`` ``"cost"`` (``"cost_and_policy_kl"``) and
  ``trajopt.min_step_mult`` 0.1 (0.01): the reference's step rule judges a
  teacher's step on its cost *plus* its KL to a policy that changes in every
  iteration; that sum rarely improved as predicted, the step multiplier fell
  to its floor within 3 iterations, and the Pusher's teacher of its lowest
  point, which needs 150-300 nats per iteration to leave the start (as
  trajectory optimization alone takes it there), stayed at the start, 0.21 m
  away, for the whole run. Judged on the cost alone its steps grow while it
  improves; the floor of 0.1 lets converged teachers settle (with a floor
  of 0.5 they kept stepping 15-110 nats and the policies flipped between
  solving and losing conditions: 31 of 40 tuning runs stable, against 38 of
  40 at 0.1 and 32 of 40 as it was). ``kl_step`` 1.0 (0.2): larger teacher steps.
* ``memory.initial_action_var`` 0.01 (0.1) and ``memory.action_cost`` 0.1
  (1e-3): small, cheap-to-hold memory writes; with the library's values the
  policy's memory drifted away from the teachers' on its own rollout (memory
  gap 2-9 against 0.1-0.3 on the solved conditions).
* ``badmm.max_policy_weight`` 0.1 (0.3): a looser hold of the teachers to
  the policy; at 0.3 the Pusher's teachers stopped short of its lowest point
  and the slot arm's policy merged two slots (stable runs on seeds 0-9 of
  those two files: 8 of 20 at 0.3, 13 at 0.1, 14 at 0.03, but 0.03 lost
  runs on the other three files: 19 of 30 against 25 at 0.1).
* 45 iterations (15): the teachers of the 7-joint arm need 10-15 iterations
  to reach its easy points and were still closing in on the hardest at 30.
* ``policy.learning_rate_decay`` 0.1 (1: constant): the policy's Adam step
  size falls tenfold over the run. Half the runs that missed were policies
  losing, in the last iterations, a condition they had held for 10-30
  (round 4 of the evaluation, docs/results.md); with the decay the slot arm
  was stable on 19 of tuning seeds 0-19 (15 without), the other four files
  on 37 of 40 of seeds 0-9 (34).

Measured on the tuning seeds: 2 of 15 runs stable with the library's values
on the three hardest files, 10 of 15 with these but ``max_policy_weight``
and at 30 iterations; on seeds 0-9 of the five files, 38 of 50 at 30
iterations, 42 of 50 at 45 (``kl_step`` 2 instead: 35)."""

for _entry in (
    TaskEntry(
        name="pointmass",
        options="memgps.tasks.pointmass:PointMassTask",
        build=None,
        env_id="memgps/PointMass-v0",
        description="2D double-integrator point mass reaching a goal from 4 starts (trajectory-only demo)",
        reproduce=False,
        distribution="memgps.tasks.pointmass:DISTRIBUTION",
        defaults={
            "iterations": 10,
            "trajopt": {"kl_step": 1.0},
            "sampling": {"smooth_noise_sigma": 0.0},
            "memory": {"dim": 0},
            "policy": {"hidden_sizes": [40, 40]},
        },
    ),
    TaskEntry(
        name="nav2d",
        options="memgps.tasks.nav2d:Nav2DTask",
        build=None,
        env_id="memgps/Nav2D-v0",
        description="2D navigation to a target and back to the unobserved start (needs memory)",
        random_conditions="memgps.tasks.nav2d:random_conditions",
        distribution="memgps.tasks.nav2d:DISTRIBUTION",
        # The paper's observation (observe_phase = false) gets a 1 x 40 network.
        options_defaults="memgps.tasks.nav2d:training_defaults",
        # 30 iterations: with nu capped, the extra iterations turn late runs
        # into stable ones (docs/robustness.md).
        defaults={
            "iterations": 30,
            "trajopt": {"kl_step": 0.5},
            "sampling": {"smooth_noise_sigma": 0.0},
            "memory": {"dim": 4, "action_cost": 0.03, "initial_action_var": 0.01},
            # lstm_size: the recurrent policies' LSTM width (the MLP does not
            # read it), the best of the tuning grid of docs/baselines.md.
            "policy": {"hidden_sizes": [10], "train_iterations": 300, "batch_size": 0, "lstm_size": 20},
        },
        # On drawn starts: an eighth of them fresh each iteration for the
        # first 35 of 45 iterations, 10 x the weight decay, so that the
        # readout of the start from memory interpolates between training
        # starts, and the starts spread over the annulus, since the policy
        # fails where the last training set left a wide gap; the 15 extra
        # iterations give 30 more fresh starts and keep 10 iterations on the
        # last set (docs/generalization.md).
        generalization={"policy": {"weight_decay": 0.05}, "condition_draws": "spread",
                        "iterations": 45, "fresh_until": 0.78},
        fresh_share=0.125,
    ),
    TaskEntry(
        name="peg_sort",
        options="memgps.tasks.peg_sort:PegSortOptions",
        build="memgps.tasks.peg_sort:spec",
        env_id="memgps/PegSort-v0",
        description="7-DOF arm sorting a peg into the hole cued at the first step only (MuJoCo)",
        random_conditions="memgps.tasks.peg_sort:random_conditions",
        distribution="memgps.tasks.peg_sort:DISTRIBUTION",
        defaults={**ARM_DEFAULTS, "iterations": 30},
    ),
    TaskEntry(
        name="peg_region",
        options="memgps.tasks.peg_region:PegRegionOptions",
        build="memgps.tasks.peg_region:spec",
        env_id="memgps/PegRegion-v0",
        description="7-DOF arm inserting a peg into a hole anywhere in a 20 x 30 cm region, shown at the first step only",
        distribution="memgps.tasks.peg_region:DISTRIBUTION",
        reproduce=False,
        defaults={**ARM_DEFAULTS, "iterations": 30},
        # Its drawn holes train with mirror-descent GPS and cue codes.
        generalization=PEG_REGION_GENERALIZATION,
        method="mdgps",
    ),
    TaskEntry(
        name="cubby",
        options="memgps.tasks.cubby:CubbyOptions",
        build="memgps.tasks.cubby:spec",
        env_id="memgps/Cubby-v0",
        description="7-DOF arm pushing a plate or a bottle through a horizontal or vertical slot, "
        "object and slot cued at the first step only, or found by touch with task_options.cue = false (MuJoCo)",
        random_conditions="memgps.tasks.cubby:random_conditions",
        distribution="memgps.tasks.cubby:DISTRIBUTION",
        # The touch design (cue = false) trains longer (cubby.TOUCH_TRAINING_DEFAULTS).
        options_defaults="memgps.tasks.cubby:training_defaults",
        # 20 iterations: issue 10's sample budget.
        defaults={**ARM_DEFAULTS, "iterations": 20},
    ),
    TaskEntry(
        name=FILE_TASK,
        options="memgps.tasks.task_file:TaskFileOptions",
        build="memgps.tasks.task_file:build",
        env_id="memgps/MujocoTask-v0",
        description="a MuJoCo memory task declared in a TOML file (memgps train --task-file FILE)",
        reproduce=False,
        defaults=FILE_TASK_DEFAULTS,
        generalization=FILE_TASK_GENERALIZATION,
        method="mdgps",
        options_defaults="memgps.tasks.task_file:training_defaults",
        distribution="memgps.tasks.task_file:distribution",
    ),
):
    register_task(_entry)
