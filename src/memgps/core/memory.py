r"""Memory states: the augmented system of Zhang et al. (2016).

A physical system with state ``x`` (``dX``), observation ``o`` (``dO``) and
action ``u`` (``dU``) gets ``dH`` memory states ``h`` that the policy reads and
writes through memory actions ``a``:

.. math::
    \tilde x = [x; h], \quad \tilde o = [o; h], \quad \tilde u = [u; a], \qquad
    h_{t+1} \sim \mathcal N(h_t + a_t, \sigma^2 I), \ \sigma^2 = 10^{-6}.

The memory dynamics are known, so only the physical dynamics are fitted; the
augmented model, in column order ``[x, h, u, a]``, is

.. math::
    \tilde F = \begin{bmatrix} F_x & 0 & F_u & 0 \\ 0 & I & 0 & I \end{bmatrix}, \quad
    \tilde f = \begin{bmatrix} f \\ 0 \end{bmatrix}, \quad
    \tilde\Sigma = \mathrm{blockdiag}(\Sigma, \sigma^2 I).

``h_0 = 0`` (the paper does not say; zero is the natural choice), with
variance ``sigma^2``. With ``dH = 0`` every function here is the identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memgps.core.costs import QuadraticCost
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController

MEMORY_NOISE = 1e-6


@dataclass(frozen=True)
class MemoryLayout:
    """Index bookkeeping for a system augmented with ``memory_dim`` memory states.

    Attributes:
        state_dim: physical ``dX``.
        obs_dim: physical ``dO``.
        action_dim: physical ``dU``.
        memory_dim: ``dH`` (0 for no memory).
        memory_noise: ``sigma^2``, the variance of the memory transition
            ``h' = h + a + N(0, sigma^2 I)`` (and of ``h_0``).
    """

    state_dim: int
    obs_dim: int
    action_dim: int
    memory_dim: int
    memory_noise: float = MEMORY_NOISE

    def __post_init__(self) -> None:
        for name in ("state_dim", "obs_dim", "action_dim", "memory_dim"):
            if getattr(self, name) < 0:
                raise ValueError(f"MemoryLayout.{name} must be >= 0; got {getattr(self, name)}")
        if not (self.memory_noise > 0 and np.isfinite(self.memory_noise)):
            raise ValueError(f"MemoryLayout.memory_noise must be finite and > 0; got {self.memory_noise}")

    # Augmented sizes.
    @property
    def aug_state_dim(self) -> int:
        return self.state_dim + self.memory_dim

    @property
    def aug_obs_dim(self) -> int:
        return self.obs_dim + self.memory_dim

    @property
    def aug_action_dim(self) -> int:
        return self.action_dim + self.memory_dim

    # Slices into the augmented vectors.
    @property
    def x(self) -> slice:
        return slice(0, self.state_dim)

    @property
    def h(self) -> slice:
        return slice(self.state_dim, self.aug_state_dim)

    @property
    def u(self) -> slice:
        return slice(0, self.action_dim)

    @property
    def a(self) -> slice:
        return slice(self.action_dim, self.aug_action_dim)

    def y_physical_index(self) -> np.ndarray:
        """Positions of ``[x, u]`` inside the augmented ``y = [x, h, u, a]``."""
        dXa = self.aug_state_dim
        return np.concatenate([np.arange(self.state_dim), dXa + np.arange(self.action_dim)])

    # Packing.
    def augment(self, physical: np.ndarray, memory: np.ndarray) -> np.ndarray:
        """``[physical; memory]`` along the last axis."""
        return np.concatenate([physical, memory], axis=-1)

    def split_actions(self, aug_actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[u; a] -> (u, a)`` along the last axis."""
        return aug_actions[..., self.u], aug_actions[..., self.a]


