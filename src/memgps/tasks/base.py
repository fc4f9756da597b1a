"""What every task provides, and the one stepping loop they all share.

A task is split in three parts, as in the dm_control suite:

* **physics** -- a *batched* simulator of ``B`` independent copies of the system
  (:class:`BatchedSystem`), with named read-outs;
* **task logic** -- the conditions (initial states, targets), what the policy
  observes at which time step, the cost, and the metric (:class:`Task`);
* **the stepping loop** -- :func:`rollout`, shared by every task and by every
  kind of controller (linear-Gaussian teachers, neural policies, with or
  without memory).

Conventions (shapes; ``B`` copies, ``T`` steps):

* ``x_t`` (``(B, dX)``) is the full state *before* action ``u_t`` is applied; a
  rollout records ``x_0 .. x_{T-1}`` and ``u_0 .. u_{T-1}``. The last action
  ``u_{T-1}`` is recorded (the cost sees it) but never applied, so every
  recorded state has an action and vice versa.
* ``o_t`` (``(B, dO)``) is what the policy sees at step ``t``; the
  linear-Gaussian teachers see ``x_t``.
* ``extras`` hold per-step read-outs that a cost needs besides ``x`` and ``u``
  (for instance a point Jacobian ``(B, T, 3P, dX)``).

Each task also offers a Gymnasium environment built on the same physics and task
logic (``B = 1``), for users who want the standard ``reset``/``step`` API.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from memgps.core.costs import Cost
from memgps.core.initialization import constant_controller
from memgps.core.lingauss import LinearGaussianController
from memgps.settings import require

MAX_DT = 1.0
"""The longest control step of the Python tasks (nav2d, pointmass), in
seconds. Their episodes are a few seconds at 10-20 steps a second (``T * dt``
is 4 s on nav2d, 2.5 s on pointmass); a step of more than a second is no
control step, and the point mass's initial LQR gains grow like ``dt^2``: its
distances were 1e39 at ``dt = 100`` and NaN at ``dt = 1e6``."""

ActFn = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
"""``act(t, x (B, dX), o (B, dO)) -> u (B, dU)``: the controller in a rollout."""


@dataclass(frozen=True)
class Rollout:
    """Trajectories of ``B`` copies, stacked along time.

    Attributes:
        states: ``(B, T, dX)`` full states ``x_t`` (before ``u_t``).
        actions: ``(B, T, dU)`` the actions ``u_t`` the controller chose.
        observations: ``(B, T, dO)`` what the policy saw, ``o_t``.
        conditions: ``(B,)`` the condition index of each copy.
        extras: per-step read-outs, each ``(B, T, ...)``.
    """

    states: np.ndarray
    actions: np.ndarray
    observations: np.ndarray
    conditions: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)


def as_points(task, name: str, count: int | None = None) -> np.ndarray:
    """The field ``name`` of ``task`` as planar points ``(n, 2)`` (``count=None``)
    or one point ``(2,)`` (``count=1``); :class:`~memgps.settings.SettingError`
    naming the field otherwise."""
    value = getattr(task, name)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if count == 1:
        require(task, name, arr.shape == (2,) and bool(np.all(np.isfinite(arr))), "a finite (x, y) position")
    else:
        require(task, name, arr.ndim == 2 and arr.shape[1] == 2 and len(arr) >= 1 and bool(np.all(np.isfinite(arr))),
                "a non-empty list of finite (x, y) positions")
    return arr


class BatchedSystem(ABC):
    """``B`` independent copies of a task's system, stepped together.

    Subclasses implement the physics; the task decides what is observed.
    """

    def __init__(self, batch_size: int):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size

    @abstractmethod
    def reset(self, conditions: np.ndarray) -> None:
        """Put copy ``b`` in the initial state of condition ``conditions[b]``."""

    @abstractmethod
    def state(self) -> np.ndarray:
        """The full state ``x_t``, ``(B, dX)`` (a copy, safe to keep)."""

    @abstractmethod
    def observation(self, t: int) -> np.ndarray:
        """What the policy sees at step ``t``, ``(B, dO)``."""

    @abstractmethod
    def step(self, t: int, actions: np.ndarray) -> None:
        """Apply ``actions`` (``(B, dU)``) chosen at step ``t``."""

    def extras(self) -> dict[str, np.ndarray]:
        """Per-step read-outs for the cost, each ``(B, ...)``; none by default."""
        return {}


class Task(ABC):
    """A task: its conditions, its system, its cost, and its metric.

    Attributes set by subclasses:
        name: registry name, e.g. ``"nav2d"``.
        horizon: ``T``, the number of time steps of an episode.
        dt: seconds per control step.
        state_dim, action_dim, obs_dim: ``dX``, ``dU``, ``dO``.
        num_conditions: ``M``, how many training conditions the task defines.
    """

    name: str
    horizon: int
    dt: float
    state_dim: int
    action_dim: int
    obs_dim: int
    num_conditions: int

    @abstractmethod
    def make_system(self, batch_size: int) -> BatchedSystem:
        """A fresh batched simulator for ``batch_size`` copies."""

    @abstractmethod
    def initial_state(self, condition: int) -> np.ndarray:
        """``x_0`` of ``condition``, ``(dX,)``."""

    @abstractmethod
    def cost(self, condition: int) -> Cost:
        """The cost of ``condition`` (on physical states and actions)."""

    def _check_condition(self, condition: int) -> None:
        """``ValueError`` unless ``condition`` is in ``[0, num_conditions)``."""
        if not 0 <= int(condition) < self.num_conditions:
            raise ValueError(f"condition must be in [0, {self.num_conditions}); got {condition}")

    @abstractmethod
    def distance(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """The task metric of each trajectory: ``(B, T, dX)``, ``(B,)`` -> ``(B,)``."""

    @property
    @abstractmethod
    def success_threshold(self) -> float:
        """A trajectory succeeds when its distance is below this value."""

    def thresholds(self, conditions: np.ndarray) -> np.ndarray:
        """Per-condition success thresholds ``(B,)``; :attr:`success_threshold`
        for every condition unless a task overrides this."""
        return np.full(len(np.atleast_1d(conditions)), float(self.success_threshold))

    def success(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: distance below the condition's threshold."""
        return self.distance(states, conditions) < self.thresholds(conditions)

    def initial_controller(self, condition: int) -> LinearGaussianController:
        """The physical teacher of ``condition`` before training, ``(T, dU, dX)``.

        By default zero-mean exploration noise of variance
        ``initial_action_var`` (an attribute, 1.0 if absent), without feedback.
        """
        var = float(getattr(self, "initial_action_var", 1.0))
        return constant_controller(self.state_dim, self.action_dim, self.horizon, variance=var)

    def landmarks(self) -> dict[str, np.ndarray]:
        """Named points ``(n, 2 or 3)`` to mark in trajectory plots (none by default)."""
        return {}

    def condition_names(self) -> list[str]:
        """A label per condition for logs and plots."""
        return [f"condition {m}" for m in range(self.num_conditions)]

    def trace_points(self, states: np.ndarray) -> np.ndarray:
        """Points to draw in trajectory plots, ``(B, T, 2 or 3)``.

        By default the first two state entries (a planar position).
        """
        return states[..., :2]


