r"""Mirror descent guided policy search (MDGPS; Montgomery and Levine 2016)
with memory states.

Each condition's teacher ``p`` (a linear-Gaussian controller on the augmented
system: it sees ``[x; h]`` and acts ``[u; a]``) takes a KL step from the
policy's *linearization* ``pibar`` around the samples, and the policy is then
fitted to the new teachers (the policy sees ``[o; h]``). One iteration:

1. expand the cost and fit the physical dynamics (memory block inserted,
   memory writes cost ``0.5 w |a|^2``);
2. at the first iteration only, train the policy on the initial teachers;
3. linearize the policy around the samples (GMM prior over them);
4. from the second iteration on, adapt the step size (below);
5. **C-step**, per condition:

   .. math::
       \min_p E_p[\ell(\tau)] \quad\text{s.t.}\quad
       \mathrm{KL}(p(\tau)\,\|\,\bar\pi(\tau)) \le \epsilon = \text{kl\_step}\cdot\text{step\_mult}\cdot T,

   the dual search on ``eta`` of :func:`~memgps.core.lqr.solve_kl_constrained`
   with ``pibar`` as the reference (costs ``(C + eta C_KL) / eta``);
6. **S-step**: train the policy on the new teachers' action distributions
   at the samples, ``min_theta sum_{n,t} (mu_p - mu_pi)^T P_t (mu_p - mu_pi)``
   (``mu_p = K_t x + k_t``, ``P_t`` the teacher's precision, every sample
   weighted alike), and set its variance in closed form.

**Step rule.** With ``L(c | model)`` the Laplace estimate of controller
``c``'s expected cost under a local model: the previous C-step predicted the
gain ``L(pibar_prev | prev) - L(p_prev | prev)`` and delivered
``L(pibar_prev | prev) - L(pibar | cur)`` (``"laplace"``, the reference's),
or, with ``"mc"``, ``J_prev - L(p_prev | prev)`` and ``J_prev - J`` with
``J`` the samples' mean cost; both average over the conditions and move one
multiplier for all of them. ``"teacher_cost"`` judges each condition's
teacher by its own step, as trajectory optimization does: predicted
``L(pibar_prev | prev) - L(p_prev | prev)``, delivered
``L(pibar_prev | prev) - L(p_prev | cur)`` (the teacher under the model
fitted to its own samples), one multiplier per condition. The multiplier
becomes ``clip(r, 0.1, 5) step_mult`` with ``r = predicted / (2 (predicted -
actual))``, clipped to ``[min_step_mult, max_step_mult]``
(:func:`~memgps.core.lqr.adapt_step_multiplier`); ``max_step_mult`` is the
smaller of ``trajopt.max_step_mult`` and ``mdgps.max_step_mult``.

Reused from :class:`~memgps.algorithms.badmm.BADMMAlgorithm` (this class is
its subclass): the sampling, the cost and dynamics models, the policy
linearization, the policy training, the delivered-policy average, the
checkpoint state and fresh conditions. BADMM's multipliers stay at
``lambda = 0`` and ``nu = 1``, unused; there is no inner loop.

Shapes: ``M`` conditions, ``N`` samples, ``T`` steps; augmented state
``dX + dH`` and action ``dU + dH``.
"""

from __future__ import annotations

import numpy as np

from memgps.algorithms.badmm import BADMMAlgorithm, _Previous, policy_kl
from memgps.algorithms.config import BADMMConfig, DynamicsConfig, MDGPSConfig, SamplingConfig, TrajOptConfig
from memgps.algorithms.local_models import evaluate_costs, kl_step, laplace_cost, trajopt_record
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import QuadraticTerm, TrajOptReport, adapt_step_multiplier
from memgps.core.memory import MemoryLayout
from memgps.core.state import optional
from memgps.sampling import SampleBatch
from memgps.tasks.base import Task


