r"""A linear-Gaussian policy on ``[o; h]``: the paper's RWR parameterization.

.. math::
    \pi([u; a] \mid [o; h]) = \mathcal N\big(W^\top [\bar o; h; 1],\ \mathrm{diag}(\sigma^2)\big),

time-invariant, with ``o`` standardized by statistics frozen at the first fit
(``bar o``) and the memory ``h`` used as it is. It is fitted in closed form by
weighted least squares (:meth:`LinearGaussianPolicy.fit_weighted`), which is
what reward-weighted regression needs. NumPy only.
"""

from __future__ import annotations

import numpy as np

from memgps.policies.files import normalization_state, set_normalization_state


class LinearGaussianPolicy:
    """See the module docstring; the stepping protocol of :mod:`memgps.policies.base`.

    Args:
        obs_dim: input size ``dO + dH`` (observation, then memory).
        action_dim: output size ``dU + dH``.
        memory_dim: ``dH``.
        initial_variance: ``(action_dim,)`` the variance before the first fit
            (the mean starts at 0).
        obs_std_floor: floor of the standard deviations that standardize ``o``.
    """

    is_sequence = False

    def __init__(
        self, obs_dim: int, action_dim: int, memory_dim: int, initial_variance: np.ndarray, obs_std_floor: float = 1e-3
    ):
        if memory_dim < 0 or memory_dim > min(obs_dim, action_dim):
            raise ValueError(f"memory_dim must be in [0, {min(obs_dim, action_dim)}]; got {memory_dim}")
        initial_variance = np.asarray(initial_variance, dtype=np.float64)
        if initial_variance.shape != (action_dim,) or not np.all(initial_variance > 0):
            raise ValueError(f"initial_variance must be ({action_dim},) and > 0; got {initial_variance!r}")
        if not obs_std_floor > 0:
            raise ValueError(f"obs_std_floor must be > 0; got {obs_std_floor}")
        self.obs_dim, self.action_dim, self.memory_dim = obs_dim, action_dim, memory_dim
        self.obs_std_floor = float(obs_std_floor)
        self.weights = np.zeros((obs_dim + 1, action_dim))
        self.variance = initial_variance.copy()
        self.initial_variance = initial_variance.copy()
        self.obs_shift = np.zeros(obs_dim)
        self.obs_scale = np.ones(obs_dim)
        self.normalization_frozen = False
        self.updates = 0

    # ------------------------------------------------------------ acting
    @classmethod
    def build(cls, kind: str, layout, config, seed: int = 0, torch_threads: int = 1, variance=None) -> LinearGaussianPolicy:
        """A fresh policy for a task's memory ``layout`` at zero mean and
        ``variance`` (see :func:`memgps.policies.make_policy`; it has no
        random weights, so ``seed`` is not used)."""
        if variance is None:
            raise ValueError("the linear policy needs its initial variance")
        return cls(layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim, variance, config.obs_std_floor)

    def features(self, obs: np.ndarray) -> np.ndarray:
        """``[bar o; h; 1]`` of ``obs (..., dO+dH)``."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {obs.shape[-1]} entries; the policy expects {self.obs_dim}")
        x = (obs - self.obs_shift) * self.obs_scale
        return np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """Mean action ``(..., dO+dH) -> (..., dU+dH)``."""
        return self.features(obs) @ self.weights

    def initial_state(self, batch_size: int) -> None:
        return None

    def step(self, obs: np.ndarray, state: None = None) -> tuple[np.ndarray, None]:
        return self.mean(obs), None

    def act(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Mean plus ``sqrt(var) * noise``."""
        mu = self.mean(obs)
        return mu if noise is None else mu + np.sqrt(self.variance) * noise

    # ---------------------------------------------------------- training
    def fit_weighted(
        self, obs: np.ndarray, actions: np.ndarray, weights: np.ndarray, *, ridge: float, min_variance: np.ndarray
    ) -> None:
        r"""Weighted maximum likelihood of ``actions`` given ``obs``, in closed form.

        ``W = (Phi^T D Phi + ridge I')^{-1} Phi^T D A`` with ``D = diag(weights)``
        (rescaled to mean 1, so ``ridge`` is per row; ``I'`` leaves the bias
        unpenalized), and ``var_j = sum_i w_i (a_ij - mu_ij)^2 / sum_i w_i``,
        floored at ``min_variance``.

        Args:
            obs: ``(K, dO+dH)``.
            actions: ``(K, dU+dH)`` the actions taken.
            weights: ``(K,)`` non-negative, not all zero.
            ridge: ridge on the (standardized) input weights, ``>= 0``.
            min_variance: ``(dU+dH,)`` or a scalar floor on the variance.
        """
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, self.action_dim)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if not (len(obs) == len(actions) == len(w)):
            raise ValueError(f"obs, actions and weights must have as many rows; got {len(obs)}, {len(actions)}, {len(w)}")
        if np.any(w < 0) or not w.sum() > 0 or not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite, non-negative and not all zero")
        if not self.normalization_frozen:
            self._freeze_normalization(obs)
        w = w * (len(w) / w.sum())
        phi = self.features(obs)
        gram = phi.T @ (w[:, None] * phi)
        penalty = np.full(phi.shape[1], float(ridge))
        penalty[-1] = 0.0
        self.weights = np.linalg.solve(gram + np.diag(penalty), phi.T @ (w[:, None] * actions))
        residual = actions - phi @ self.weights
        var = (w[:, None] * residual**2).sum(axis=0) / w.sum()
        self.variance = np.maximum(var, min_variance)
        self.updates += 1

    def _freeze_normalization(self, obs: np.ndarray) -> None:
        # Physical inputs only; memory (nearly constant early on) keeps scale 1.
        n_phys = self.obs_dim - self.memory_dim
        self.obs_shift[:n_phys] = obs[:, :n_phys].mean(axis=0)
        self.obs_scale[:n_phys] = 1.0 / np.maximum(obs[:, :n_phys].std(axis=0), self.obs_std_floor)
        self.normalization_frozen = True

    # ------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """The weights, variance and normalization, as a state tree."""
        return {"weights": self.weights.copy(), **normalization_state(self)}

    def load_state_dict(self, state: dict) -> None:
        weights = np.array(state["weights"], dtype=np.float64)
        if weights.shape != self.weights.shape:
            raise ValueError(f"weights have shape {weights.shape}; the policy's are {self.weights.shape}")
        self.weights = weights
        set_normalization_state(self, state)

    # -------------------------------------------------------- policy files
    def file_state(self) -> dict:
        """This policy's part of a policy file (:mod:`memgps.policies.files`)."""
        return {
            "kind": "linear",
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "memory_dim": self.memory_dim,
            "obs_std_floor": self.obs_std_floor,
            "initial_variance": self.initial_variance.copy(),
            **self.state_dict(),
        }

    @classmethod
    def from_file_state(cls, state: dict) -> LinearGaussianPolicy:
        policy = cls(int(state["obs_dim"]), int(state["action_dim"]), int(state["memory_dim"]),
                     np.array(state["initial_variance"], dtype=np.float64), float(state["obs_std_floor"]))
        policy.load_state_dict(state)
        return policy