class ConditionDistribution(ABC):
    """The distribution a task's conditions come from.

    :meth:`draw` gives the task options of ``count`` conditions drawn from it
    (the training set of ``--train-conditions``, the unseen conditions of
    ``memgps evaluate``); :meth:`coordinates` places a task's conditions in
    a plane of the condition space, for pictures.

    Attributes:
        labels: the names of the two coordinates.
        key: the task option :meth:`draw` puts the drawn conditions in, a
            list with one entry per condition (so that a few of them can be
            replaced by fresh draws, ``fresh_conditions``).
    """

    labels: tuple[str, str] = ("x", "y")
    key: str = "conditions"

    @abstractmethod
    def draw(self, rng: np.random.Generator, count: int, task_options: Mapping) -> dict:
        """``task_options`` with its conditions replaced by ``count`` drawn ones."""

    @abstractmethod
    def coordinates(self, task: Task) -> np.ndarray:
        """``(M, 2)``: where each condition of ``task`` lies."""

    def spread_coordinates(self, entries: list, task_options: Mapping) -> np.ndarray | None:
        """``(n, d)``: the ``entries`` (of :attr:`key`) in coordinates where the
        distribution is about uniform over a unit cube, in which the training
        conditions of ``condition_draws = "spread"`` are kept apart
        (:func:`farthest_choices`); None: the distribution does not declare
        them, and its conditions can only be drawn independently."""
        return None


