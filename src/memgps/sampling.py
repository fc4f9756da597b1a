"""Collecting trajectories on the memory-augmented system.

Every controller here acts on the augmented system of
:mod:`memgps.core.memory`: it sees ``[x; h]`` (a linear-Gaussian teacher) or
``[o; h]`` (a neural policy) and chooses ``[u; a]``. The physical action ``u``
goes to the task's simulator; the memory action moves the memory,
``h_{t+1} = h_t + a_t (+ noise of variance 1e-6 when sampling teachers)``,
``h_0 = 0``. With ``memory_dim = 0`` this is plain sampling.

Shapes: ``M`` conditions, ``N`` samples each, ``T`` steps; a
:class:`SampleBatch` holds ``(M, N, T, ...)`` arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from memgps.core.lingauss import LinearGaussianController, sample_noise
from memgps.core.memory import MemoryLayout
from memgps.tasks.base import Task, rollout

AugmentedAct = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
"""``act(t, x_aug (B, dX+dH), o_aug (B, dO+dH)) -> [u; a] (B, dU+dH)``."""


@dataclass(frozen=True)
class SampleBatch:
    """``N`` trajectories of each of ``M`` conditions on the augmented system.

    Attributes:
        states: ``(M, N, T, dX+dH)`` ``[x; h]``.
        actions: ``(M, N, T, dU+dH)`` ``[u; a]``.
        observations: ``(M, N, T, dO+dH)`` ``[o; h]``.
        extras: physical read-outs for the costs, ``(M, N, T, ...)``.
        layout: the memory layout.
    """

    states: np.ndarray
    actions: np.ndarray
    observations: np.ndarray
    layout: MemoryLayout
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_conditions(self) -> int:
        return self.states.shape[0]

    @property
    def num_samples(self) -> int:
        return self.states.shape[1]

    @property
    def physical_states(self) -> np.ndarray:
        return self.states[..., self.layout.x]

    @property
    def physical_actions(self) -> np.ndarray:
        return self.actions[..., self.layout.u]

    def condition(self, m: int) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Physical ``X (N, T, dX)``, ``U (N, T, dU)`` and extras of condition ``m``."""
        return (
            self.physical_states[m],
            self.physical_actions[m],
            {k: v[m] for k, v in self.extras.items()},
        )


