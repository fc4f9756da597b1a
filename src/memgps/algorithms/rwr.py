r"""Reward-weighted regression with memory states: the paper's direct policy
search baseline.

No teachers, no dynamics and no trajectory optimization: every iteration
samples the (noisy) policy itself, ``N`` episodes from each condition, on the
memory-augmented system (the policy reads ``[o; h]`` and writes ``[u; a]``,
``h' = h + a``), and refits it by weighted maximum likelihood of the actions
it took,

.. math::
    \theta \leftarrow \arg\max_\theta \sum_{m, i} w_{mi} \sum_t
        \log \pi_\theta(\tilde u_{mit} \mid \tilde o_{mit}), \qquad
    w_{mi} \propto \exp(-\beta_m (J_{mi} - \min_i J_{mi})),

with ``J`` an episode's total cost (the task's cost plus the memory write
cost ``0.5 w |a|^2``, the objective GPS's teachers minimize). Each
condition's weights sum to one, so every condition counts equally.

**The temperature** ``beta_m`` is set afresh each iteration for each condition
so that the weights' effective sample size ``(sum w)^2 / sum w^2`` is
``ess_fraction * N`` (:func:`ess_temperature`). This keeps the update's
greediness constant whatever the cost's scale (which differs by orders of
magnitude between tasks and changes as the policy improves), which a fixed
``beta`` cannot; it is the effective-sample-size form of the KL-bounded
temperature of REPS-style methods (the weights' KL from uniform grows as the
ESS falls).

**The policy**: linear-Gaussian by default (closed-form weighted least
squares, the new variance the weighted variance of the actions about the new
mean); or the Gaussian MLP, trained by Adam on the same weighted likelihood
with the variance computed the same way. Evaluation, as for every method, is
the noise-free rollout of the policy's mean.
"""

from __future__ import annotations

import numpy as np

from memgps.algorithms.config import RWRConfig, SamplingConfig
from memgps.algorithms.local_models import initial_teachers
from memgps.core.memory import MemoryLayout
from memgps.policies import make_policy
from memgps.sampling import SampleBatch, sample_policy
from memgps.tasks.base import Task
from memgps.timing import Stopwatch


def ess_temperature(costs: np.ndarray, ess_fraction: float) -> tuple[np.ndarray, float]:
    """Weights ``exp(-beta (J - min J))`` (summing to one) whose effective
    sample size is ``ess_fraction * N``, and that ``beta``.

    Args:
        costs: ``(N,)`` episode costs.
        ess_fraction: in ``(0, 1)``.

    Returns:
        ``(weights (N,), beta)``. Equal costs give equal weights and ``beta = 0``;
        if even the sharpest weighting keeps more than the target (ties at the
        minimum), the sharpest is returned.
    """
    costs = np.asarray(costs, dtype=float)
    if costs.ndim != 1 or not np.all(np.isfinite(costs)):
        raise ValueError(f"costs must be a finite (N,) array; got shape {costs.shape}")
    N = len(costs)
    excess = costs - costs.min()
    scale = excess.std()
    if N == 1 or scale == 0.0:
        return np.full(N, 1.0 / N), 0.0
    z = excess / scale
    target = ess_fraction * N

    def ess(log_b: float) -> float:
        w = np.exp(-np.exp(log_b) * z)
        return w.sum() ** 2 / np.sum(w * w)

    lo, hi = -20.0, 20.0  # ESS falls monotonically in beta, from N to the number of minima
    if ess(hi) > target:
        lo = hi
    else:
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ess(mid) > target else (lo, mid)
    beta = np.exp(0.5 * (lo + hi)) / scale
    w = np.exp(-beta * excess)
    return w / w.sum(), float(beta)