def farthest_choices(candidates: np.ndarray, kept: np.ndarray, count: int) -> list[int]:
    """Greedy farthest-point choice: ``count`` row indices of ``candidates``
    ``(N, d)``, each in turn the candidate farthest (the largest Euclidean
    distance to its nearest) from ``kept`` ``(k, d)`` and the ones chosen
    before it; with nothing kept the first pick is candidate 0. Ties go to
    the lower index, so the choice is a function of the inputs."""
    candidates = np.asarray(candidates, dtype=float)
    if not 0 <= count <= len(candidates):
        raise ValueError(f"cannot choose {count} of {len(candidates)} candidates")
    kept = np.asarray(kept, dtype=float).reshape(-1, candidates.shape[1])
    nearest = np.linalg.norm(candidates[:, None] - kept[None], axis=2).min(axis=1, initial=np.inf)
    chosen: list[int] = []
    for _ in range(count):
        pick = int(np.argmax(nearest))
        chosen.append(pick)
        nearest = np.minimum(nearest, np.linalg.norm(candidates - candidates[pick], axis=1))
        nearest[pick] = -np.inf  # chosen once
    return chosen


def points_in_annulus(rng: np.random.Generator, count: int, centre, min_radius: float, max_radius: float) -> np.ndarray:
    """``(count, 2)`` points around ``centre`` at uniform random angles and
    uniform random distances in ``[min_radius, max_radius]``, rounded to 0.1 mm."""
    angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
    radius = rng.uniform(min_radius, max_radius, size=count)
    return np.round(np.asarray(centre, dtype=float) + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1), 4)


@dataclass(frozen=True)
class StartsInAnnulus(ConditionDistribution):
    """Conditions that differ by their start: anywhere in the annulus
    ``min_radius``-``max_radius`` around a point of the task (its ``centre``
    option, e.g. nav2d's target), at uniform random angles and distances.

    Attributes:
        centre: the task option the annulus is around.
        default_centre: its value when the options do not give it.
        min_radius, max_radius: the annulus.
    """

    centre: str
    default_centre: tuple[float, float]
    min_radius: float
    max_radius: float
    labels = ("start x", "start y")
    key = "starts"

    def draw(self, rng: np.random.Generator, count: int, task_options: Mapping) -> dict:
        centre = task_options.get(self.centre, self.default_centre)
        starts = points_in_annulus(rng, count, centre, self.min_radius, self.max_radius)
        return {**dict(task_options), "starts": starts.tolist()}

    def coordinates(self, task: Task) -> np.ndarray:
        return np.asarray(task.starts, dtype=float)

    def spread_coordinates(self, entries: list, task_options: Mapping) -> np.ndarray:
        """The angle on a circle of circumference 1 and the distance as a
        fraction of the annulus' width (both uniform in :meth:`draw`)."""
        offset = np.asarray(entries, dtype=float) - np.asarray(task_options.get(self.centre, self.default_centre), dtype=float)
        radius = np.linalg.norm(offset, axis=1, keepdims=True)
        fraction = (radius - self.min_radius) / (self.max_radius - self.min_radius)
        return np.concatenate([offset / radius / (2 * np.pi), fraction], axis=1)  # the angle's point on the circle


def rollout(task: Task, conditions: np.ndarray, act: ActFn) -> Rollout:
    """Run ``act`` on ``len(conditions)`` copies of ``task`` for ``T`` steps.

    Args:
        task: the task.
        conditions: ``(B,)`` int, the condition of each copy.
        act: the controller, ``act(t, x (B, dX), o (B, dO)) -> u (B, dU)``.

    Returns:
        The :class:`Rollout`; ``u_{T-1}`` is recorded but not applied.
    """
    conditions = np.asarray(conditions, dtype=int)
    B, T = len(conditions), task.horizon
    system = task.make_system(B)
    system.reset(conditions)
    X = np.empty((B, T, task.state_dim))
    U = np.empty((B, T, task.action_dim))
    O = np.empty((B, T, task.obs_dim))
    extras: dict[str, np.ndarray] = {}
    for t in range(T):
        X[:, t] = system.state()
        O[:, t] = system.observation(t)
        for key, value in system.extras().items():
            if key not in extras:
                extras[key] = np.empty((B, T) + value.shape[1:])
            extras[key][:, t] = value
        u = np.asarray(act(t, X[:, t], O[:, t]), dtype=float)
        if u.shape != (B, task.action_dim):
            raise ValueError(
                f"the controller returned actions of shape {u.shape} at t={t}; "
                f"expected {(B, task.action_dim)}"
            )
        U[:, t] = u
        if t + 1 < T:
            system.step(t, u)
    return Rollout(states=X, actions=U, observations=O, conditions=conditions, extras=extras)
