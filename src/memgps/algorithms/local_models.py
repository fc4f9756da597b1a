"""Per-condition local models shared by the algorithms: the cost expansion, the
fitted (memory-augmented) dynamics, and the step-size rule.

Shapes: ``M`` conditions, ``N`` samples, ``T`` steps, augmented
``D = dX + dH + dU + dH``. Everything returned is stacked over conditions.
"""

from __future__ import annotations

import numpy as np

from memgps.algorithms.config import DynamicsConfig, MemoryConfig, TrajOptConfig
from memgps.core.costs import quadratize
from memgps.core.dynamics import DynamicsPriorGMM, GMMPrior, LinearGaussianDynamics, fit_dynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import (
    QuadraticTerm,
    TrajOptReport,
    adapt_step_multiplier,
    controller_kl,
    expected_cost,
    forward_pass,
    solve_kl_constrained,
)
from memgps.core.memory import (
    MEMORY_NOISE, MemoryLayout, augment_cost, augment_dynamics, condition_codes, observation_codes, pad_controller,
)
from memgps.sampling import SampleBatch, sample_teachers
from memgps.tasks.base import Task


def evaluate_costs(task: Task, samples: SampleBatch, memory_action_cost: float) -> tuple[QuadraticTerm, np.ndarray]:
    """Quadratic cost models of every condition on the augmented system.

    Returns:
        ``QuadraticTerm`` with ``C (M, T, D, D)``, ``c (M, T, D)``, ``cc (M, T)``,
        and the samples' total physical costs ``(M, N)``.
    """
    Cs, cs, ccs, totals = [], [], [], []
    for m in range(samples.num_conditions):
        X, U, extras = samples.condition(m)
        q = quadratize(task.cost(m).evaluate(X, U, extras), X, U)
        q = augment_cost(q, samples.layout, memory_action_cost)
        Cs.append(q.C)
        cs.append(q.cv)
        ccs.append(q.cc)
        totals.append(q.sample_costs.sum(axis=1))
    return QuadraticTerm(np.stack(Cs), np.stack(cs), np.stack(ccs)), np.stack(totals)


class DynamicsModels:
    """One GMM-prior dynamics model per condition, fitted on the physical
    system; the known memory dynamics are then inserted.

    Args:
        num_conditions: ``M``.
        config: fitting settings.
        seed: seeds the GMM initializations (condition ``m`` uses ``seed + m``).
    """

    def __init__(self, num_conditions: int, config: DynamicsConfig, seed: int):
        self.config = config
        self.seed = seed
        self.priors = [self._new_prior(m) for m in range(num_conditions)]

    def _new_prior(self, m: int) -> DynamicsPriorGMM:
        cfg = self.config
        return DynamicsPriorGMM(
            max_trajectories=cfg.max_trajectories,
            gmm=GMMPrior(
                min_samples_per_cluster=cfg.min_samples_per_cluster,
                max_clusters=cfg.max_clusters,
                strength=cfg.prior_strength,
                seed=self.seed + m,
                max_em_iterations=cfg.max_em_iterations,
                em_tol=cfg.em_tol,
            ),
        )

    def restart(self, m: int) -> None:
        """Condition ``m`` is a new one: its prior forgets the old condition's trajectories."""
        self.priors[m] = self._new_prior(m)

    def state_dict(self) -> dict:
        """Each condition's trajectory buffer and mixture (warm start and generator)."""
        return {"priors": [prior.state_dict() for prior in self.priors]}

    def load_state_dict(self, state: dict) -> None:
        for prior, saved in zip(self.priors, state["priors"], strict=True):
            prior.load_state_dict(saved)

    def fit(self, samples: SampleBatch) -> LinearGaussianDynamics:
        """Update the priors with ``samples`` and fit every condition's dynamics."""
        cfg = self.config
        models = []
        for m, prior in enumerate(self.priors):
            X, U, _ = samples.condition(m)
            if cfg.use_prior:
                prior.update(X, U)
                niw = prior.prior(X, U)
            else:
                niw = None
            models.append(
                fit_dynamics(X, U, niw, regularization=cfg.regularization, initial_state_var=cfg.initial_state_var)
            )
        return augment_dynamics(LinearGaussianDynamics.stack(models), samples.layout)


def kl_targets(config: TrajOptConfig, step_mult: np.ndarray, horizon: int) -> np.ndarray:
    """``epsilon_m = kl_step * step_mult_m * T``."""
    return config.kl_step * step_mult * horizon


def laplace_cost(
    cost: QuadraticTerm,
    dynamics: LinearGaussianDynamics,
    controllers: LinearGaussianController,
    policy: LinearGaussianController | None = None,
    nu: np.ndarray | None = None,
) -> np.ndarray:
    """Expected total cost ``(M,)`` of ``controllers`` under a local model, plus
    ``sum_t nu_t KL(p || policy)`` when a policy linearization is given."""
    marginals = forward_pass(controllers, dynamics)
    total = expected_cost(cost, marginals).sum(axis=-1)
    if policy is not None:
        total = total + np.sum(nu * controller_kl(controllers, policy, marginals), axis=-1)
    return total


