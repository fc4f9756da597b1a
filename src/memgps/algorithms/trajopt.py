"""Trajectory optimization alone: linear-Gaussian controllers, no policy.

One iteration, for every condition at once:

1. expand the cost around the new samples;
2. fit the dynamics (GMM prior) and insert the memory block;
3. adapt the KL step from the previous iteration's predicted and actual gains;
4. take the KL-constrained LQR step from the controller that was sampled.

This is the teacher of guided policy search without the policy, and the
baseline that says how hard a task is with full state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memgps.algorithms.config import DynamicsConfig, SamplingConfig, TrajOptConfig
from memgps.algorithms.local_models import (
    DynamicsModels,
    evaluate_costs,
    initial_teachers,
    kl_step,
    laplace_step_multiplier,
    teacher_samples,
    trajopt_record,
)
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import QuadraticTerm
from memgps.core.memory import MemoryLayout
from memgps.core.state import optional, record_from_state, record_state, value_from_state, value_state
from memgps.sampling import SampleBatch
from memgps.tasks.base import Task
from memgps.timing import Stopwatch


@dataclass(frozen=True)
class LocalModel:
    """The model an iteration optimized under: cost, dynamics, sampled controllers."""

    cost: QuadraticTerm
    dynamics: LinearGaussianDynamics
    controllers: LinearGaussianController


class TrajOptAlgorithm:
    """See the module docstring.

    Args:
        task: the task.
        initial_controllers: ``(M, ...)`` teachers on the augmented system.
        memory_action_cost: weight of ``0.5 |a|^2`` on memory writes.
        trajopt: step settings.
        dynamics: fitting settings.
        seed: seeds the dynamics priors.
        layout, sampling: the task's memory layout and how teachers are
            sampled (for :meth:`sample`).
    """

    delivered_policy = None  # no policy: a run evaluates the teachers' means

    def __init__(
        self,
        task: Task,
        initial_controllers: LinearGaussianController,
        *,
        memory_action_cost: float,
        trajopt: TrajOptConfig,
        dynamics: DynamicsConfig,
        seed: int,
        layout: MemoryLayout | None = None,
        sampling: SamplingConfig = SamplingConfig(),
    ):
        M = initial_controllers.batch_shape[0]
        self.task = task
        self.layout = layout
        self.sampling = sampling
        self.config = trajopt
        self.memory_action_cost = memory_action_cost
        self.controllers = initial_controllers
        self.dynamics_models = DynamicsModels(M, dynamics, seed)
        self.eta = np.full(M, trajopt.initial_eta)
        self.step_mult = np.full(M, trajopt.initial_step_mult)
        self.previous: LocalModel | None = None
        self.clock = Stopwatch()

    @classmethod
    def build(cls, config, task: Task, layout: MemoryLayout, policy_kind: None = None) -> TrajOptAlgorithm:
        """The algorithm of the run ``config`` (see :mod:`memgps.algorithms.registry`)."""
        return cls(task, initial_teachers(task, layout, config.memory),
                   memory_action_cost=config.memory.action_cost, trajopt=config.trajopt, dynamics=config.dynamics,
                   seed=config.seed, layout=layout, sampling=config.sampling)

    def sample(self, rng) -> SampleBatch:
        """This iteration's samples of the teachers."""
        return teacher_samples(self.task, self.controllers, self.layout, self.sampling, rng)

    def iteration_record(self, info: dict) -> dict:
        """The iteration's fields in results.json: sample costs and the KL steps."""
        return {"sample_cost": np.asarray(info["sample_cost"]).tolist(), **trajopt_record(info)}

    def state_dict(self) -> dict:
        """Everything the next iteration needs, as a state tree (see :mod:`memgps.core.state`)."""
        return {
            "controllers": value_state(self.controllers),
            "dynamics_models": self.dynamics_models.state_dict(),
            "eta": self.eta.copy(),
            "step_mult": self.step_mult.copy(),
            "previous": optional(self.previous, record_state),
        }

    def load_state_dict(self, state: dict) -> None:
        self.controllers = value_from_state(LinearGaussianController, state["controllers"])
        self.dynamics_models.load_state_dict(state["dynamics_models"])
        self.eta = np.array(state["eta"], dtype=float)
        self.step_mult = np.array(state["step_mult"], dtype=float)
        self.previous = optional(state["previous"], lambda s: record_from_state(LocalModel, s))

    def iteration(self, samples: SampleBatch) -> dict:
        with self.clock("costs"):
            cost, sample_costs = evaluate_costs(self.task, samples, self.memory_action_cost)
        with self.clock("dynamics"):
            dynamics = self.dynamics_models.fit(samples)
        with self.clock("trajopt"):
            if self.previous is not None:
                self._adapt_step_size(cost, dynamics)
            new, reports, self.eta = kl_step(self.config, cost, dynamics, self.controllers, self.step_mult, self.eta)
        self.previous = LocalModel(cost, dynamics, self.controllers)
        self.controllers = new
        return {"sample_cost": sample_costs.mean(axis=1), "trajopt": reports, "step_mult": self.step_mult.copy()}

    def _adapt_step_size(self, cost: QuadraticTerm, dynamics: LinearGaussianDynamics) -> None:
        self.step_mult = laplace_step_multiplier(self.config, self.step_mult, self.previous, cost, dynamics,
                                                 self.controllers)
