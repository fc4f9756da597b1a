r"""What the algorithms, the sampler and the evaluation need of a policy.

Every policy maps augmented observations ``[o; h]`` to a Gaussian over
augmented actions ``[u; a]`` with a diagonal, state-independent variance.
Feedforward policies (the MLP, the linear policy) are functions of the
current input; *sequence* policies (LSTM, hybrid) also carry a hidden state
along each trajectory. One protocol covers both, so that BADMM, RWR, the
runner and :func:`~memgps.experiments.evaluation.rollout_policy_in_env` never
ask which kind they have:

* ``mean(obs)`` on ``(..., T, dO)`` arrays treats the second-to-last axis as
  time, each trajectory starting from :meth:`initial_state` (a feedforward
  policy ignores the axis, so BADMM's calls on ``(M, N, T, dO)`` mean the same
  for every policy);
* ``initial_state(B)`` and ``step(obs (B, dO), state) -> (mean (B, dU), state)``
  run a policy one step at a time, carrying its state (``None`` for
  feedforward policies);
* ``fit(obs, target_mean, target_precision, weights, ent_reg, learning_rate)``
  on per-trajectory arrays ``(S, T, ...)``: the weighted Gaussian likelihood
  of the targets, summed over every step of each trajectory, with Adam's
  step size for the call (``config.learning_rate`` if None);
* ``state_dict()`` / ``load_state_dict()`` for checkpoints, and
  ``file_state()`` / ``from_file_state(tree)`` for policy files (written and
  read by :mod:`memgps.policies.files` only);
* for the policies BADMM trains: ``get_parameters()`` /
  ``set_parameters(list)``, ``clone()`` and ``copy_from(other)``, with which
  it keeps the delivered policy, an average of the trained network over
  iterations (``badmm.policy_averaging``).

This module imports neither torch nor anything above the policies layer.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class GaussianPolicy(Protocol):
    """A Gaussian policy ``N(mu(history of [o; h]), diag(variance))``.

    Attributes:
        obs_dim: input size ``dO + dH``.
        action_dim: output size ``dU + dH``.
        memory_dim: ``dH``.
        variance: ``(action_dim,)``.
    """

    obs_dim: int
    action_dim: int
    memory_dim: int
    variance: np.ndarray

    def mean(self, obs: np.ndarray) -> np.ndarray: ...

    def initial_state(self, batch_size: int) -> Any: ...

    def step(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...

    def file_state(self) -> dict: ...

    def get_parameters(self) -> list[np.ndarray]: ...

    def set_parameters(self, params: list[np.ndarray]) -> None: ...

    def clone(self) -> GaussianPolicy: ...

    def copy_from(self, other: GaussianPolicy) -> None: ...


def is_sequence_policy(policy: Any) -> bool:
    """Whether ``policy`` carries a hidden state (its ``mean`` needs whole trajectories)."""
    return bool(getattr(policy, "is_sequence", False))