def laplace_step_multiplier(
    config: TrajOptConfig,
    step_mult: np.ndarray,
    last,
    cost: QuadraticTerm,
    dynamics: LinearGaussianDynamics,
    controllers: LinearGaussianController,
    policies: tuple[LinearGaussianController, LinearGaussianController] | None = None,
    nu: np.ndarray | None = None,
) -> np.ndarray:
    """The step multipliers ``(M,)`` after one iteration, the rule of
    trajectory optimization and of BADMM: the gain the last step predicted,
    ``L_last(last.controllers) - L_last(controllers)``, against the gain that
    followed, ``L_last(last.controllers) - L_now(controllers)``
    (:func:`~memgps.core.lqr.adapt_step_multiplier`), on Laplace estimates.

    Args:
        last: the last iteration's model: its ``cost``, ``dynamics`` and the
            ``controllers`` it sampled.
        cost, dynamics: this iteration's model.
        controllers: the controllers the last step produced (sampled now).
        policies: ``(the last iteration's policy linearization, this
            one's)``: each estimate then adds ``sum_t nu_t KL(p || pi)``
            (BADMM's reference rule); None: the cost alone.
        nu: ``(M, T)``, with ``policies``.
    """
    last_policy, policy = (None, None) if policies is None else policies
    previous = laplace_cost(last.cost, last.dynamics, last.controllers, last_policy, nu)
    predicted = laplace_cost(last.cost, last.dynamics, controllers, last_policy, nu)
    actual = laplace_cost(cost, dynamics, controllers, policy, nu)
    return adapt_step_multiplier(previous, predicted, actual, step_mult,
                                 min_multiplier=config.min_step_mult, max_multiplier=config.max_step_mult)


def kl_step(
    config: TrajOptConfig,
    cost: QuadraticTerm,
    dynamics: LinearGaussianDynamics,
    reference: LinearGaussianController,
    step_mult: np.ndarray,
    eta: np.ndarray,
    **terms,
) -> tuple[LinearGaussianController, list[TrajOptReport], np.ndarray]:
    """The KL-constrained LQR step of every condition from ``reference``, with
    ``epsilon = kl_step * step_mult * T`` and the search warm-started at ``eta``.

    ``terms`` are the optional ``policy_term`` / ``reference_term`` of
    :func:`~memgps.core.lqr.solve_kl_constrained`. Returns the new controllers,
    the reports, and the multipliers to warm-start the next step from.
    """
    new, reports = solve_kl_constrained(
        cost,
        dynamics,
        reference,
        kl_targets(config, step_mult, reference.T),
        eta,
        eta_min=config.eta_min,
        eta_max=config.eta_max,
        tol=config.eta_tol,
        max_iterations=config.max_eta_iterations,
        **terms,
    )
    return new, reports, np.array([r.eta for r in reports])


def layout_for(task: Task, memory_dim: int, memory_noise: float = MEMORY_NOISE) -> MemoryLayout:
    return MemoryLayout(task.state_dim, task.obs_dim, task.action_dim, memory_dim, memory_noise)


def initial_teachers(task: Task, layout: MemoryLayout, memory: MemoryConfig) -> LinearGaussianController:
    """Each condition's initial physical teacher (``task.initial_controller``),
    padded to the augmented system with memory writes of variance
    ``memory.initial_action_var``; ``(M, ...)``. With ``memory.initial_codes
    > 0`` each condition's teacher writes its own code at step 0, where the
    cue is seen: :func:`~memgps.core.memory.condition_codes` or, with
    ``memory.code_basis = "first_observation"``,
    :func:`~memgps.core.memory.observation_codes` of the conditions' step-0
    observations."""
    teachers = LinearGaussianController.stack(
        [pad_controller(task.initial_controller(m), layout, memory.initial_action_var)
         for m in range(task.num_conditions)]
    )
    if layout.memory_dim == 0 or memory.initial_codes == 0.0:
        return teachers
    if memory.code_basis == "first_observation":
        codes = observation_codes(first_observations(task), layout.memory_dim, memory.initial_codes)
    else:
        codes = condition_codes(task.num_conditions, layout.memory_dim, memory.initial_codes)
    k = teachers.k.copy()
    k[:, 0, layout.action_dim:] += codes
    return LinearGaussianController(teachers.K, k, teachers.covar, teachers.chol, teachers.precision)


def first_observations(task: Task) -> np.ndarray:
    """Every condition's observation at step 0 ``(M, dO)`` (physical, without memory)."""
    system = task.make_system(task.num_conditions)
    system.reset(np.arange(task.num_conditions))
    return np.asarray(system.observation(0), dtype=float)


def teacher_samples(task: Task, controllers: LinearGaussianController, layout: MemoryLayout, sampling,
                    rng: np.random.Generator) -> SampleBatch:
    """One iteration's samples of the teachers (``sampling`` a
    :class:`~memgps.algorithms.config.SamplingConfig`)."""
    return sample_teachers(task, controllers, layout, sampling.samples_per_condition, rng,
                           smooth_noise_sigma=sampling.smooth_noise_sigma, renormalize_noise=sampling.renormalize_noise)


def trajopt_record(info: dict) -> dict:
    """The KL-step fields of an iteration's record (results.json): the step
    multipliers and a plain-data digest of the eta searches."""
    reports = info["trajopt"]
    return {
        "step_mult": np.asarray(info["step_mult"]).tolist(),
        "trajopt": {
            "status": [r.status.value for r in reports],
            "eta": [r.eta for r in reports],
            "kl": [r.kl for r in reports],
            "kl_target": [r.kl_target for r in reports],
            "backward_passes": [r.backward_passes for r in reports],
        },
    }