def memory_rollout(H0: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Memory trajectory ``h_{t+1} = h_t + a_t`` (noise-free): ``(N, dH), (N, T, dH) -> (N, T, dH)``."""
    H = np.empty_like(A)
    H[:, 0] = H0
    H[:, 1:] = H0[:, None] + np.cumsum(A[:, :-1], axis=1)
    return H


def augment_dynamics(
    dynamics: LinearGaussianDynamics, layout: MemoryLayout, memory_noise: float | None = None
) -> LinearGaussianDynamics:
    """Insert the known memory dynamics into fitted physical dynamics.

    Args:
        dynamics: physical model, ``Fm (..., T, dX, dX+dU)``.
        layout: the augmentation.
        memory_noise: ``sigma^2``, the memory transition variance and the
            initial memory variance (``None``: the layout's).

    Returns:
        The augmented model, ``Fm (..., T, dX+dH, dX+dH+dU+dH)``, column order
        ``[x, h, u, a]``.
    """
    dX, dU, dH = layout.state_dim, layout.action_dim, layout.memory_dim
    if dynamics.dX != dX or dynamics.dU != dU:
        raise ValueError(
            f"dynamics are for dX={dynamics.dX}, dU={dynamics.dU}; the layout says dX={dX}, dU={dU}"
        )
    if dH == 0:
        return dynamics
    if memory_noise is None:
        memory_noise = layout.memory_noise
    lead, T = dynamics.Fm.shape[:-3], dynamics.T
    dXa, dUa = dX + dH, dU + dH
    Fm = np.zeros(lead + (T, dXa, dXa + dUa))
    Fm[..., :dX, :dX] = dynamics.Fm[..., :dX]
    Fm[..., :dX, dXa : dXa + dU] = dynamics.Fm[..., dX:]
    eye = np.eye(dH)
    Fm[..., dX:, dX:dXa] = eye
    Fm[..., dX:, dXa + dU :] = eye
    Fm[..., -1, :, :] = 0.0  # slot T-1 is never used
    fv = np.zeros(lead + (T, dXa))
    fv[..., :dX] = dynamics.fv
    covar = np.zeros(lead + (T, dXa, dXa))
    covar[..., :dX, :dX] = dynamics.covar
    covar[..., :-1, dX:, dX:] = memory_noise * eye
    x0_mean = np.zeros(lead + (dXa,))
    x0_mean[..., :dX] = dynamics.x0_mean
    x0_covar = np.zeros(lead + (dXa, dXa))
    x0_covar[..., :dX, :dX] = dynamics.x0_covar
    x0_covar[..., dX:, dX:] = memory_noise * eye
    return LinearGaussianDynamics(Fm, fv, covar, x0_mean, x0_covar)


def condition_codes(num_conditions: int, memory_dim: int, scale: float) -> np.ndarray:
    """Distinct memory codes ``(M, dH)``, one per condition: the first
    ``min(M, dH)`` conditions get ``scale`` times the unit vectors ``e_m``
    centred on their mean (pairwise ``scale * sqrt(2)`` apart, mean zero);
    conditions beyond ``dH`` get zeros. ``scale = 0`` gives zeros."""
    codes = np.zeros((num_conditions, memory_dim))
    n = min(num_conditions, memory_dim)
    codes[np.arange(n), np.arange(n)] = 1.0
    codes[:n] -= codes[:n].mean(axis=0)
    return scale * codes


def observation_codes(first_observations: np.ndarray, memory_dim: int, scale: float) -> np.ndarray:
    """Memory codes ``(M, dH)`` that are a linear function of what each
    condition shows at step 0, for conditions drawn from a continuum.

    ``first_observations (M, dO)`` are the conditions' step-0 observations.
    Every dimension that varies over the conditions is standardized, and the
    codes are the conditions' coordinates on the ``min(dH, rank)`` principal
    axes of the standardized observations (zeros beyond), rescaled to a
    root-mean-square norm of ``scale``. Conditions that look alike at step 0
    get nearby codes, so a policy that writes them interpolates between
    training conditions; :func:`condition_codes` gives every condition its
    own axis instead, and conditions beyond ``dH`` none. Dimensions that do
    not vary, and ``scale = 0``, give zeros.
    """
    obs = np.asarray(first_observations, dtype=float)
    if obs.ndim != 2:
        raise ValueError(f"first_observations must be (M, dO); got shape {obs.shape}")
    codes = np.zeros((obs.shape[0], memory_dim))
    centred = obs - obs.mean(axis=0)
    spread = centred.std(axis=0)
    varies = spread > 1e-9 * max(1.0, float(np.abs(obs).max(initial=0.0)))
    if scale == 0.0 or memory_dim == 0 or not varies.any():
        return codes
    left, singular, _ = np.linalg.svd(centred[:, varies] / spread[varies], full_matrices=False)
    n = min(memory_dim, int(np.sum(singular > 1e-9 * singular[0])))
    codes[:, :n] = left[:, :n] * singular[:n]
    return scale * codes / np.sqrt(np.mean(np.sum(codes**2, axis=1)))


def pad_controller(
    controller: LinearGaussianController, layout: MemoryLayout, memory_action_var: float
) -> LinearGaussianController:
    """Extend a physical controller to the augmented system.

    ``K~ = blockdiag(K, 0)``, ``k~ = [k; 0]``, ``Sigma~ = blockdiag(Sigma, memory_action_var I)``:
    the physical part is unchanged and the memory actions start as pure noise.
    """
    dX, dU, dH = layout.state_dim, layout.action_dim, layout.memory_dim
    if controller.dX != dX or controller.dU != dU:
        raise ValueError(
            f"controller is for dX={controller.dX}, dU={controller.dU}; the layout says dX={dX}, dU={dU}"
        )
    if dH == 0:
        return controller
    if memory_action_var <= 0:
        raise ValueError(f"memory_action_var must be > 0; got {memory_action_var}")
    lead, T = controller.K.shape[:-3], controller.T
    dXa, dUa = dX + dH, dU + dH
    K = np.zeros(lead + (T, dUa, dXa))
    K[..., :dU, :dX] = controller.K
    k = np.zeros(lead + (T, dUa))
    k[..., :dU] = controller.k

    def block(a: np.ndarray, fill: float) -> np.ndarray:
        out = np.zeros(lead + (T, dUa, dUa))
        out[..., :dU, :dU] = a
        out[..., dU:, dU:] = fill * np.eye(dH)
        return out

    return LinearGaussianController(
        K,
        k,
        block(controller.covar, memory_action_var),
        block(controller.chol, np.sqrt(memory_action_var)),
        block(controller.precision, 1.0 / memory_action_var),
    )


def augment_cost(
    cost: QuadraticCost, layout: MemoryLayout, memory_action_weight: float = 0.0
) -> QuadraticCost:
    """Embed a physical quadratic cost in the augmented ``y = [x, h, u, a]``.

    Memory states cost nothing; memory actions get ``0.5 * w |a|^2`` with
    ``w = memory_action_weight``, which keeps ``Q_aa`` positive definite when
    the policy term is weak.
    """
    dH = layout.memory_dim
    if dH == 0:
        return cost
    idx = layout.y_physical_index()
    lead = cost.C.shape[:-2]
    Da = layout.aug_state_dim + layout.aug_action_dim
    C = np.zeros(lead + (Da, Da))
    C[..., idx[:, None], idx[None, :]] = cost.C
    a_idx = layout.aug_state_dim + layout.action_dim + np.arange(dH)
    C[..., a_idx, a_idx] += memory_action_weight
    cv = np.zeros(lead + (Da,))
    cv[..., idx] = cost.cv
    return QuadraticCost(cc=cost.cc, cv=cv, C=C, sample_costs=cost.sample_costs)
