"""2D navigation and return: reach a target, then come back to the start.

The paper's simplest memory task. A point agent in the plane sets its velocity.
In the first half of the episode it must reach a shared target; in the second
half it must return to where it started. The start differs between conditions
and is *not* observed, so a reactive policy arriving at the target cannot know
where to go back to: only memory makes the task solvable.

* Full state (4), what the linear-Gaussian teachers and the cost see:
  position ``p`` (2), start position ``s`` (2, constant within an episode).
* Observation (3), what the policy sees: position ``p`` (2) and the phase flag
  (0 in the first half, 1 in the second).
* Action (2): velocity, ``p' = p + dt u``.
* Cost: ``l2`` on ``p - target`` during the first half (with a larger weight
  at its last step, so that the teachers stay at the target until the phase
  flips) and on ``p - s`` during the second (both through
  :class:`~memgps.core.costs.StateCost`, the second with ``relative_to``), plus
  ``l2`` on the velocity.
* Metric (the paper's): the larger of the minimum distance to the target
  during the first half and the minimum distance to the start during the
  second. Success: below 10% of that condition's start-to-target distance.

Defaults (``T = 40``, ``dt = 0.1``, starts on the unit circle around the target
at 45, 135, 225, 315 degrees): with the full state the task is physically
easy, a 1 m trip in 2 s at well under the speed the cost allows, so the
trajectory-only algorithm solves it within a few iterations.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from memgps.core.costs import ActionCost, Cost, Penalty, Ramp, StateCost
from memgps.settings import check_at_most, check_integer, check_non_negative, check_positive, require
from memgps.tasks.base import MAX_DT, BatchedSystem, StartsInAnnulus, Task, as_points

_R = np.sqrt(0.5)
DEFAULT_STARTS = ((_R, _R), (-_R, _R), (-_R, -_R), (_R, -_R))


class Nav2DSystem(BatchedSystem):
    """``B`` agents; state ``[p (2), s (2)]``."""

    def __init__(self, task: Nav2DTask, batch_size: int):
        super().__init__(batch_size)
        self.task = task
        self._x = np.zeros((batch_size, 4))

    def reset(self, conditions):
        starts = self.task.starts[np.asarray(conditions)]
        self._x = np.concatenate([starts, starts], axis=1)

    def state(self):
        return self._x.copy()

    def observation(self, t):
        if not self.task.observe_phase:
            return self._x[:, :2].copy()
        phase = np.full((self.batch_size, 1), float(t >= self.task.half))
        return np.concatenate([self._x[:, :2], phase], axis=1)

    def step(self, t, actions):
        self._x = self._x.copy()
        self._x[:, :2] += self.task.dt * actions

    def render(self, index: int) -> np.ndarray:
        return _draw(self.task, self._x[index])


@dataclass(frozen=True)
class Nav2DTask(Task):
    """See the module docstring.

    Attributes:
        starts: one start position per condition (``(M, 2)``; stored as an array).
        target: the shared target position.
        horizon: ``T`` (even; the second half starts at ``T/2``).
        dt: seconds per step, at most 1 (:data:`~memgps.tasks.base.MAX_DT`).
        position_weight: weight of the squared distance to the current goal.
        switch_weight: extra weight on the distance to the target at the last
            step of the first half. Without it the teachers, which see the
            whole horizon, leave the target early to shorten the trip back;
            a policy that only observes the phase flag would then need its
            memory as a clock. With it the teachers stay until the phase flips.
        action_weight: weight of the squared velocity.
        max_speed: bound of the Gymnasium action space (the dynamics do not clip).
        initial_action_var: variance of the initial teachers' velocity noise.
        observe_phase: the policy also sees the phase flag (0 in the first
            half, 1 in the second). ``False`` is the paper's observation (the
            position only): memory must then carry both the start and when to
            turn back.
    """

    starts: tuple[tuple[float, float], ...] = DEFAULT_STARTS
    target: tuple[float, float] = (0.0, 0.0)
    horizon: int = 40
    dt: float = 0.1
    position_weight: float = 1.0
    switch_weight: float = 20.0
    action_weight: float = 1e-2
    max_speed: float = 10.0
    initial_action_var: float = 0.1
    observe_phase: bool = True

    name = "nav2d"
    state_dim = 4
    action_dim = 2

    @property
    def obs_dim(self) -> int:
        return 3 if self.observe_phase else 2

    def __post_init__(self):
        starts = as_points(self, "starts")
        target = as_points(self, "target", count=1)
        check_positive(self, "dt", "max_speed", "initial_action_var")
        check_at_most(self, "dt", MAX_DT, "seconds per control step")
        check_non_negative(self, "position_weight", "switch_weight", "action_weight")
        check_integer(self, "horizon", minimum=2)
        require(self, "horizon", self.horizon % 2 == 0, "an even number >= 2")
        require(self, "observe_phase", isinstance(self.observe_phase, (bool, np.bool_)), "true or false")
        require(self, "starts", not np.any(np.linalg.norm(starts - target, axis=1) == 0),
                "positions that all differ from the target")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "target", target)

    @property
    def half(self) -> int:
        return self.horizon // 2

    @property
    def num_conditions(self) -> int:
        return len(self.starts)

    @property
    def action_low(self):
        return np.full(2, -self.max_speed)

    @property
    def action_high(self):
        return np.full(2, self.max_speed)

    @property
    def success_threshold(self) -> float:
        """The smallest per-condition threshold (see :meth:`thresholds`)."""
        return float(self.thresholds(np.arange(self.num_conditions)).min())

    def thresholds(self, conditions):
        conditions = np.atleast_1d(np.asarray(conditions, dtype=int))
        return 0.1 * np.linalg.norm(self.starts[conditions] - self.target, axis=1)

    def make_system(self, batch_size):
        return Nav2DSystem(self, batch_size)

    def initial_state(self, condition):
        return np.concatenate([self.starts[condition], self.starts[condition]])

    def cost(self, condition) -> Cost:
        l2 = Penalty("l2")
        return (
            StateCost(
                indices=[0, 1], target=self.target, weights=self.position_weight, penalty=l2,
                ramp=Ramp("constant", stop=self.half),
            )
            + StateCost(
                indices=[0, 1], target=self.target, weights=self.switch_weight, penalty=l2,
                ramp=Ramp("constant", start=self.half - 1, stop=self.half),
            )
            + StateCost(
                indices=[0, 1], relative_to=[2, 3], target=np.zeros(2), weights=self.position_weight,
                penalty=l2, ramp=Ramp("constant", start=self.half),
            )
            + ActionCost(weights=self.action_weight)
        )

    def condition_names(self) -> list[str]:
        return [f"start ({x:+.2f}, {y:+.2f})" for x, y in self.starts]

    def landmarks(self) -> dict[str, np.ndarray]:
        """Points to mark in trajectory plots."""
        return {"target": self.target[None], "starts": self.starts}

    def distance(self, states, conditions):
        p, s = states[..., :2], states[..., 2:4]
        to_target = np.linalg.norm(p[:, : self.half] - self.target, axis=-1).min(axis=1)
        to_start = np.linalg.norm(p[:, self.half :] - s[:, self.half :], axis=-1).min(axis=1)
        return np.maximum(to_target, to_start)


def _draw(task: Nav2DTask, x: np.ndarray, size: int = 128) -> np.ndarray:
    """A small top-down picture: target (red), start (green), agent (blue)."""
    img = np.full((size, size, 3), 255, dtype=np.uint8)
    pts = np.concatenate([task.starts, task.target[None]])
    lo, hi = pts.min(0) - 0.5, pts.max(0) + 0.5
    scale = (size - 1) / np.max(hi - lo)

    def dot(p, color, r=3):
        c = np.clip(((p - lo) * scale).astype(int), 0, size - 1)
        img[max(0, size - 1 - c[1] - r) : size - c[1] + r, max(0, c[0] - r) : c[0] + r + 1] = color

    dot(task.target, (220, 40, 40))
    dot(x[2:4], (40, 160, 40))
    dot(x[:2], (40, 40, 220), r=2)
    return img


PAPER_OBSERVATION_HIDDEN_SIZES = [40]
"""The MLP width that the paper's observation (``observe_phase = false``)
gets by default instead of the paper's 1 x 10: its memory must carry both the
start and when to turn back, and at 1 x 10 the network was the bottleneck
(the widths tried and their rates: docs/robustness.md)."""


def training_defaults(task_options: Mapping[str, Any]) -> dict[str, Any]:
    """RunConfig defaults that depend on nav2d's ``task_options``: with the
    paper's observation (``observe_phase = false``) the networks are 1 x 40
    (:data:`PAPER_OBSERVATION_HIDDEN_SIZES`), for every method, so that the
    controls get the memory policy's network."""
    if not task_options.get("observe_phase", Nav2DTask.observe_phase):
        return {"policy": {"hidden_sizes": list(PAPER_OBSERVATION_HIDDEN_SIZES)}}
    return {}


def random_conditions(
    rng: np.random.Generator, num_starts: int = 4, min_radius: float = 0.5, max_radius: float = 1.5,
    target_box: float = 1.0,
) -> dict:
    """A random nav2d condition set: the target uniform in the square
    ``[-target_box, target_box]^2``, and ``num_starts`` starts at uniform random
    angles and distances in ``[min_radius, max_radius]`` from it;
    ``task_options`` for :class:`Nav2DTask`."""
    target = rng.uniform(-target_box, target_box, size=2)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=num_starts)
    radius = rng.uniform(min_radius, max_radius, size=num_starts)
    starts = target + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return {"starts": np.round(starts, 4).tolist(), "target": np.round(target, 4).tolist()}


DISTRIBUTION = StartsInAnnulus(centre="target", default_centre=(0.0, 0.0), min_radius=0.5, max_radius=1.5)
"""nav2d's conditions: a start anywhere 0.5-1.5 from the target (the random
condition sets' range), the target where the options put it."""