class MDGPSAlgorithm(BADMMAlgorithm):
    """See the module docstring.

    Args:
        task: the task.
        policy: the network to train (any
            :class:`~memgps.policies.base.GaussianPolicy`, as for BADMM).
        initial_controllers: ``(M, ...)`` teachers on the augmented system.
        memory_action_cost: weight of ``0.5 |a|^2`` on memory writes.
        config: MDGPS's settings.
        trajopt, dynamics: settings.
        iterations: length of the run (for the ``ent_reg`` schedule).
        seed: seeds the GMM priors.
        layout, sampling: the task's memory layout and how teachers are sampled.
    """

    def __init__(
        self,
        task: Task,
        policy,
        initial_controllers: LinearGaussianController,
        *,
        memory_action_cost: float,
        config: MDGPSConfig,
        trajopt: TrajOptConfig,
        dynamics: DynamicsConfig,
        iterations: int,
        seed: int,
        layout: MemoryLayout | None = None,
        sampling: SamplingConfig = SamplingConfig(),
    ):
        # The settings of the BADMM steps MDGPS calls; the others are unused.
        shared = BADMMConfig(
            init_policy_weight=1.0,
            ent_reg_schedule=config.ent_reg_schedule,
            policy_averaging=config.policy_averaging,
            policy_row_weights="uniform",
            policy_prior=config.policy_prior,
        )
        super().__init__(task, policy, initial_controllers, memory_action_cost=memory_action_cost, config=shared,
                         trajopt=trajopt, dynamics=dynamics, iterations=iterations, seed=seed, layout=layout,
                         sampling=sampling)
        self.mdgps = config
        self.previous_sample_cost: np.ndarray | None = None  # (M,) the previous samples' mean cost ("mc")

    SETTINGS = "mdgps"  # BADMMAlgorithm.build passes the run's [mdgps] table as ``config``

    def iteration_record(self, info: dict) -> dict:
        """The iteration's fields in results.json: sample costs, the KL steps
        (their KL is to the policy's linearization), the step rule's
        improvements, and the policy's loss and KL to the new teachers."""
        record = {"sample_cost": np.asarray(info["sample_cost"]).tolist(), **trajopt_record(info)}
        for key in ("policy_kl", "eta", "policy_loss", "policy_loss_start", "ent_reg", "predicted_improvement",
                    "actual_improvement"):
            if info.get(key) is not None:
                record[key] = np.asarray(info[key]).tolist()
        return record

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """BADMM's state tree (the previous local model is the same record)
        and the previous samples' mean cost."""
        return {**super().state_dict(), "previous_sample_cost": optional(self.previous_sample_cost)}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.previous_sample_cost = optional(state["previous_sample_cost"])

    # ---------------------------------------------------------- main loop
    def iteration(self, samples: SampleBatch) -> dict:
        clock = self.clock
        ent_reg = self.ent_reg()
        with clock("costs"):
            cost, physical_costs = evaluate_costs(self.task, samples, self.memory_action_cost)
            sample_cost = total_sample_costs(physical_costs, samples, self.memory_action_cost).mean(axis=1)
        with clock("dynamics"):
            dynamics = self.dynamics_models.fit(samples)
        if self.iteration_count == 0:
            with clock("policy_training"):  # the policy starts as the initial teachers
                self.train_policy(samples, self.controllers, ent_reg)
        with clock("policy_linearization"):
            for m, lin in enumerate(self.linearizations):
                lin.add_samples(samples.states[m], samples.observations[m])
            policy_lin = self.linearize_policy(samples)
        gains = None
        with clock("trajopt"):
            if self.previous is not None:
                gains = self.adapt_step_size(cost, dynamics, policy_lin, sample_cost)
                self.step_mult[self.fresh] = self.trajopt.initial_step_mult  # no previous step to judge by
            teachers, reports = self.c_step(cost, dynamics, policy_lin)
        self.fresh = []
        with clock("policy_training"):
            report = self.train_policy(samples, teachers, ent_reg)
            kl = policy_kl(teachers.mean_actions(samples.states), teachers, self.policy.mean(samples.observations),
                           self.policy.variance)
        self.update_delivered_policy()
        self.previous = _Previous(cost, dynamics, self.controllers, policy_lin)
        self.previous_sample_cost = sample_cost
        self.controllers = teachers
        self.iteration_count += 1
        return {
            "sample_cost": physical_costs.mean(axis=1),
            "trajopt": reports,
            "step_mult": self.step_mult.copy(),
            "eta": self.eta.copy(),
            "policy_kl": kl.sum(axis=1),
            "policy_loss": report.loss_end,
            "policy_loss_start": report.loss_start,
            "ent_reg": ent_reg,
            "predicted_improvement": None if gains is None else gains[0],
            "actual_improvement": None if gains is None else gains[1],
        }

    # ------------------------------------------------------------- steps
    def c_step(
        self, cost: QuadraticTerm, dynamics: LinearGaussianDynamics, policy_lin: LinearGaussianController
    ) -> tuple[LinearGaussianController, list[TrajOptReport]]:
        """The new teachers ``(M, ...)``: the cost minimized subject to
        ``KL(p || policy_lin) <= epsilon`` (``eta`` warm-started and kept)."""
        new, reports, self.eta = kl_step(self.trajopt, cost, dynamics, policy_lin, self.step_mult, self.eta)
        return new, reports

    def policy_targets(
        self, samples: SampleBatch, teachers: LinearGaussianController
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The S-step's targets, per sample trajectory: ``obs (M, N, T, dO)``,
        the teachers' means ``(M, N, T, dU)`` and precisions ``(M, N, T, dU, dU)``
        at the samples, and a weight of 1 ``(M, N, T)``."""
        M, N, T, _ = samples.states.shape
        dU = teachers.dU
        precision = np.broadcast_to(teachers.precision[:, None], (M, N, T, dU, dU))
        return samples.observations, teachers.mean_actions(samples.states), precision, np.ones((M, N, T))

    def adapt_step_size(
        self,
        cost: QuadraticTerm,
        dynamics: LinearGaussianDynamics,
        policy_lin: LinearGaussianController,
        sample_cost: np.ndarray | None = None,
    ) -> tuple[float, float] | None:
        """The step rule of the module docstring, on the conditions that were
        not replaced since the last iteration (a fresh condition has no
        previous step to judge by); ``sample_cost (M,)`` is the current
        samples' mean cost (``step_rule = "mc"`` only). Updates ``step_mult``
        and returns the predicted and actual gains, averaged over the kept
        conditions (None if every condition is fresh)."""
        prev = self.previous
        kept = np.setdiff1d(np.arange(self.step_mult.shape[0]), self.fresh)
        if kept.size == 0:
            return None
        rule = self.mdgps.step_rule
        predicted = laplace_cost(prev.cost, prev.dynamics, self.controllers)  # the previous C-step's teachers
        if rule == "mc":
            if sample_cost is None:
                raise ValueError('mdgps.step_rule = "mc" needs the current samples\' mean cost (sample_cost)')
            start, actual = self.previous_sample_cost, np.asarray(sample_cost, dtype=float)
        else:  # both start from the previous policy linearization
            start = laplace_cost(prev.cost, prev.dynamics, prev.policy)
            judged = self.controllers if rule == "teacher_cost" else policy_lin
            actual = laplace_cost(cost, dynamics, judged)
        if rule != "teacher_cost":  # one multiplier for all conditions, from the gains averaged over them
            start, predicted, actual = (np.full(self.step_mult.shape, np.mean(a[kept]))
                                        for a in (start, predicted, actual))
        # Replaced conditions get a number too; the caller starts them afresh.
        self.step_mult = np.asarray(adapt_step_multiplier(start, predicted, actual, self.step_mult,
                                                          min_multiplier=self.trajopt.min_step_mult,
                                                          max_multiplier=step_ceiling(self.trajopt, self.mdgps)),
                                    dtype=float)
        return float(np.mean((start - predicted)[kept])), float(np.mean((start - actual)[kept]))


def step_ceiling(trajopt: TrajOptConfig, mdgps: MDGPSConfig) -> float:
    """The largest KL step multiplier of an MDGPS run: the smaller of
    ``trajopt.max_step_mult`` and ``mdgps.max_step_mult``."""
    return min(trajopt.max_step_mult, mdgps.max_step_mult)


def total_sample_costs(physical_costs: np.ndarray, samples: SampleBatch, memory_action_cost: float) -> np.ndarray:
    """Each sample's total cost ``(M, N)`` on the augmented system: the
    physical cost ``physical_costs (M, N)`` plus the memory writes'
    ``0.5 w sum_t |a_t|^2``, the cost the Laplace estimates model."""
    writes = samples.actions[..., samples.layout.a]
    return physical_costs + 0.5 * memory_action_cost * np.sum(writes**2, axis=(-2, -1))
