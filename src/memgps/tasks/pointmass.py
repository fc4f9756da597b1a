"""A 2D point mass with double-integrator dynamics that must reach a goal.

The smallest task that exercises the whole trajectory-optimization loop: the
fitted linear dynamics are exact up to noise, so it checks the numerics rather
than the modelling.

* State (4): position ``p`` (2), velocity ``v`` (2). Observation: the state.
* Action (2): force, ``p' = p + dt v + dt^2/2 u``, ``v' = v + dt u``.
* Conditions: start positions (at rest); the goal is shared.
* Cost: ``l2`` on the distance to the goal at every step (weight
  ``position_weight``, times ``final_weight`` at the last step), on the final
  velocity, and on the force.
* Metric: distance to the goal at the last step; success below ``0.05``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memgps.core.costs import ActionCost, Cost, Penalty, Ramp, StateCost
from memgps.core.initialization import init_lqr
from memgps.settings import check_at_most, check_integer, check_non_negative, check_positive
from memgps.tasks.base import MAX_DT, BatchedSystem, StartsInAnnulus, Task, as_points

DEFAULT_STARTS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


class PointMassSystem(BatchedSystem):
    """``B`` point masses; state ``[p (2), v (2)]``."""

    def __init__(self, task: PointMassTask, batch_size: int):
        super().__init__(batch_size)
        self.task = task
        self._x = np.zeros((batch_size, 4))

    def reset(self, conditions):
        self._x = np.zeros((self.batch_size, 4))
        self._x[:, :2] = self.task.starts[np.asarray(conditions)]

    def state(self):
        return self._x.copy()

    def observation(self, t):
        return self._x.copy()

    def step(self, t, actions):
        dt = self.task.dt
        p, v = self._x[:, :2], self._x[:, 2:]
        self._x = np.concatenate([p + dt * v + 0.5 * dt**2 * actions, v + dt * actions], axis=1)


@dataclass(frozen=True)
class PointMassTask(Task):
    """See the module docstring.

    Attributes:
        starts: one start position per condition.
        goal: the goal position.
        horizon: ``T``.
        dt: seconds per step, at most 1 (:data:`~memgps.tasks.base.MAX_DT`).
        position_weight, final_weight, velocity_weight, action_weight: cost weights.
        initial_action_var: exploration variance of the initial controllers,
            LQR stabilizers around the start (:func:`~memgps.core.initialization.init_lqr`).
    """

    starts: tuple[tuple[float, float], ...] = DEFAULT_STARTS
    goal: tuple[float, float] = (0.0, 0.0)
    horizon: int = 50
    dt: float = 0.05
    position_weight: float = 1.0
    final_weight: float = 50.0
    velocity_weight: float = 10.0
    action_weight: float = 1e-3
    initial_action_var: float = 1.0

    name = "pointmass"
    state_dim = 4
    action_dim = 2
    obs_dim = 4
    success_threshold = 0.05

    def __post_init__(self):
        check_positive(self, "dt", "initial_action_var")
        check_at_most(self, "dt", MAX_DT, "seconds per control step")
        check_non_negative(self, "position_weight", "final_weight", "velocity_weight", "action_weight")
        check_integer(self, "horizon", minimum=2)
        starts = as_points(self, "starts")
        goal = as_points(self, "goal", count=1)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "goal", goal)

    @property
    def num_conditions(self) -> int:
        return len(self.starts)

    def make_system(self, batch_size):
        return PointMassSystem(self, batch_size)

    def initial_state(self, condition):
        return np.concatenate([self.starts[condition], np.zeros(2)])

    def cost(self, condition) -> Cost:
        return (
            StateCost(
                indices=[0, 1],
                target=self.goal,
                weights=self.position_weight,
                penalty=Penalty("l2"),
                ramp=Ramp("constant", final_multiplier=self.final_weight),
            )
            + StateCost(
                indices=[2, 3],
                target=np.zeros(2),
                weights=self.velocity_weight,
                penalty=Penalty("l2"),
                ramp=Ramp("final_only"),
            )
            + ActionCost(weights=self.action_weight)
        )

    def distance(self, states, conditions):
        return np.linalg.norm(states[:, -1, :2] - self.goal, axis=-1)

    def landmarks(self) -> dict[str, np.ndarray]:
        """Points to mark in trajectory plots."""
        return {"goal": self.goal[None]}

    def initial_controller(self, condition):
        return init_lqr(self.initial_state(condition), 2, self.horizon, self.dt, init_var=self.initial_action_var)


DISTRIBUTION = StartsInAnnulus(centre="goal", default_centre=(0.0, 0.0), min_radius=1.0, max_radius=2.0)
"""The point mass's conditions: a start anywhere 1-2 from the goal (the
default starts are 1.41 away)."""