def run_augmented(
    task: Task,
    conditions: np.ndarray,
    act: AugmentedAct,
    layout: MemoryLayout,
    memory_noise_rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Roll out an augmented controller on ``len(conditions)`` copies.

    Args:
        task: the task.
        conditions: ``(B,)`` condition of each copy.
        act: the augmented controller.
        layout: memory layout (``memory_dim`` may be 0).
        memory_noise_rng: if given, the memory transition adds noise of
            variance ``layout.memory_noise`` (the model's); ``None`` keeps
            memory noise-free.

    Returns:
        ``states (B, T, dX+dH)``, ``actions (B, T, dU+dH)``,
        ``observations (B, T, dO+dH)`` and the physical extras.
    """
    B, T, dH = len(conditions), task.horizon, layout.memory_dim
    H = np.zeros((B, T, dH))
    A = np.zeros((B, T, dH))
    h = np.zeros((B, dH))

    def physical_act(t: int, x: np.ndarray, o: np.ndarray) -> np.ndarray:
        nonlocal h
        H[:, t] = h
        ua = act(t, layout.augment(x, h), layout.augment(o, h))
        u, a = layout.split_actions(ua)
        A[:, t] = a
        h = h + a
        if memory_noise_rng is not None and dH:
            h = h + np.sqrt(layout.memory_noise) * memory_noise_rng.standard_normal((B, dH))
        return u

    r = rollout(task, conditions, physical_act)
    return (
        layout.augment(r.states, H),
        layout.augment(r.actions, A),
        layout.augment(r.observations, H),
        dict(r.extras),
    )


def _reshape(a: np.ndarray, M: int, N: int) -> np.ndarray:
    return a.reshape((M, N) + a.shape[1:])


def sample_teachers(
    task: Task,
    controllers: LinearGaussianController,
    layout: MemoryLayout,
    num_samples: int,
    rng: np.random.Generator,
    *,
    smooth_noise_sigma: float = 0.0,
    renormalize_noise: bool = True,
) -> SampleBatch:
    """``num_samples`` rollouts of each condition's linear-Gaussian teacher.

    Args:
        task: the task (conditions ``0 .. M-1``).
        controllers: ``(M, T, dU+dH, dX+dH)`` teachers, one per condition.
        layout: memory layout.
        num_samples: ``N`` per condition.
        rng: the generator (noise and memory noise).
        smooth_noise_sigma, renormalize_noise: see :func:`~memgps.core.lingauss.sample_noise`.
    """
    M = controllers.batch_shape[0]
    N, T = num_samples, task.horizon
    conditions = np.repeat(np.arange(M), N)
    noise = sample_noise(rng, (M * N, T, layout.aug_action_dim), smooth_noise_sigma, renormalize_noise)
    K, k, L = controllers.K[conditions], controllers.k[conditions], controllers.chol[conditions]

    def act(t: int, x: np.ndarray, o: np.ndarray) -> np.ndarray:
        return (
            np.einsum("bux,bx->bu", K[:, t], x) + k[:, t] + np.einsum("buv,bv->bu", L[:, t], noise[:, t])
        )

    X, U, O, extras = run_augmented(task, conditions, act, layout, memory_noise_rng=rng)
    return SampleBatch(
        states=_reshape(X, M, N),
        actions=_reshape(U, M, N),
        observations=_reshape(O, M, N),
        layout=layout,
        extras={key: _reshape(v, M, N) for key, v in extras.items()},
    )


def policy_stepper(policy, batch_size: int) -> Callable[[np.ndarray], np.ndarray]:
    """``step(o (B, dO+dH)) -> mean (B, dU+dH)`` of a policy over ``batch_size``
    trajectories, carrying its hidden state from call to call.

    ``policy`` follows the stepping protocol of :mod:`memgps.policies.base`
    (``initial_state`` / ``step``), or is a plain function of the current
    input, ``mean([o; h]) -> [u; a]``.
    """
    if not hasattr(policy, "step"):
        return policy
    state = policy.initial_state(batch_size)

    def step(o: np.ndarray) -> np.ndarray:
        nonlocal state
        mean, state = policy.step(o, state)
        return mean

    return step


def run_policy(
    task: Task,
    policy,
    layout: MemoryLayout,
    conditions: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Noise-free rollouts of a policy (one per condition by default).

    Args:
        task: the task.
        policy: a policy with the stepping protocol (a sequence policy carries
            its hidden state along each rollout), or a function
            ``mean([o; h]) -> [u; a]``.
        layout: memory layout.
        conditions: ``(B,)`` the condition of each rollout.

    Returns the same arrays as :func:`run_augmented`, ``(B, T, ...)``.
    """
    if conditions is None:
        conditions = np.arange(task.num_conditions)
    conditions = np.asarray(conditions)
    step = policy_stepper(policy, len(conditions))
    return run_augmented(task, conditions, lambda t, x, o: step(o), layout)


def sample_policy(
    task: Task,
    policy,
    layout: MemoryLayout,
    num_samples: int,
    rng: np.random.Generator,
    *,
    smooth_noise_sigma: float = 0.0,
    renormalize_noise: bool = True,
    conditions: np.ndarray | None = None,
) -> SampleBatch:
    """``num_samples`` rollouts of the *policy itself* from each condition, with
    its Gaussian noise ``[u; a] = mu + sqrt(var) eps`` (what direct policy
    search samples; ``eps`` drawn like the teachers' exploration noise).

    Args:
        task: the task (conditions ``0 .. M-1``).
        policy: a policy with the stepping protocol and a ``variance``.
        layout: memory layout; memory moves as for teachers (``h' = h + a``
            plus the model's ``1e-6`` noise).
        num_samples: ``N`` per condition.
        rng: the generator (action and memory noise).
        smooth_noise_sigma, renormalize_noise: see :func:`~memgps.core.lingauss.sample_noise`.
        conditions: the conditions to sample (None: every one); the batch's
            first axis follows them.
    """
    which = np.arange(task.num_conditions) if conditions is None else np.asarray(conditions, dtype=int)
    M, N, T = len(which), num_samples, task.horizon
    per_rollout = np.repeat(which, N)
    noise = sample_noise(rng, (M * N, T, layout.aug_action_dim), smooth_noise_sigma, renormalize_noise)
    step = policy_stepper(policy, M * N)
    std = np.sqrt(np.asarray(policy.variance, dtype=float))

    def act(t: int, x: np.ndarray, o: np.ndarray) -> np.ndarray:
        return step(o) + std * noise[:, t]

    X, U, O, extras = run_augmented(task, per_rollout, act, layout, memory_noise_rng=rng)
    return SampleBatch(
        states=_reshape(X, M, N),
        actions=_reshape(U, M, N),
        observations=_reshape(O, M, N),
        layout=layout,
        extras={key: _reshape(v, M, N) for key, v in extras.items()},
    )
