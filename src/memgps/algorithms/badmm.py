r"""BADMM guided policy search with memory states (the paper's Algorithm 1).

Per iteration, on the memory-augmented system (teachers see ``[x; h]`` and act
``[u; a]``; the policy sees ``[o; h]``):

1. expand the cost and fit the physical dynamics (memory block inserted);
2. linearize the policy around the samples; adapt each condition's KL step;
3. ``L`` inner iterations of
   a. train the policy on the teachers' action distributions along the
      samples (targets shifted by the multipliers),
   b. relinearize the policy,
   c. dual step: ``lambda_t -= alpha nu_t P_t mean_n(mu_p - mu_pi)``, and on the
      last inner iteration adapt ``nu_t`` from the policy KL,
   d. teacher step: minimize ``E_p[l - u^T lambda_t + nu_t KL(p || pi)]``
      subject to ``KL(p || p_sampled) <= epsilon``;

skipping a. and c. on the very first inner iteration (the policy is
untrained). The objective pair (teacher and policy side) is

.. math::
    \min_p E_p[\ell - u^\top\lambda_t] + \nu_t \mathrm{KL}(p\|\pi), \qquad
    \min_\theta \nu_t \mathrm{KL}(\pi\|p) + \lambda_t^\top\mu_\pi,

whose policy side is a weighted Gaussian regression onto
``mu_p - Sigma_p lambda_t / nu_t`` (``target_mean_correction="exact"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memgps.algorithms.config import BADMMConfig, DynamicsConfig, SamplingConfig, TrajOptConfig
from memgps.algorithms.local_models import (
    DynamicsModels,
    evaluate_costs,
    initial_teachers,
    kl_step,
    laplace_step_multiplier,
    teacher_samples,
    trajopt_record,
)
from memgps.algorithms.policy_linearization import PolicyLinearization
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import PolicyTerm, QuadraticTerm, TrajOptReport, kl_penalty_term
from memgps.core.memory import MemoryLayout
from memgps.core.state import optional, record_from_state, record_state, value_from_state, value_state
from memgps.policies import make_policy
from memgps.sampling import SampleBatch
from memgps.tasks.base import Task
from memgps.timing import Stopwatch


@dataclass(frozen=True)
class _Previous:
    cost: QuadraticTerm
    dynamics: LinearGaussianDynamics
    controllers: LinearGaussianController
    policy: LinearGaussianController


class BADMMAlgorithm:
    """See the module docstring.

    Args:
        task: the task.
        policy: the network to train: any :class:`~memgps.policies.base.GaussianPolicy`
            (the MLP, or a sequence policy such as the LSTM). BADMM calls
            ``mean`` on ``(M, N, T, dO)`` arrays (time on the second-to-last
            axis), reads ``variance`` and calls ``fit`` on per-trajectory
            arrays ``(M N, T, ...)``; it never asks which kind it has.
        initial_controllers: ``(M, ...)`` teachers on the augmented system.
        memory_action_cost: weight of ``0.5 |a|^2`` on memory writes.
        config, trajopt, dynamics: settings.
        iterations: length of the run (for the ``ent_reg`` schedule).
        seed: seeds the GMM priors.
        layout, sampling: the task's memory layout and how teachers are
            sampled (for :meth:`sample`).
    """

    def __init__(
        self,
        task: Task,
        policy,
        initial_controllers: LinearGaussianController,
        *,
        memory_action_cost: float,
        config: BADMMConfig,
        trajopt: TrajOptConfig,
        dynamics: DynamicsConfig,
        iterations: int,
        seed: int,
        layout: MemoryLayout | None = None,
        sampling: SamplingConfig = SamplingConfig(),
    ):
        M, T, dU, _ = initial_controllers.K.shape
        self.task = task
        self.layout = layout
        self.sampling = sampling
        self.policy = policy
        self.config = config
        self.trajopt = trajopt
        self.iterations = iterations
        self.memory_action_cost = memory_action_cost
        self.controllers = initial_controllers
        self.seed = seed
        self.dynamics_models = DynamicsModels(M, dynamics, seed)
        self.linearizations = [self._new_linearization(m) for m in range(M)]
        self.lam = np.zeros((M, T, dU))
        self.nu = np.full((M, T), config.init_policy_weight)
        self.eta = np.full(M, trajopt.initial_eta)
        self.step_mult = np.full(M, trajopt.initial_step_mult)
        self.iteration_count = 0
        self.previous: _Previous | None = None
        self.fresh: list[int] = []  # conditions replaced since the last iteration (no step rule for them)
        # The policy the run delivers: an average of the trained network over iterations.
        self.delivered_policy = policy.clone() if config.policy_averaging > 0 else policy
        self._average_mass = 0.0
        self.clock = Stopwatch()

    SETTINGS = "badmm"
    """The table of the run config that holds this algorithm's settings."""

    @classmethod
    def build(cls, config, task: Task, layout: MemoryLayout, policy_kind: str) -> BADMMAlgorithm:
        """The algorithm of the run ``config``, training a fresh network of
        ``policy_kind`` (see :mod:`memgps.algorithms.registry`)."""
        policy = make_policy(policy_kind, layout, config.policy, config.seed, config.torch_threads)
        return cls(task, policy, initial_teachers(task, layout, config.memory),
                   memory_action_cost=config.memory.action_cost, config=getattr(config, cls.SETTINGS),
                   trajopt=config.trajopt,
                   dynamics=config.dynamics, iterations=config.iterations, seed=config.seed, layout=layout,
                   sampling=config.sampling)

    def sample(self, rng) -> SampleBatch:
        """This iteration's samples of the teachers."""
        return teacher_samples(self.task, self.controllers, self.layout, self.sampling, rng)

    def iteration_record(self, info: dict) -> dict:
        """The iteration's fields in results.json: sample costs, the KL steps,
        and BADMM's multipliers, policy weights and policy loss."""
        record = {"sample_cost": np.asarray(info["sample_cost"]).tolist(), **trajopt_record(info)}
        for key in ("policy_kl", "nu_mean", "nu_max", "lambda_norm", "eta", "policy_loss", "policy_loss_start", "ent_reg"):
            if info.get(key) is not None:
                record[key] = np.asarray(info[key]).tolist()
        return record

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything the next iteration needs, as a state tree (see
        :mod:`memgps.core.state`), the policy's included."""
        return {
            "controllers": value_state(self.controllers),
            "dynamics_models": self.dynamics_models.state_dict(),
            "linearizations": [lin.state_dict() for lin in self.linearizations],
            "lam": self.lam.copy(),
            "nu": self.nu.copy(),
            "eta": self.eta.copy(),
            "step_mult": self.step_mult.copy(),
            "iteration_count": self.iteration_count,
            "previous": optional(self.previous, record_state),
            "policy": self.policy.state_dict(),
            "delivered_policy": None if self.delivered_policy is self.policy else self.delivered_policy.get_parameters(),
            "average_mass": self._average_mass,
            "fresh": list(self.fresh),
        }

    def load_state_dict(self, state: dict) -> None:
        self.controllers = value_from_state(LinearGaussianController, state["controllers"])
        self.dynamics_models.load_state_dict(state["dynamics_models"])
        for lin, saved in zip(self.linearizations, state["linearizations"], strict=True):
            lin.load_state_dict(saved)
        self.lam = np.array(state["lam"], dtype=float)
        self.nu = np.array(state["nu"], dtype=float)
        self.eta = np.array(state["eta"], dtype=float)
        self.step_mult = np.array(state["step_mult"], dtype=float)
        self.iteration_count = int(state["iteration_count"])
        self.previous = optional(state["previous"], lambda s: record_from_state(_Previous, s))
        self.policy.load_state_dict(state["policy"])
        if self.delivered_policy is not self.policy:
            self.delivered_policy.copy_from(self.policy)
            self.delivered_policy.set_parameters(state["delivered_policy"])
        self._average_mass = float(state["average_mass"])
        self.fresh = [int(m) for m in state.get("fresh", [])]

    # ---------------------------------------------------------- main loop
    def iteration(self, samples: SampleBatch) -> dict:
        clock = self.clock
        ent_reg = self.ent_reg()
        with clock("costs"):
            cost, sample_costs = evaluate_costs(self.task, samples, self.memory_action_cost)
        with clock("dynamics"):
            dynamics = self.dynamics_models.fit(samples)
        with clock("policy_linearization"):
            for m, lin in enumerate(self.linearizations):
                lin.add_samples(samples.states[m], samples.observations[m])
            policy_lin = self.linearize_policy(samples)
        with clock("trajopt"):
            if self.previous is not None:
                self.adapt_step_size(cost, dynamics, policy_lin)
                self.step_mult[self.fresh] = self.trajopt.initial_step_mult  # no previous step to judge by
        self.fresh = []

        sampled = self.controllers
        sampled_term = kl_penalty_term(sampled)  # the KL constraint's reference, for all inner steps
        teachers = sampled
        train_reports, policy_kl = [], None
        for inner in range(self.config.inner_iterations):
            if not (self.iteration_count == 0 and inner == 0):
                with clock("policy_training"):
                    train_reports.append(self.train_policy(samples, teachers, ent_reg))
                with clock("policy_linearization"):
                    policy_lin = self.linearize_policy(samples)
                    last = inner == self.config.inner_iterations - 1
                    policy_kl = self.dual_step(samples, teachers, update_nu=last)
            with clock("trajopt"):
                # The cost's quadratic part, the dynamics and the sampled
                # controllers are the same in every inner step: checked once.
                teachers, reports = self.optimize_teachers(
                    cost, dynamics, sampled, policy_lin, sampled_term, check_problem=inner == 0
                )

        self.update_delivered_policy()
        self.previous = _Previous(cost, dynamics, sampled, policy_lin)
        self.controllers = teachers
        self.iteration_count += 1
        return {
            "sample_cost": sample_costs.mean(axis=1),
            "trajopt": reports,
            "step_mult": self.step_mult.copy(),
            "policy_kl": None if policy_kl is None else policy_kl.sum(axis=1),
            "nu_mean": self.nu.mean(axis=1),
            "nu_max": self.nu.max(axis=1),
            "lambda_norm": np.sqrt(np.mean(np.sum(self.lam**2, axis=-1), axis=-1)),
            "eta": self.eta.copy(),
            "policy_loss": None if not train_reports else train_reports[-1].loss_end,
            "policy_loss_start": None if not train_reports else train_reports[-1].loss_start,
            "ent_reg": ent_reg,
        }

    def _new_linearization(self, m: int) -> PolicyLinearization:
        return PolicyLinearization(self.config.policy_prior, self.seed + 1000 + m)

    def replace_conditions(self, task: Task, slots: list[int], rng: np.random.Generator, sample_count: int) -> None:
        """Conditions ``slots`` of ``task`` are new: their multipliers, policy
        weights, dual warm start and step size start afresh, and their
        teachers are the current policy's linearization at them (from
        ``sample_count`` samples of the noisy policy), so that a new condition
        starts where the policy is, its memory code included. Their dynamics priors and
        policy linearizations start empty: the old condition's trajectories
        are no prior for the new one.

        (Teachers that replay the policy's mean actions open loop, with the
        first teachers' exploration noise, generalized worse: docs/generalization.md.)"""
        from memgps.sampling import sample_policy

        self.task = task
        s = self.sampling
        samples = sample_policy(task, self.policy, self.layout, sample_count, rng, conditions=slots,
                                smooth_noise_sigma=s.smooth_noise_sigma, renormalize_noise=s.renormalize_noise)
        means = self.policy.mean(samples.observations)
        K, k, covar = self.controllers.K.copy(), self.controllers.k.copy(), self.controllers.covar.copy()
        for j, m in enumerate(slots):
            lin = self.linearizations[m] = self._new_linearization(m)
            lin.add_samples(samples.states[j], samples.observations[j])
            teacher = lin.fit(samples.states[j], self.policy.mean, self.policy.variance, means[j])
            K[m], k[m], covar[m] = teacher.K, teacher.k, teacher.covar
            self.dynamics_models.restart(m)
            self.lam[m] = 0.0
            self.nu[m] = self.config.init_policy_weight
            self.eta[m] = self.trajopt.initial_eta
        self.controllers = LinearGaussianController.from_covariance(K, k, covar)
        self.fresh = sorted(set(self.fresh) | set(slots))

    # ------------------------------------------------------------- steps
    def update_delivered_policy(self) -> None:
        """Fold this iteration's network into the delivered policy, a
        bias-corrected exponential moving average of the weights with decay
        ``beta = policy_averaging``: ``avg_k = sum_j beta^(k-j) theta_j / sum_j beta^(k-j)``.

        Each iteration's network is fitted to 5 fresh samples per condition,
        so it carries their noise; averaging a few iterations cancels much of
        it (Polyak-Ruppert averaging of a stochastic approximation). The
        teachers keep tracking the trained network itself.
        """
        beta = self.config.policy_averaging
        if beta <= 0:
            return
        mass = beta * self._average_mass + 1.0
        keep = beta * self._average_mass / mass
        averaged = [
            keep * a + (1.0 - keep) * p
            for a, p in zip(self.delivered_policy.get_parameters(), self.policy.get_parameters())
        ]
        self.delivered_policy.copy_from(self.policy)
        self.delivered_policy.set_parameters(averaged)
        self._average_mass = mass

    def ent_reg(self) -> float:
        """The policy's variance penalty for this iteration (log-linear schedule)."""
        sched = np.asarray(self.config.ent_reg_schedule, dtype=float)
        if sched.size == 1:
            return float(sched[0])
        tau = min((self.iteration_count + 1) / max(self.iterations - 1, 1), 1.0)
        grid = np.linspace(0.0, 1.0, sched.size)
        if np.all(sched > 0):
            return float(np.exp(np.interp(tau, grid, np.log(sched))))
        return float(np.interp(tau, grid, sched))

    def linearize_policy(self, samples: SampleBatch) -> LinearGaussianController:
        """Fit each condition's linearized policy ``(M, ...)`` at the current samples."""
        means = self.policy.mean(samples.observations)  # (M, N, T, dU)
        return LinearGaussianController.stack(
            [
                lin.fit(samples.states[m], self.policy.mean, self.policy.variance, means[m])
                for m, lin in enumerate(self.linearizations)
            ]
        )

    def adapt_step_size(
        self, cost: QuadraticTerm, dynamics: LinearGaussianDynamics, policy_lin: LinearGaussianController
    ) -> None:
        """The step rule (:func:`~memgps.algorithms.local_models.laplace_step_multiplier`)
        on the cost plus ``sum_t nu_t KL(p || pi)``, or on the cost alone if
        ``badmm.step_measure`` is ``"cost"`` (trajectory optimization's rule)."""
        prev = self.previous
        with_kl = self.config.step_measure == "cost_and_policy_kl"
        self.step_mult = laplace_step_multiplier(self.trajopt, self.step_mult, prev, cost, dynamics, self.controllers,
                                                 policies=(prev.policy, policy_lin) if with_kl else None, nu=self.nu)

    def policy_targets(
        self, samples: SampleBatch, teachers: LinearGaussianController
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Training targets for the policy, per sample trajectory: ``obs (M, N, T, dO)``,
        ``mean (M, N, T, dU)``, ``precision (M, N, T, dU, dU)``, ``weight (M, N, T)``."""
        M, N, T, _ = samples.states.shape
        mu_p = teachers.mean_actions(samples.states)
        if self.config.target_mean_correction == "exact":
            shift = np.einsum("mtuv,mtv->mtu", teachers.covar, self.lam) / self.nu[..., None]
        else:
            shift = np.einsum("mtuv,mtv->mtu", teachers.covar, self.lam) * self.nu[..., None]
        target = mu_p - shift[:, None]
        dU = target.shape[-1]
        precision = np.broadcast_to(teachers.precision[:, None], (M, N, T, dU, dU))
        nu = self.nu if self.config.policy_row_weights == "nu" else np.ones_like(self.nu)
        weight = np.broadcast_to(nu[:, None], (M, N, T))
        return samples.observations, target, precision, weight

    def train_policy(self, samples: SampleBatch, teachers: LinearGaussianController, ent_reg: float):
        return self.policy.fit(*trajectories(self.policy_targets(samples, teachers)), ent_reg=ent_reg,
                               learning_rate=self.policy_learning_rate())

    def policy_learning_rate(self) -> float:
        """The policy's Adam step size in this iteration (``policy.learning_rate_decay``)."""
        return self.policy.config.learning_rate_at(self.iteration_count / max(self.iterations - 1, 1))

    def dual_step(self, samples: SampleBatch, teachers: LinearGaussianController, update_nu: bool) -> np.ndarray:
        """Update ``lambda`` (and ``nu`` if asked); returns the policy KL ``(M, T)``."""
        mu_p = teachers.mean_actions(samples.states)
        mu_pi = self.policy.mean(samples.observations)
        diff = (mu_p - mu_pi).mean(axis=1)  # (M, T, dU)
        self.lam -= self.config.policy_dual_rate * self.nu[..., None] * np.einsum(
            "mtuv,mtv->mtu", teachers.precision, diff
        )
        kl = policy_kl(mu_p, teachers, mu_pi, self.policy.variance)
        if update_nu:
            self.nu = self._updated_nu(kl)
        return kl

    def _updated_nu(self, kl: np.ndarray) -> np.ndarray:
        """``nu`` after the policy KL ``(M, T)``; floored at ``1e-12`` (targets
        divide by it). With ``"exp_step"`` a KL constant over time (zero
        spread) doubles every ``nu_t``."""
        c = self.config
        if c.policy_weight_update == "dual_gradient":
            nu = np.maximum(self.nu + c.policy_weight_step * kl, 0.0)
        else:
            mean = kl.mean(axis=1, keepdims=True)
            std = kl.std(axis=1, keepdims=True)
            nu = self.nu.copy()
            nu[kl < mean - c.exp_step_lower * std] *= c.exp_step_decrease
            nu[kl >= mean + c.exp_step_upper * std] *= c.exp_step_increase
        return np.clip(nu, 1e-12, c.max_policy_weight)

    def optimize_teachers(
        self,
        cost: QuadraticTerm,
        dynamics: LinearGaussianDynamics,
        sampled: LinearGaussianController,
        policy_lin: LinearGaussianController,
        sampled_term: QuadraticTerm | None = None,
        check_problem: bool = True,
    ) -> tuple[LinearGaussianController, list[TrajOptReport]]:
        """The constrained teacher step from the sampled controllers
        (``sampled_term``: their ``kl_penalty_term``, if already computed;
        ``check_problem``: see :func:`~memgps.core.lqr.solve_kl_constrained`)."""
        dXa = sampled.dX
        c = cost.c.copy()
        c[..., dXa:] -= self.lam  # the multiplier term -u^T lambda_t
        new, reports, self.eta = kl_step(
            self.trajopt,
            QuadraticTerm(cost.C, c, cost.cc),
            dynamics,
            sampled,
            self.step_mult,
            self.eta,
            policy_term=PolicyTerm(policy_lin, self.nu),
            reference_term=sampled_term,
            check_problem=check_problem,
        )
        return new, reports


def trajectories(targets: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Targets ``(M, N, T, ...)`` as ``(M N, T, ...)``: one row per sample trajectory."""
    return tuple(np.reshape(a, (-1,) + np.shape(a)[2:]) for a in targets)


def policy_kl(
    mu_p: np.ndarray, teachers: LinearGaussianController, mu_pi: np.ndarray, policy_var: np.ndarray
) -> np.ndarray:
    r"""Sample-averaged ``KL(N(mu_p, Sigma_t) || N(mu_pi, diag(var)))`` per step.

    Args:
        mu_p: ``(M, N, T, dU)`` teacher means at the samples.
        teachers: ``(M, ...)`` (their covariances ``Sigma_t``).
        mu_pi: ``(M, N, T, dU)`` policy means.
        policy_var: ``(dU,)``.

    Returns:
        ``(M, T)``.
    """
    dU = mu_p.shape[-1]
    inv_var = 1.0 / policy_var
    d = mu_pi - mu_p
    quad = 0.5 * np.sum(d * d * inv_var, axis=-1).mean(axis=1)
    tr = 0.5 * np.einsum("mtii,i->mt", teachers.covar, inv_var)
    logdet_p = 2.0 * np.sum(np.log(np.diagonal(teachers.chol, axis1=-2, axis2=-1)), axis=-1)
    return tr - 0.5 * dU - 0.5 * logdet_p + 0.5 * np.sum(np.log(policy_var)) + quad
