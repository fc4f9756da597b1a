"""Task files: a MuJoCo memory task declared in TOML.

A task file holds the sections of a :class:`~memgps.tasks.mujoco_task.MujocoTaskSpec`
(``[model]``, ``[time]``, ``[state]``, ``[observation]``, ``[initial]``,
``[[conditions]]``, ``[[cost.points]]``, ``[[cost.state]]``, ``[cost.action]``,
``[metric]``, ``[teacher]``, ``[render]``, ``[training]``); every key is read
by :func:`memgps.settings.read_dataclass`, so an unknown or missing key, a
wrong type or shape, a joint, body or site the model does not have are errors
naming the file and the key. ``docs/tasks/mujoco_task.md`` is the reference,
``examples/reacher_cue.toml`` and ``examples/peg_sort.toml`` are worked
examples. ``memgps train --task-file FILE`` trains one (the registered task
``mujoco`` with ``task_options.file``); ``gym.make("memgps/MujocoTask-v0",
file=FILE)`` is its Gymnasium env.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from memgps.errors import ConfigError
from memgps.settings import read_dataclass, read_toml
from memgps.tasks.base import ConditionDistribution
from memgps.tasks.registry import NOT_TRAINING_DEFAULTS
from memgps.tasks.mujoco_task import (
    ASSET_PREFIX,
    ConditionSpec,
    ModelSpec,
    MujocoTask,
    MujocoTaskSpec,
    TargetSpec,
    asset_path,
)


@dataclass(frozen=True)
class TaskFileOptions:
    """The options (``task_options``) of the registered task ``mujoco``.

    Attributes:
        file: the task file.
        conditions: ``[[conditions]]`` tables that replace the file's (what
            its ``[distribution]`` draws; None: the file's own).
    """

    file: str
    conditions: tuple[Mapping[str, Any], ...] | None = None


def load_task_file(file: str | os.PathLike) -> MujocoTaskSpec:
    """The spec of a task file: relative model paths resolved from the file's
    folder, ``name`` defaulting to the file's stem. Errors name the file and the key."""
    path = Path(file).expanduser().resolve()
    source = f"task file {str(file)!r}"
    data = read_toml(path, "task file")
    if isinstance(data, dict):
        data.setdefault("name", path.stem)
    spec = read_dataclass(MujocoTaskSpec, data, source=source)
    fixed = [key for key in NOT_TRAINING_DEFAULTS if key in spec.training]
    if fixed:
        raise ConfigError(f"{source}: training.{fixed[0]} cannot be set by a task file's [training] table "
                          f"(it holds run settings for this task; {', '.join(NOT_TRAINING_DEFAULTS)} are the run's own)")
    conditions = tuple(c if c.model is None else dataclasses.replace(c, model=_resolved(c.model, path.parent,
                                                                                         f"{source}: conditions[{m}].model"))
                       for m, c in enumerate(spec.conditions))
    return dataclasses.replace(spec, model=_resolved(spec.model, path.parent, f"{source}: model"), conditions=conditions)


def model_file_path(text: str, folder: Path) -> Path:
    """The file a task file's ``model.file`` or ``model.scene`` names: a
    ``memgps:`` asset, an absolute path, or a path relative to ``folder``
    (the task file's)."""
    if text.startswith(ASSET_PREFIX):
        return Path(asset_path(text[len(ASSET_PREFIX):]))
    p = Path(os.path.expanduser(text))
    return p if p.is_absolute() else folder / p


def _resolved(model: ModelSpec, folder: Path, where: str) -> ModelSpec:
    """``model`` with its ``file`` or ``scene`` an absolute path (that exists)."""
    changes = {}
    for key in ("file", "scene"):
        text = getattr(model, key)
        if text is not None:
            resolved = model_file_path(text, folder)
            if not resolved.is_file():
                raise ConfigError(f"{where}.{key} is {text!r}; no such file ({resolved})")
            changes[key] = str(resolved)
    return dataclasses.replace(model, **changes)


def build(options: TaskFileOptions, nthread: int | None = None) -> MujocoTask:
    """The task of a task file (errors name the file and the key)."""
    spec = load_task_file(options.file)
    if options.conditions is not None:
        conditions = tuple(read_dataclass(ConditionSpec, c, f"task_options.conditions[{m}]", f"task file {options.file!r}")
                           for m, c in enumerate(options.conditions))
        spec = dataclasses.replace(spec, conditions=conditions)
    return MujocoTask(spec, nthread=nthread, source=f"task file {options.file!r}")


@dataclass(frozen=True)
class FileConditions(ConditionDistribution):
    """A task file's ``[distribution]`` (:class:`~memgps.tasks.mujoco_task.DistributionSpec`)."""

    spec: MujocoTaskSpec
    labels = ("drawn value 1", "drawn value 2")

    def draw(self, rng, count: int, task_options) -> dict:
        drawn = self.spec.distribution.conditions(self.spec, rng, count)
        return {**dict(task_options), "conditions": [_table(c) for c in drawn]}

    def coordinates(self, task) -> np.ndarray:
        """The first two entries of each condition's cue (the drawn values, with ``cue = "drawn"``)."""
        return np.asarray(task.cues, dtype=float)[:, :2]


def distribution(task_options) -> FileConditions | None:
    """The distribution of a task file's conditions (None if it declares none)."""
    file = task_options.get("file")
    spec = load_task_file(file) if isinstance(file, str) else None
    return None if spec is None or spec.distribution is None else FileConditions(spec)


def _table(condition: ConditionSpec) -> dict[str, Any]:
    """A condition as a ``[[conditions]]`` table (plain data)."""
    out: dict[str, Any] = {"name": condition.name, "cue": list(condition.cue)}
    for key in ("qpos", "qvel"):
        if getattr(condition, key) is not None:
            out[key] = list(getattr(condition, key))
    for key in ("body_pos", "site_pos"):
        if getattr(condition, key):
            out[key] = {k: list(v) for k, v in getattr(condition, key).items()}
    out["targets"] = {site: ({k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(t).items()
                              if v is not None} if isinstance(t, TargetSpec) else list(t))
                      for site, t in condition.targets.items()}
    if condition.model is not None:
        raise ConfigError("a drawn condition cannot have a model of its own")
    return out


def training_defaults(task_options) -> dict:
    """RunConfig overrides of a task file (its ``[training]`` table)."""
    file = task_options.get("file")
    return {} if not isinstance(file, str) else dict(load_task_file(file).training)
