"""A Gymnasium environment over any :class:`~memgps.tasks.base.Task`.

The environment runs one copy of the task's batched system (``B = 1``), so
it steps exactly like the rollouts the algorithms collect. An episode has
``T = task.horizon`` calls to ``step``; ``truncated`` becomes true at the last.

* ``reset(seed=..., options={"condition": i})`` starts condition ``i``; without
  an option the condition is drawn from the env's seeded generator.
* ``reward`` is minus the task cost of the step just taken.
* ``info["state"]`` is the full state ``x_t`` (the teachers' input; the policy
  gets the observation), ``info["condition"]`` the condition, ``info["t"]`` the
  step of the returned observation. At the last step ``info["distance"]`` and
  ``info["success"]`` give the task metric of the episode (computed on the
  states ``x_0 .. x_{T-1}``, as for training rollouts).

Every registered task's Gymnasium id makes its env through :func:`make_env`:
``gym.make("memgps/Nav2D-v0", starts=[...])`` builds nav2d with those
``task_options``; the MuJoCo tasks also take ``width`` and ``height`` for
``render_mode="rgb_array"``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from memgps.tasks.base import Task


def make_env(task: str, render_mode: str | None = None, width: int | None = None, height: int | None = None,
             **task_options: Any) -> TaskEnv:
    """The env of the registered ``task`` built with ``task_options``;
    ``width`` x ``height`` the size of rendered images (MuJoCo tasks, within
    the model's offscreen buffer)."""
    from memgps.tasks.registry import build_task

    built = build_task(task, task_options)
    if width is not None or height is not None:
        if not hasattr(built, "render_size"):
            raise ValueError(f"task {task!r} renders at one size; width and height apply to the MuJoCo tasks")
        h, w = built.render_size
        built.render_size = _checked_size(built, int(width or w), int(height or h))
    env = TaskEnv(built, render_mode=render_mode)
    env.registered_task = task
    return env


def _checked_size(task, width: int, height: int) -> tuple[int, int]:
    vis = task.model.vis.global_
    if not (0 < width <= vis.offwidth and 0 < height <= vis.offheight):
        raise ValueError(
            f"width x height must be within the model's offscreen buffer, {vis.offwidth} x {vis.offheight}; "
            f"got {width} x {height}"
        )
    return height, width


class TaskEnv(gym.Env):
    """Gymnasium view of a task (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: Task, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None; got {render_mode!r}"
            )
        self.task = task
        self.registered_task: str | None = None  # the registry name, when made by make_env
        self.render_mode = render_mode
        low, high = task_action_bounds(task)
        self.action_space = gym.spaces.Box(low=low, high=high, dtype=np.float64)
        self.observation_space = gym.spaces.Box(
            low=-np.inf, high=np.inf, shape=(task.obs_dim,), dtype=np.float64
        )
        self._system = task.make_system(1)
        self._t = 0
        self._condition = 0
        T = task.horizon
        self._states = np.zeros((1, T, task.state_dim))
        self._actions = np.zeros((1, T, task.action_dim))
        self._extras: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        condition = options.pop("condition", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; the only option is 'condition'")
        M = self.task.num_conditions
        if condition is None:
            condition = int(self.np_random.integers(M))
        # Integers only: int(1.9) would silently start condition 1.
        if isinstance(condition, (bool, np.bool_)) or not isinstance(condition, (int, np.integer)) or not 0 <= condition < M:
            raise ValueError(f"options['condition'] must be an integer in [0, {M}); got {condition!r}")
        self._condition = int(condition)
        self._t = 0
        self._states[:] = 0.0
        self._actions[:] = 0.0
        self._extras = {}
        self._system.reset(np.array([self._condition]))
        self._record()
        return self._observation(), self._info()

    def step(self, action):
        if self._t >= self.task.horizon:
            raise RuntimeError("step() called after the episode ended; call reset()")
        dU = self.task.action_dim
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action must be {dU} numbers, shape ({dU},); got {action!r}") from None
        if u.size != dU:
            raise ValueError(f"action must have shape ({dU},) (this task has {dU} action dimensions); got shape {u.shape}")
        u = u.reshape(1, dU)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action has non-finite entries: {u[0]}")
        t = self._t
        self._actions[0, t] = u[0]
        reward = -self._step_cost(t)
        self._system.step(t, u)
        self._t += 1
        truncated = self._t >= self.task.horizon
        if not truncated:
            self._record()
        info = self._info()
        if truncated:
            conds = np.array([self._condition])
            info["distance"] = float(self.task.distance(self._states, conds)[0])
            info["success"] = bool(info["distance"] < self.task.thresholds(conds)[0])
        obs = self._observation() if not truncated else self._system_observation_at_end()
        return obs, float(reward), False, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._system.render(0)

    def close(self):
        close = getattr(self._system, "close", None)
        if close is not None:
            close()

    # -------------------------------------------------------------- helpers
    def _record(self) -> None:
        t = self._t
        self._states[0, t] = self._system.state()[0]
        for key, value in self._system.extras().items():
            if key not in self._extras:
                self._extras[key] = np.zeros((1, self.task.horizon) + value.shape[1:])
            self._extras[key][0, t] = value[0]

    def _observation(self) -> np.ndarray:
        return self._system.observation(self._t)[0].astype(np.float64)

    def _system_observation_at_end(self) -> np.ndarray:
        # After the last step the episode is over; the observation of the
        # (unrecorded) final state is still a valid point of the space.
        return self._system.observation(self.task.horizon - 1)[0].astype(np.float64)

    def _info(self) -> dict[str, Any]:
        return {
            "state": self._system.state()[0].copy(),
            "condition": self._condition,
            "t": self._t,
        }

    def _step_cost(self, t: int) -> float:
        # The cost's ramps depend on the horizon, so it is evaluated on the
        # full-length buffers and step t is read off.
        cost = self.task.cost(self._condition)
        return float(cost.value(self._states, self._actions, self._extras)[0, t])


def task_action_bounds(task: Task) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of the action space: ``task.action_low/high`` if the task
    defines them, else unbounded."""
    low = getattr(task, "action_low", None)
    high = getattr(task, "action_high", None)
    dU = task.action_dim
    low = np.full(dU, -np.inf) if low is None else np.broadcast_to(np.asarray(low, float), (dU,)).copy()
    high = np.full(dU, np.inf) if high is None else np.broadcast_to(np.asarray(high, float), (dU,)).copy()
    return low, high
