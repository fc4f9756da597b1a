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
from dataclasses import dataclass
from pathlib import Path

from memgps.errors import ConfigError
from memgps.settings import read_dataclass, read_toml
from memgps.tasks.mujoco_task import ASSET_PREFIX, ModelSpec, MujocoTask, MujocoTaskSpec, asset_path


@dataclass(frozen=True)
class TaskFileOptions:
    """The options (``task_options``) of the registered task ``mujoco``.

    Attributes:
        file: the task file.
    """

    file: str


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


NOT_TRAINING_DEFAULTS = ("task", "task_options", "method", "seed")
"""Run settings a task's ``[training]`` table cannot set."""


def _resolved(model: ModelSpec, folder: Path, where: str) -> ModelSpec:
    """``model`` with its ``file`` or ``scene`` an absolute path (that exists)."""
    changes = {}
    for key in ("file", "scene"):
        text = getattr(model, key)
        if text is not None:
            if text.startswith(ASSET_PREFIX):
                resolved = Path(asset_path(text[len(ASSET_PREFIX):]))
            else:
                p = Path(os.path.expanduser(text))
                resolved = p if p.is_absolute() else folder / p
            if not resolved.is_file():
                raise ConfigError(f"{where}.{key} is {text!r}; no such file ({resolved})")
            changes[key] = str(resolved)
    return dataclasses.replace(model, **changes)


def build(options: TaskFileOptions, nthread: int | None = None) -> MujocoTask:
    """The task of a task file (errors name the file and the key)."""
    return MujocoTask(load_task_file(options.file), nthread=nthread, source=f"task file {options.file!r}")


def training_defaults(task_options) -> dict:
    """RunConfig overrides of a task file (its ``[training]`` table)."""
    file = task_options.get("file")
    return {} if not isinstance(file, str) else dict(load_task_file(file).training)
