"""Settings of the algorithms, each documented where it is declared.

Defaults follow the reference GPS implementation unless a comment says why
they differ. All are frozen dataclasses; :mod:`memgps.experiments.config`
loads them from TOML and rejects unknown keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from memgps.settings import check_at_most, check_choice, check_finite, check_non_negative, check_positive, require


MAX_SMOOTH_NOISE_SIGMA = 1000.0
"""The widest noise smoothing, in time steps: the filter is 8 sigma + 1 steps
long, so wider than any horizon at 1000 (the noise is then one constant per
episode), and beyond that it only costs memory (1e10 asked for 600 GB)."""

MAX_PRIOR_STRENGTH = 1e6
"""The largest weight of a GMM prior, in pseudo-samples: a million times the
5-20 samples a condition is fitted to is already the prior alone; beyond
about 1e300 its sufficient statistics overflow."""

MAX_VARIANCE = 1e6
"""The largest variance a variance setting may have (state and memory
units squared): a standard deviation of 1000 is far beyond any task's scale,
and variances are squared and inverted in the Gaussian algebra, which
overflowed from about 1e100 (memory writes) and 1e300 (the initial state)."""


@dataclass(frozen=True)
class SamplingConfig:
    """How teachers are sampled.

    Attributes:
        samples_per_condition: ``N`` rollouts of each condition's teacher per iteration.
        smooth_noise_sigma: temporal smoothing of the exploration noise, in
            time steps (0: white noise); at most 1000, wider than any horizon
            (:data:`MAX_SMOOTH_NOISE_SIGMA`).
        renormalize_noise: rescale smoothed noise to unit variance.
    """

    samples_per_condition: int = 5
    smooth_noise_sigma: float = 2.0
    renormalize_noise: bool = True

    def __post_init__(self) -> None:
        check_finite(self)
        require(self, "samples_per_condition", self.samples_per_condition >= 2,
                ">= 2 (dynamics are fitted per condition)")
        check_non_negative(self, "smooth_noise_sigma")
        check_at_most(self, "smooth_noise_sigma", MAX_SMOOTH_NOISE_SIGMA,
                      "time steps; a wider filter makes the noise constant over any horizon")


@dataclass(frozen=True)
class DynamicsConfig:
    """Fitting the physical dynamics of each condition.

    Attributes:
        use_prior: fit with the GMM prior (``False``: plain regression).
        regularization: ridge on the ``[x; u]`` block before conditioning.
        max_trajectories: trajectories the prior's buffer keeps.
        min_samples_per_cluster: points per GMM cluster when choosing ``K``.
        max_clusters: upper bound on ``K``.
        prior_strength: weight of the prior in pseudo-samples; at most 1e6,
            already the prior alone (:data:`MAX_PRIOR_STRENGTH`).
        max_em_iterations: EM iterations per refit at most.
        em_tol: relative log-likelihood change that stops EM. On the peg
            task the fitted dynamics predict held-out transitions equally well
            at 1e-2 (2-3 EM iterations per refit) as at 1e-5 (20-50): one-step
            error 6.0-6.6e-4 either way, against 8.5e-2 without the prior.
        initial_state_var: floor on the initial-state variance; at most 1e6,
            so that the Gaussian algebra stays finite (:data:`MAX_VARIANCE`).
    """

    use_prior: bool = True
    regularization: float = 1e-6
    max_trajectories: int = 20
    min_samples_per_cluster: int = 40
    max_clusters: int = 20
    prior_strength: float = 1.0
    max_em_iterations: int = 100
    em_tol: float = 1e-2
    initial_state_var: float = 1e-6

    def __post_init__(self) -> None:
        check_finite(self)
        check_positive(self, "max_trajectories", "min_samples_per_cluster", "max_clusters", "prior_strength",
                  "max_em_iterations", "em_tol", "initial_state_var")
        check_non_negative(self, "regularization")
        check_at_most(self, "prior_strength", MAX_PRIOR_STRENGTH, "pseudo-samples")
        check_at_most(self, "initial_state_var", MAX_VARIANCE, "a variance")


MAX_KL_STEP = 1e6
"""The largest ``trajopt.kl_step`` and ``trajopt.max_step_mult``: a KL of a
million nats per step is no constraint at all (the step is the unconstrained
LQR optimum, eta at eta_min, from a few nats on), and the bounds keep the
budget ``kl_step * step_mult * T`` finite for any horizon (1e308 overflowed)."""


@dataclass(frozen=True)
class TrajOptConfig:
    """The KL-constrained LQR step and its step-size rule.

    Attributes:
        kl_step: KL budget per time step, in nats; ``epsilon = kl_step *
            step_mult * T``; at most 1e6, so that ``epsilon`` stays finite
            (a step of more than a few nats is already unconstrained; :data:`MAX_KL_STEP`).
        initial_step_mult: ``step_mult`` at the first iteration.
        min_step_mult: lower bound of ``step_mult``.
        max_step_mult: upper bound of ``step_mult``; at most 1e6, as ``kl_step``.
        initial_eta: warm start of the dual search at the first iteration.
        eta_tol: the search stops when ``|KL - epsilon| <= eta_tol * epsilon``.
        max_eta_iterations: eta values tried per condition at most.
        eta_min, eta_max: bracket of the dual search.
    """

    kl_step: float = 0.2
    initial_step_mult: float = 1.0
    min_step_mult: float = 0.01
    max_step_mult: float = 10.0
    initial_eta: float = 1.0
    eta_tol: float = 0.1
    max_eta_iterations: int = 50
    eta_min: float = 1e-8
    eta_max: float = 1e16

    def __post_init__(self) -> None:
        check_finite(self)
        check_positive(self, "kl_step", "initial_step_mult", "min_step_mult", "max_step_mult", "initial_eta",
                  "eta_tol", "max_eta_iterations", "eta_min", "eta_max")
        require(self, "eta_max", self.eta_min < self.eta_max, f"> eta_min ({self.eta_min})")
        check_at_most(self, "kl_step", MAX_KL_STEP, "nats per time step; the budget kl_step * step_mult * T must stay finite")
        check_at_most(self, "max_step_mult", MAX_KL_STEP, "the budget kl_step * step_mult * T must stay finite")
        require(self, "initial_step_mult", self.min_step_mult <= self.initial_step_mult <= self.max_step_mult,
                f"within [min_step_mult, max_step_mult] = [{self.min_step_mult}, {self.max_step_mult}]")


@dataclass(frozen=True)
class MemoryConfig:
    """Memory states (Zhang et al. 2016).

    Attributes:
        dim: ``dH``, the number of memory states (0: no memory; the feedforward baseline).
        action_cost: weight ``w`` of the cost ``0.5 w |a|^2`` on memory writes.
        initial_action_var: variance of the initial teachers' memory writes
            (the paper does not give it; memory has to be explored to be learned).
            The teachers' write noise stays near this level for the whole run
            (a small write cost barely shrinks it), so it also sets how noisy the
            memory the policy reads is: nav2d uses 0.01 and peg_sort 1e-3
            (docs/robustness.md). At most 1e6, so that the Gaussian algebra
            stays finite (:data:`MAX_VARIANCE`).
        noise_var: ``sigma^2`` of the memory dynamics ``h' = h + a + N(0, sigma^2 I)``
            (the paper: 1e-6), in the samples and in the teachers' model; at
            most 1e6, as ``initial_action_var``.
        initial_codes: 0, or the scale of a distinct memory code each
            condition's initial teacher writes at step 0, where the cue is
            seen (:func:`memgps.core.memory.condition_codes`: centred unit
            vectors, ``initial_codes * sqrt(2)`` apart), so that the
            conditions' memories start apart instead of at one point; the
            teachers are free to change them. 0 (none) is the paper's start.
        code_basis: what the codes of ``initial_codes`` are built from.
            ``"conditions"``: one axis per condition
            (:func:`memgps.core.memory.condition_codes`; the first ``dH``
            conditions only), for a few distinct conditions.
            ``"first_observation"``: a linear function of each condition's
            step-0 observation, standardized (its principal axes;
            :func:`memgps.core.memory.observation_codes`), for conditions
            drawn from a continuum, where similar cues should get similar
            codes and there are more conditions than memory states (task
            files on drawn conditions; docs/generalization.md).
    """

    dim: int = 4
    action_cost: float = 1e-3
    initial_action_var: float = 0.1
    noise_var: float = 1e-6
    initial_codes: float = 0.0
    code_basis: Literal["conditions", "first_observation"] = "conditions"

    def __post_init__(self) -> None:
        check_finite(self)
        check_non_negative(self, "dim", "action_cost", "initial_codes")
        check_choice(self, "code_basis", ("conditions", "first_observation"))
        check_positive(self, "initial_action_var", "noise_var")
        check_at_most(self, "initial_action_var", MAX_VARIANCE, "a variance")
        check_at_most(self, "noise_var", MAX_VARIANCE, "a variance")


@dataclass(frozen=True)
class PolicyPriorConfig:
    """The GMM prior of each condition's policy linearization.

    Attributes:
        mode: ``"replace"`` fits the GMM to the current samples only; ``"add"``
            keeps the last ``max_trajectories`` (re-evaluating the policy on them).
        max_trajectories: buffer length in ``"add"`` mode.
        min_samples_per_cluster, max_clusters, max_em_iterations, em_tol:
            as in :class:`DynamicsConfig`.
        strength: as ``prior_strength`` in :class:`DynamicsConfig` (at most 1e6).
        regularization: ridge on the state block when conditioning.
    """

    mode: Literal["replace", "add"] = "replace"
    max_trajectories: int = 20
    min_samples_per_cluster: int = 40
    max_clusters: int = 20
    strength: float = 1.0
    max_em_iterations: int = 100
    em_tol: float = 1e-2
    regularization: float = 1e-6

    def __post_init__(self) -> None:
        check_choice(self, "mode", ("replace", "add"))
        check_finite(self)
        check_positive(self, "max_trajectories", "min_samples_per_cluster", "max_clusters", "strength",
                  "max_em_iterations", "em_tol")
        check_non_negative(self, "regularization")
        check_at_most(self, "strength", MAX_PRIOR_STRENGTH, "pseudo-samples")


MAX_POLICY_DUAL_RATE = 1e3
"""The largest ``badmm.policy_dual_rate``: each inner iteration moves the
policy's targets by about ``rate * Sigma_p`` times the gap between policy and
teacher actions, so rates far above ``1 / Sigma_p`` overshoot (1e6 drove the
distances to 1e10, 1e308 to non-finite multipliers); 1e3 is 10,000 times the
default."""


@dataclass(frozen=True)
class BADMMConfig:
    """BADMM guided policy search (Levine et al. 2016; the paper's algorithm).

    Attributes:
        inner_iterations: ``L``, alternations of teacher and policy updates per iteration.
        init_policy_weight: initial ``nu_t``, the weight of ``KL(p || pi)`` in
            the teachers' objective.
        policy_dual_rate: step size of the Lagrange multipliers ``lambda_t`` on
            the mean actions; at most 1e3: larger steps overshoot and overflow
            the multipliers (:data:`MAX_POLICY_DUAL_RATE`).
        policy_weight_update: how ``nu_t`` changes on the last inner iteration:
            ``"exp_step"`` (the reference's mode 3: double ``nu_t`` where the
            policy KL is high, halve it where low, relative to its mean over
            time) or ``"dual_gradient"`` (``nu_t += policy_weight_step * KL_t``).
        policy_weight_step: step of ``"dual_gradient"``.
        exp_step_increase, exp_step_decrease: factors of ``"exp_step"``.
        exp_step_upper: ``nu_t`` grows where ``KL_t >= mean + exp_step_upper * std``.
        exp_step_lower: ``nu_t`` shrinks where ``KL_t < mean - exp_step_lower * std``.
        max_policy_weight: ``nu_t`` is capped here. The ``"exp_step"`` rule
            compares each step's KL with the others', so it keeps doubling
            some ``nu_t`` whatever their level: uncapped, a condition's mean
            ``nu`` grew from 0.01 to 1-80 over a run, tying its teachers to the
            policy's errors, and policies lost conditions they had solved.
            0.3 (chosen on nav2d tuning seeds, docs/robustness.md) lets ``nu``
            grow 30-fold from its start; the reference has no cap (1e6
            here restores that).
        ent_reg_schedule: the policy's variance penalty, interpolated
            log-linearly over the run (one value: constant).
        target_mean_correction: how the multipliers shift the policy's
            targets. ``"exact"``: ``mu_p - Sigma_p lambda / nu``, the minimizer of
            ``nu KL(pi || p) + lambda^T mu_pi``; ``"reference"``: the reference
            code's ``mu_p - nu Sigma_p lambda``, which is nearly no correction
            for small ``nu``.
        policy_averaging: ``beta``: the policy a run delivers (evaluates,
            saves, reports) is the bias-corrected exponential moving average
            of the trained network's weights at the end of each iteration,
            ``sum_j beta^(k-j) theta_j / sum_j beta^(k-j)``; the teachers keep
            tracking the trained network. Each iteration's network is fitted
            to only 5 samples per condition and carries their noise; averaging
            over about ``1 / (1 - beta)`` iterations removes much of it (see
            docs/robustness.md). 0 delivers the last trained weights (the
            reference's behaviour).
        policy_row_weights: the policy's per-step training weights: ``"nu"``
            (BADMM's ``nu_t``, normalized and clipped by the policy) or
            ``"uniform"``.
        step_measure: what the KL step rule (``trajopt.min_step_mult`` to
            ``max_step_mult``) judges a teacher's step by, comparing the gain
            the last step predicted with the one that followed:
            ``"cost_and_policy_kl"``, the expected cost plus
            ``sum_t nu_t KL(p || pi)`` (the reference's rule), or ``"cost"``,
            the expected cost alone, as trajectory optimization judges it. The
            KL term compares the teacher with a policy that changes in every
            iteration, so its actual gain rarely matches the predicted one and
            the rule can shrink the steps of a teacher that needs large ones
            until it stops short (the task files' default is ``"cost"``:
            docs/tasks/mujoco_task.md).
        policy_prior: the linearization's GMM prior.
    """

    inner_iterations: int = 4
    init_policy_weight: float = 0.01
    policy_dual_rate: float = 0.1
    policy_weight_update: Literal["exp_step", "dual_gradient"] = "exp_step"
    policy_weight_step: float = 1.0
    exp_step_increase: float = 2.0
    exp_step_decrease: float = 0.5
    exp_step_upper: float = 0.5
    exp_step_lower: float = 1.0
    max_policy_weight: float = 0.3
    ent_reg_schedule: tuple[float, ...] = (1e-3, 1e-3, 1e-2, 1e-1)
    target_mean_correction: Literal["exact", "reference"] = "exact"
    policy_averaging: float = 0.7
    policy_row_weights: Literal["nu", "uniform"] = "nu"
    step_measure: Literal["cost_and_policy_kl", "cost"] = "cost_and_policy_kl"
    policy_prior: PolicyPriorConfig = field(default_factory=PolicyPriorConfig)

    def __post_init__(self) -> None:
        check_finite(self)
        check_positive(self, "inner_iterations", "init_policy_weight", "exp_step_increase", "exp_step_decrease",
                  "max_policy_weight")
        check_non_negative(self, "policy_dual_rate", "policy_weight_step", "exp_step_upper", "exp_step_lower")
        check_at_most(self, "policy_dual_rate", MAX_POLICY_DUAL_RATE, "larger steps overshoot and overflow the multipliers")
        require(self, "policy_averaging", 0.0 <= self.policy_averaging < 1.0, "in [0, 1)")
        check_choice(self, "policy_row_weights", ("nu", "uniform"))
        check_choice(self, "policy_weight_update", ("exp_step", "dual_gradient"))
        check_choice(self, "target_mean_correction", ("exact", "reference"))
        check_choice(self, "step_measure", ("cost_and_policy_kl", "cost"))
        require(self, "ent_reg_schedule", len(self.ent_reg_schedule) > 0 and all(v >= 0 for v in self.ent_reg_schedule),
                "a non-empty list of numbers >= 0")


@dataclass(frozen=True)
class RWRConfig:
    """Reward-weighted regression (Peters and Schaal 2007; Kober and Peters
    2009), the paper's direct policy search baseline, with memory states.

    Attributes:
        policy: ``"linear"`` (a linear-Gaussian policy on ``[o; h]``, fitted in
            closed form; the paper's reported variant) or ``"mlp"`` (the
            method's Gaussian MLP, fitted by Adam on the weighted samples).
        ess_fraction: how sharply episodes are weighted. Each condition's
            ``beta`` in ``w_i = exp(-beta (J_i - min J))`` is set, every
            iteration, so that the weights' effective sample size
            ``(sum w)^2 / sum w^2`` is ``ess_fraction * N`` (``N`` samples per
            condition); 1 would weight all samples equally, small values keep
            only the best one.
        ridge: ridge on the linear policy's (standardized) input weights.
        variance_floor: the policy's variance (refitted each iteration as the
            weighted variance of the actions about the new mean) is kept at
            least this fraction of its initial value, so that exploration
            never stops entirely; in (0, 1].
    """

    policy: Literal["linear", "mlp"] = "linear"
    ess_fraction: float = 0.5
    ridge: float = 1e-4
    variance_floor: float = 1e-3

    def __post_init__(self) -> None:
        check_finite(self)
        check_choice(self, "policy", ("linear", "mlp"))
        require(self, "ess_fraction", 0.0 < self.ess_fraction < 1.0, "in (0, 1)")
        check_non_negative(self, "ridge")
        check_positive(self, "variance_floor")
        check_at_most(self, "variance_floor", 1.0, "a fraction of the initial variance")


@dataclass(frozen=True)
class MDGPSConfig:
    """Mirror descent guided policy search (Montgomery and Levine 2016) with
    memory states: the teachers take a KL step from the policy's
    linearization, then the policy imitates them (:mod:`memgps.algorithms.mdgps`).
    The KL step's size and bounds are ``trajopt``'s.

    Attributes:
        step_rule: how the KL step multiplier adapts from the gain the
            previous C-step predicted and the gain that followed:
            ``"laplace"`` (the reference's) compares Laplace estimates under
            the local models, the previous policy linearization against the
            previous C-step's teachers (predicted) and against the current
            policy linearization (actual), averaged over the conditions, one
            multiplier for all; ``"mc"`` starts both gains from the previous
            samples' mean cost and takes the actual one to the current
            samples' mean cost; ``"teacher_cost"`` judges each teacher by its
            own step, one multiplier per condition: the previous policy
            linearization against the teacher under the previous model
            (predicted) and under the model fitted to the teacher's own
            samples (actual), trajectory optimization's rule. Task files use
            ``"teacher_cost"``: under ``"laplace"`` the slot arm's multiplier
            fell to its floor within 9-12 iterations (the policy
            linearization's estimate under the new model is noisy) and its
            teachers ended 2-3.5 cm from the right slot (docs/tasks/mujoco_task.md).
        max_step_mult: a ceiling of the step multiplier in MDGPS runs
            beside ``trajopt.max_step_mult`` (the smaller applies; the default,
            :data:`MAX_KL_STEP`, adds none): a teacher moves at most
            ``kl_step * max_step_mult * T`` nats from the policy's
            linearization in one iteration. Task files use 2: with
            ``"teacher_cost"`` and 10, teachers that had reached their goals
            kept stepping about 300 nats from the policy and the puck's, the
            gravity arm's and the Reacher's policies flickered (5, 4 and 8 of
            20 tuning runs stable, against 20, 19 and 18 at 2).
        ent_reg_schedule: the policy's variance penalty over the run, as
            ``badmm.ent_reg_schedule``; the reference's MDGPS trains with a
            constant 0 (the policy's variance is then the reciprocal of the
            teachers' mean action precision at the samples).
        policy_averaging: as ``badmm.policy_averaging``: the delivered
            policy averages the trained network's weights over about
            ``1 / (1 - beta)`` iterations; the teachers' KL steps still start
            from the last trained network. 0.5 on MDGPS's tuning seeds:
            nav2d's random condition sets 8 of 10 runs stable against 4 of 10
            without it, nav2d's starts 20 of 20 against 15 of 20, peg_sort
            and the cubby unchanged (docs/algorithm.md). 0 delivers the last
            trained network (the reference's behaviour).
        policy_prior: the linearization's GMM prior.
    """

    step_rule: Literal["laplace", "mc", "teacher_cost"] = "laplace"
    max_step_mult: float = MAX_KL_STEP
    ent_reg_schedule: tuple[float, ...] = (0.0,)
    policy_averaging: float = 0.5
    policy_prior: PolicyPriorConfig = field(default_factory=PolicyPriorConfig)

    def __post_init__(self) -> None:
        check_finite(self)
        check_choice(self, "step_rule", ("laplace", "mc", "teacher_cost"))
        check_positive(self, "max_step_mult")
        check_at_most(self, "max_step_mult", MAX_KL_STEP, "as trajopt.max_step_mult")
        require(self, "policy_averaging", 0.0 <= self.policy_averaging < 1.0, "in [0, 1)")
        require(self, "ent_reg_schedule", len(self.ent_reg_schedule) > 0 and all(v >= 0 for v in self.ent_reg_schedule),
                "a non-empty list of numbers >= 0")
