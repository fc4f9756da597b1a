"""Registered tasks: how to build each one, and its default settings per method.

The defaults are the settings the task is known to work with (the paper's,
where it gives them); a TOML file or command-line flags override them.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from memgps.errors import ConfigError
from memgps.tasks.base import Task


@dataclass(frozen=True)
class TaskSpec:
    """A registered task.

    Attributes:
        name: the registry name.
        factory: ``"module:Class"`` of the :class:`~memgps.tasks.base.Task`.
        description: one line for ``memgps tasks``.
        defaults: overrides of :class:`~memgps.experiments.config.RunConfig`
            (for every method; a method's own defaults go above them).
        random_conditions: ``"module:function"``, ``function(rng) -> task_options``
            drawing a random condition set (``memgps sweep --random-conditions``).
        reproduce: whether ``memgps reproduce`` runs the task by default (the
            paper's tasks; not the point-mass demo). A newly registered task
            is included unless it says otherwise.
        options_defaults: ``"module:function"``,
            ``function(task_options) -> overrides``: defaults that depend on
            the task's options (a task file's ``[training]`` table), above
            :attr:`defaults` and the method's defaults.
    """

    name: str
    factory: str
    description: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    random_conditions: str | None = None
    reproduce: bool = True
    options_defaults: str | None = None

    def build(self, options: Mapping[str, Any] | None = None) -> Task:
        module, cls = self.factory.split(":")
        task_cls = getattr(importlib.import_module(module), cls)
        try:
            return task_cls(**dict(options or {}))
        except TypeError as exc:
            raise ConfigError(f"bad task_options for task {self.name!r}: {exc}") from exc
        except ValueError as exc:
            raise ConfigError(f"bad task_options for task {self.name!r}: {exc}") from exc


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> None:
    TASKS[spec.name] = spec


def get_task_spec(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; registered tasks: {', '.join(sorted(TASKS))}")
    return TASKS[name]


def build_task(name: str, options: Mapping[str, Any] | None = None) -> Task:
    return get_task_spec(name).build(options)


def task_defaults(name: str, task_options: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The task's RunConfig defaults: those for any options, and those that
    depend on ``task_options`` (which go above the method's defaults)."""
    spec = get_task_spec(name)
    extra: dict[str, Any] = {}
    if spec.options_defaults is not None:
        module, fn = spec.options_defaults.split(":")
        extra = getattr(importlib.import_module(module), fn)(dict(task_options or {}))
    return dict(spec.defaults), extra


def reproduction_tasks() -> list[str]:
    """The registered tasks ``memgps reproduce`` runs by default, in registration order."""
    return [name for name, spec in TASKS.items() if spec.reproduce]


ARM_DEFAULTS = {
    "memory": {"dim": 7, "initial_action_var": 1e-3},
    "policy": {"hidden_sizes": [40, 40]},
}
"""The MuJoCo arm tasks' settings (peg_sort, cubby): 7 memory states, a 2 x 40
network, and memory writes explored with variance 1e-3, not 0.1: the
teachers' write noise stays near its initial level for the whole run, and at
0.1 it drowned the cue's code, so both holes' policies could end in one hole
(docs/robustness.md) and cubby's bottle forgot its slot (docs/tasks/cubby.md);
measured on tuning seeds."""


def random_task_options(name: str, seed: int) -> dict[str, Any]:
    """``task_options`` of a condition set drawn at random from ``seed``
    (the task's own ``random_conditions(rng)``; see each task's docs)."""
    spec = get_task_spec(name)
    if spec.random_conditions is None:
        raise ConfigError(f"task {name!r} cannot draw random condition sets")
    module, fn = spec.random_conditions.split(":")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D656D]))
    return getattr(importlib.import_module(module), fn)(rng)


register_task(
    TaskSpec(
        name="pointmass",
        factory="memgps.tasks.pointmass:PointMassTask",
        description="2D double-integrator point mass reaching a goal from 4 starts (trajectory-only demo)",
        reproduce=False,
        defaults={
            "iterations": 10,
            "trajopt": {"kl_step": 1.0},
            "sampling": {"smooth_noise_sigma": 0.0},
            "memory": {"dim": 0},
            "policy": {"hidden_sizes": [40, 40]},
        },
    )
)

register_task(
    TaskSpec(
        name="nav2d",
        factory="memgps.tasks.nav2d:Nav2DTask",
        description="2D navigation to a target and back to the unobserved start (needs memory)",
        random_conditions="memgps.tasks.nav2d:random_conditions",
        # The paper's observation (observe_phase = false) gets a 1 x 40 network.
        options_defaults="memgps.tasks.nav2d:training_defaults",
        # 30 iterations, not 20: with nu capped, runs no longer lose solved
        # conditions late, so the extra iterations turn late runs into
        # stable ones (docs/robustness.md, measured on tuning seeds).
        defaults={
            "iterations": 30,
            "trajopt": {"kl_step": 0.5},
            "sampling": {"smooth_noise_sigma": 0.0},
            "memory": {"dim": 4, "action_cost": 0.03, "initial_action_var": 0.01},
            # lstm_size: the LSTM and hybrid policies' recurrent layer (the
            # MLP does not read it), the best of the tuning grid of
            # docs/baselines.md.
            "policy": {"hidden_sizes": [10], "train_iterations": 300, "batch_size": 0, "lstm_size": 20},
        },
    )
)

register_task(
    TaskSpec(
        name="peg_sort",
        factory="memgps.tasks.peg_sort:PegSortTask",
        description="7-DOF arm sorting a peg into the hole cued at the first step only (MuJoCo)",
        random_conditions="memgps.tasks.peg_sort:random_conditions",
        defaults={**ARM_DEFAULTS, "iterations": 30},  # 30 as nav2d's (docs/robustness.md)
    )
)

register_task(
    TaskSpec(
        name="cubby",
        factory="memgps.tasks.cubby:CubbyTask",
        random_conditions="memgps.tasks.cubby:random_conditions",
        description="7-DOF arm pushing a plate or a bottle through a horizontal or vertical slot, "
        "object and slot cued at the first step only (MuJoCo)",
        # peg_sort's settings on the same arm (chosen on seeds 0-19 only,
        # docs/tasks/cubby.md); 20 iterations, issue 10's sample budget.
        defaults={**ARM_DEFAULTS, "iterations": 20},
    )
)

register_task(
    TaskSpec(
        name="mujoco",
        factory="memgps.tasks.mujoco_task:MujocoTask",
        description="a MuJoCo memory task declared in a TOML file (memgps train --task-file FILE)",
        reproduce=False,
        defaults={
            "iterations": 15,
            "policy": {"hidden_sizes": [40, 40]},
        },
        options_defaults="memgps.tasks.mujoco_task:training_defaults",
    )
)
