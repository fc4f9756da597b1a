r"""Linearizing the neural policy around each condition's samples.

BADMM's teacher objective needs ``KL(p(u|x) || pi(u|x))`` as a function of the
teacher's *state*, but the policy acts on observations. Along the samples of a
condition the policy is approximated by a linear-Gaussian controller

.. math::
    \bar\pi_t(\tilde u \mid \tilde x) = \mathcal N(K^\pi_t \tilde x + k^\pi_t,\ S^c_t + \Sigma_\pi),

fitted at each step ``t`` to the pairs ``(x_t, mu_pi(o_t))`` of the ``N``
samples by the same normal-inverse-Wishart regression as the dynamics
(:func:`memgps.core.dynamics.map_covariance`), with a GMM prior over the pairs
of all steps; ``Sigma_pi`` is the network's own (diagonal, state-independent)
covariance.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from memgps.algorithms.config import PolicyPriorConfig
from memgps.core.dynamics import GMMPrior, condition_gaussian, map_covariance
from memgps.core.lingauss import LinearGaussianController
from memgps.core.state import optional


class PolicyLinearization:
    """The linearization of one condition, with its GMM prior.

    Args:
        config: prior settings.
        seed: seeds the prior's GMM initialization.
    """

    def __init__(self, config: PolicyPriorConfig, seed: int):
        self.config = config
        self.prior = GMMPrior(
            min_samples_per_cluster=config.min_samples_per_cluster,
            max_clusters=config.max_clusters,
            strength=config.strength,
            seed=seed,
            max_em_iterations=config.max_em_iterations,
            em_tol=config.em_tol,
        )
        self._states: np.ndarray | None = None  # (n_traj, T, dX) buffer ("add" mode)
        self._obs: np.ndarray | None = None

    def state_dict(self) -> dict:
        """The prior's mixture (the next fit's warm start) and generator, and
        the sample buffer."""
        return {"prior": self.prior.state_dict(), "states": optional(self._states), "obs": optional(self._obs)}

    def load_state_dict(self, state: dict) -> None:
        self.prior.load_state_dict(state["prior"])
        self._states = optional(state["states"])
        self._obs = optional(state["obs"])

    def add_samples(self, X: np.ndarray, O: np.ndarray) -> None:
        """Store the new samples' states ``(N, T, dX)`` and observations ``(N, T, dO)``."""
        if self.config.mode == "replace" or self._states is None:
            self._states, self._obs = X, O
        else:
            self._states = np.concatenate([self._states, X])[-self.config.max_trajectories :]
            self._obs = np.concatenate([self._obs, O])[-self.config.max_trajectories :]

    def fit(
        self,
        X: np.ndarray,
        policy_mean: Callable[[np.ndarray], np.ndarray],
        policy_var: np.ndarray,
        current_mean: np.ndarray,
    ) -> LinearGaussianController:
        """Refit the prior to the stored samples under the current policy, then
        fit the per-step linearization at the current samples.

        Args:
            X: ``(N, T, dX)`` the current samples' states.
            policy_mean: the network's mean, ``(..., dO) -> (..., dU)``.
            policy_var: ``(dU,)`` its variance.
            current_mean: ``(N, T, dU)`` the network's mean at the current samples.

        Returns:
            The linearized policy, a ``(T, dU, dX)`` controller.
        """
        if self._states is None:
            raise RuntimeError("PolicyLinearization.fit() before add_samples()")
        buffer_mean = current_mean if self.config.mode == "replace" else policy_mean(self._obs)
        buffer = np.concatenate([self._states, buffer_mean], axis=-1)
        self.prior.fit(buffer.reshape(-1, buffer.shape[-1]))
        pairs = np.swapaxes(np.concatenate([X, current_mean], axis=-1), 0, 1)  # (T, N, D)
        mean, covar = map_covariance(pairs, self.prior.query(pairs))
        dX = X.shape[-1]
        K, k, S = condition_gaussian(mean, covar, dX, self.config.regularization)
        return LinearGaussianController.from_covariance(K, k, S + np.diag(policy_var))