class RWRAlgorithm:
    """See the module docstring.

    Args:
        task: the task.
        policy: a :class:`~memgps.policies.linear.LinearGaussianPolicy` (fitted
            with ``fit_weighted``) or a feedforward network with ``fit`` (the MLP).
        memory_action_cost: ``w`` of the memory write cost in ``J``.
        config: RWR's settings.
        initial_variance: ``(dU+dH,)`` the policy's initial variance (the
            variance floor is a fraction of it).
        layout, sampling: the task's memory layout and how the policy is
            sampled (for :meth:`sample`).
    """

    controllers = None  # no teachers: the policy itself is sampled

    def __init__(
        self, task: Task, policy, *, memory_action_cost: float, config: RWRConfig, initial_variance: np.ndarray,
        layout: MemoryLayout | None = None, sampling: SamplingConfig = SamplingConfig(),
    ):
        self.task = task
        self.policy = self.delivered_policy = policy
        self.layout = layout
        self.sampling = sampling
        self.config = config
        self.memory_action_cost = memory_action_cost
        self.min_variance = config.variance_floor * np.asarray(initial_variance, dtype=float)
        self.iteration_count = 0
        self.clock = Stopwatch()

    @classmethod
    def build(cls, config, task: Task, layout: MemoryLayout, policy_kind: str) -> RWRAlgorithm:
        """RWR and its policy (``policy_kind`` ``"linear"`` or ``"mlp"``) for the
        run ``config``, starting at zero mean with the initial teachers'
        exploration variance (averaged over conditions and time) though it
        has no teachers."""
        teachers = initial_teachers(task, layout, config.memory)
        variance = np.diagonal(teachers.covar, axis1=-2, axis2=-1).mean(axis=(0, 1))
        policy = make_policy(policy_kind, layout, config.policy, config.seed, config.torch_threads, variance=variance)
        return cls(task, policy, memory_action_cost=config.memory.action_cost, config=config.rwr,
                   initial_variance=variance, layout=layout, sampling=config.sampling)

    def sample(self, rng) -> SampleBatch:
        """This iteration's samples: the noisy policy itself, from every condition."""
        s = self.sampling
        return sample_policy(self.task, self.policy, self.layout, s.samples_per_condition, rng,
                             smooth_noise_sigma=s.smooth_noise_sigma, renormalize_noise=s.renormalize_noise)

    def iteration_record(self, info: dict) -> dict:
        """The iteration's fields in results.json."""
        keys = ("sample_cost", "rwr_beta", "rwr_ess", "policy_variance")
        return {key: np.asarray(info[key]).tolist() for key in keys}

    # -------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """The policy's state and the iteration count (nothing else carries over)."""
        return {"policy": self.policy.state_dict(), "iteration_count": self.iteration_count}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.iteration_count = int(state["iteration_count"])

    # ---------------------------------------------------------- main loop
    def iteration(self, samples: SampleBatch) -> dict:
        with self.clock("costs"):
            physical, total = episode_costs(self.task, samples, self.memory_action_cost)
        with self.clock("policy_training"):
            weights, beta = self.episode_weights(total)
            self.fit_policy(samples, weights)
        self.iteration_count += 1
        return {
            "sample_cost": physical.mean(axis=1),
            "rwr_beta": beta,
            "rwr_ess": 1.0 / np.sum(weights**2, axis=1),
            "policy_variance": np.asarray(self.policy.variance).copy(),
        }

    def episode_weights(self, costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-condition weights ``(M, N)`` (each row sums to one) and ``beta (M,)``."""
        pairs = [ess_temperature(c, self.config.ess_fraction) for c in costs]
        return np.stack([w for w, _ in pairs]), np.array([b for _, b in pairs])

    def fit_policy(self, samples: SampleBatch, weights: np.ndarray) -> None:
        """The weighted maximum-likelihood step on every step of every episode."""
        M, N, T, _ = samples.actions.shape
        row_w = np.broadcast_to(weights[:, :, None], (M, N, T)) / M
        if hasattr(self.policy, "fit_weighted"):
            self.policy.fit_weighted(
                samples.observations, samples.actions, row_w, ridge=self.config.ridge, min_variance=self.min_variance
            )
            return
        self._fit_network(samples, row_w)

    def _fit_network(self, samples: SampleBatch, row_w: np.ndarray) -> None:
        """A network's weighted likelihood under the sampling variance. The
        weights go into the precisions (rescaled to mean 1): the MLP's own row
        weights are clipped at twice their median, which would flatten RWR's
        weighting."""
        dUa = samples.actions.shape[-1]
        scaled = row_w * (row_w.size / row_w.sum())
        precision = scaled[..., None, None] * np.diag(1.0 / np.asarray(self.policy.variance))
        self.policy.fit(samples.observations, samples.actions, precision, np.ones(row_w.shape))
        residual = samples.actions - self.policy.mean(samples.observations)
        var = np.einsum("mnt,mntu->u", row_w, residual**2) / row_w.sum()
        self.policy.variance = np.maximum(var.reshape(dUa), self.min_variance)


def episode_costs(task: Task, samples: SampleBatch, memory_action_cost: float) -> tuple[np.ndarray, np.ndarray]:
    """Each episode's physical cost and its total with the memory write cost, ``(M, N)`` each."""
    physical = np.stack(
        [task.cost(m).evaluate(*samples.condition(m)).l.sum(axis=1) for m in range(samples.num_conditions)]
    )
    writes = samples.actions[..., samples.layout.a]
    return physical, physical + 0.5 * memory_action_cost * np.sum(writes**2, axis=(-2, -1))
