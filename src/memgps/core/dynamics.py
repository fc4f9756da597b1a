r"""Time-varying linear-Gaussian dynamics, fitted by regression with a GMM prior.

Model (``y = [x; u]``):

.. math::
    x_{t+1} \sim \mathcal N(F_t y_t + f_t,\ \Sigma^{dyn}_t), \qquad
    x_0 \sim \mathcal N(\mu_0, \Sigma_0).

Arrays (leading batch dimensions ``...`` allowed): ``Fm (..., T, dX, dX+dU)``,
``fv (..., T, dX)``, ``covar (..., T, dX, dX)``; slot ``T-1`` is never used
(the last action is not applied) and is zero.

**Fit at step t** from the ``N`` samples' points ``z = [x_t; u_t; x_{t+1}]``
(dimension ``D = 2 dX + dU``), with empirical mean ``m`` and covariance ``S``
(divided by ``N``), and a normal-inverse-Wishart prior with mean ``mu0``,
covariance ``Phi0`` and strength ``kappa`` (pseudo-samples):

.. math::
    \hat\Sigma = \frac{N S + \kappa \Phi_0 + \frac{N\kappa}{N+\kappa}(m-\mu_0)(m-\mu_0)^\top}{N+\kappa},

then condition the joint Gaussian ``N(m, Sigma_hat)`` on ``y``:
``F = Sigma_{x'y} (Sigma_yy + r I)^{-1}``, ``f = m_{x'} - F m_y``,
``Sigma_dyn = Sigma_{x'x'} - F (Sigma_yy + r I) F^T`` (``r`` = regularization).
The mean stays the empirical one; the prior only shapes the covariance. All
``T-1`` steps are solved at once.

**GMM prior** (:class:`GMMPrior`, :class:`DynamicsPriorGMM`): a Gaussian
mixture fitted (with warm starts) to the points of the last few trajectories;
at step ``t`` the cluster weights are the responsibilities of the current
samples' points averaged over samples, and ``(mu0, Phi0)`` are the re-weighted
mixture's moments.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from memgps.core.gmm import GaussianMixture, fit_gmm, num_clusters_for
from memgps.core.state import generator_state, optional, set_generator_state


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def check_finite(name: str, array: np.ndarray) -> None:
    """Raise a ``ValueError`` naming ``name`` and the first bad index."""
    a = np.asarray(array)
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"{name} has non-finite entries (first at index {bad}, shape {a.shape})")


@dataclass(frozen=True)
class LinearGaussianDynamics:
    """``x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, covar_t)`` and ``x_0 ~ N(x0_mean, x0_covar)``.

    Attributes:
        Fm: ``(..., T, dX, dX+dU)``; fv: ``(..., T, dX)``; covar: ``(..., T, dX, dX)``.
        x0_mean: ``(..., dX)``; x0_covar: ``(..., dX, dX)``.
    """

    Fm: np.ndarray
    fv: np.ndarray
    covar: np.ndarray
    x0_mean: np.ndarray
    x0_covar: np.ndarray

    @property
    def T(self) -> int:
        return self.Fm.shape[-3]

    @property
    def dX(self) -> int:
        return self.Fm.shape[-2]

    @property
    def dU(self) -> int:
        return self.Fm.shape[-1] - self.Fm.shape[-2]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.Fm.shape[:-3]

    def __getitem__(self, index) -> LinearGaussianDynamics:
        return LinearGaussianDynamics(
            self.Fm[index], self.fv[index], self.covar[index], self.x0_mean[index], self.x0_covar[index]
        )

    @staticmethod
    def stack(models: list[LinearGaussianDynamics]) -> LinearGaussianDynamics:
        return LinearGaussianDynamics(
            *(np.stack([getattr(m, f) for m in models]) for f in ("Fm", "fv", "covar", "x0_mean", "x0_covar"))
        )

    def check_finite(self, name: str = "dynamics") -> None:
        for f in ("Fm", "fv", "covar", "x0_mean", "x0_covar"):
            check_finite(f"{name}.{f}", getattr(self, f))


@dataclass(frozen=True)
class NIWPrior:
    """A normal-inverse-Wishart prior per step, in moment form.

    Attributes:
        mean: ``(..., D)`` prior mean ``mu0``.
        covar: ``(..., D, D)`` prior covariance ``Phi0``.
        strength: ``kappa``, its weight in pseudo-samples.
    """

    mean: np.ndarray
    covar: np.ndarray
    strength: float = 1.0


# --------------------------------------------------------------------------- #
# Gaussian algebra, batched
# --------------------------------------------------------------------------- #
def map_covariance(points: np.ndarray, prior: NIWPrior | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Empirical mean and the NIW MAP covariance of ``points``.

    Args:
        points: ``(..., N, D)``, weights ``1/N``.
        prior: ``mean (..., D)``, ``covar (..., D, D)``; ``None`` gives the
            plain empirical covariance.

    Returns:
        ``mean (..., D)``, ``covar (..., D, D)``.
    """
    N = points.shape[-2]
    mean = points.mean(axis=-2)
    centered = points - mean[..., None, :]
    S = np.swapaxes(centered, -1, -2) @ centered / N
    if prior is None:
        return mean, _sym(S)
    kappa = float(prior.strength)
    diff = mean - prior.mean
    outer = diff[..., :, None] * diff[..., None, :]
    covar = (N * S + kappa * prior.covar + (N * kappa / (N + kappa)) * outer) / (N + kappa)
    return mean, _sym(covar)


def condition_gaussian(
    mean: np.ndarray, covar: np.ndarray, n_in: int, regularization: float | np.ndarray = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Condition ``N(mean, covar)`` over ``[a (n_in); b]`` on ``a``.

    Returns ``A (..., n_out, n_in)``, ``c (..., n_out)`` and ``S (..., n_out, n_out)``
    such that ``b | a ~ N(A a + c, S)``. ``regularization`` (a scalar or an
    ``(n_in,)`` vector) is added to the diagonal of ``covar[a, a]``.
    """
    Saa = covar[..., :n_in, :n_in] + np.diag(np.broadcast_to(regularization, (n_in,)))
    Sab = covar[..., :n_in, n_in:]
    A = np.swapaxes(np.linalg.solve(Saa, Sab), -1, -2)
    c = mean[..., n_in:] - np.einsum("...ij,...j->...i", A, mean[..., :n_in])
    S = covar[..., n_in:, n_in:] - A @ Saa @ np.swapaxes(A, -1, -2)
    return A, c, _sym(S)


# --------------------------------------------------------------------------- #
# Fitting
# --------------------------------------------------------------------------- #
def indefinite(covar: np.ndarray, vectors: bool = False):
    """Which matrices of ``covar (..., n, n)`` (symmetric, finite) fail
    ``lambda_min >= -1e-8 max |lambda|``: None when none does, else
    ``(bad, eig, vec)``, ``bad (..., n)`` marking the failing eigenvalues
    ``eig`` (``vec`` their eigenvectors with ``vectors``, else None).

    The test is run first as a Cholesky factorization of ``covar + 1e-8 d I``,
    ``d`` the largest diagonal entry: ``d`` is at most the largest
    eigenvalue, so a factorization that succeeds proves the test passes
    (both read the lower triangle); only when it fails are the eigenvalues
    computed, which is several times slower.
    """
    n = covar.shape[-1]
    largest = np.diagonal(covar, axis1=-2, axis2=-1).max(axis=-1)
    jitter = 1e-8 * np.maximum(largest, 1e-290)  # a normal float for all-zero matrices
    try:
        np.linalg.cholesky(covar + jitter[..., None, None] * np.eye(n))
        return None
    except np.linalg.LinAlgError:
        pass
    eig, vec = np.linalg.eigh(covar) if vectors else (np.linalg.eigvalsh(covar), None)
    scale = np.maximum(np.abs(eig).max(axis=-1, keepdims=True), 1e-300)
    bad = eig < -1e-8 * scale
    return (bad, eig, vec) if bad.any() else None


def clip_indefinite(covar: np.ndarray) -> np.ndarray:
    """``covar (..., n, n)`` with the matrices that roundoff made
    :func:`indefinite` (what the LQR's input check refuses) replaced by
    their eigenvalues clipped at zero; the others returned untouched, bit for bit.

    A residual covariance ``S_bb - A S_aa A^T`` of nearly deterministic
    dynamics is a difference of two close matrices, and can come out slightly
    indefinite when ``S_aa`` is ill-conditioned.
    """
    found = indefinite(covar, vectors=True)
    if found is None:
        return covar
    bad_eig, eig, vec = found
    bad = bad_eig.any(axis=-1)
    out = covar.copy()
    out[bad] = _sym(np.einsum("...ij,...j,...kj->...ik", vec[bad], np.maximum(eig[bad], 0.0), vec[bad]))
    return out


def transition_points(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Points ``[x_t; u_t; x_{t+1}]`` for ``t < T-1``: ``(N, T, dX), (N, T, dU) -> (N, T-1, 2dX+dU)``."""
    return np.concatenate([X[:, :-1], U[:, :-1], X[:, 1:]], axis=-1)


def initial_state_distribution(X0: np.ndarray, min_var: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``x0 ~ N(mean, diag(max(var, min_var)))`` from the samples' first states ``(N, dX)``."""
    return X0.mean(axis=0), np.diag(np.maximum(X0.var(axis=0), min_var))


def fit_dynamics(
    X: np.ndarray,
    U: np.ndarray,
    prior: NIWPrior | None = None,
    *,
    regularization: float = 1e-6,
    initial_state_var: float = 1e-6,
) -> LinearGaussianDynamics:
    """Fit time-varying linear-Gaussian dynamics to ``N`` trajectories.

    Args:
        X: ``(N, T, dX)`` states; U: ``(N, T, dU)`` actions; ``N >= 2``.
        prior: per-step prior over ``[x_t; u_t; x_{t+1}]`` with ``mean (T-1, D)``
            and ``covar (T-1, D, D)``, or ``None`` for plain regression.
        regularization: ridge on the ``[x; u]`` block before conditioning.
        initial_state_var: floor on the initial-state variance.

    Returns:
        The :class:`LinearGaussianDynamics` (slot ``T-1`` zero).
    """
    X = np.asarray(X, float)
    U = np.asarray(U, float)
    if X.ndim != 3 or U.ndim != 3 or X.shape[:2] != U.shape[:2]:
        raise ValueError(f"X must be (N, T, dX) and U (N, T, dU) with equal N, T; got {X.shape}, {U.shape}")
    N, T, dX = X.shape
    dU = U.shape[-1]
    if N < 2:
        raise ValueError(f"fit_dynamics needs at least 2 samples; got N={N}")
    if T < 2:
        raise ValueError(f"fit_dynamics needs at least 2 time steps; got T={T}")
    check_finite("X", X)
    check_finite("U", U)
    if not (np.isfinite(regularization) and regularization >= 0):
        raise ValueError(f"regularization must be finite and >= 0; got {regularization}")
    if not (np.isfinite(initial_state_var) and initial_state_var > 0):
        raise ValueError(f"initial_state_var must be finite and > 0; got {initial_state_var}")
    Z = np.swapaxes(transition_points(X, U), 0, 1)  # (T-1, N, D)
    mean, covar = map_covariance(Z, prior)
    try:
        F, f, S = condition_gaussian(mean, covar, dX + dU, regularization)
    except np.linalg.LinAlgError:
        F = None
    if F is None or not (np.all(np.isfinite(F)) and np.all(np.isfinite(S))):
        # Without a prior, samples that agree at some step make the [x; u]
        # covariance singular there; only the ridge can make it invertible.
        raise ValueError(
            f"the covariance of [x_t; u_t] is singular (regularization={regularization}, "
            f"{'with' if prior is not None else 'without'} a prior): the {N} samples do not vary "
            "enough to fit dynamics; use regularization > 0 (e.g. 1e-6) or a prior"
        )
    Fm = np.zeros((T, dX, dX + dU))
    fv = np.zeros((T, dX))
    dyn_covar = np.zeros((T, dX, dX))
    Fm[:-1], fv[:-1], dyn_covar[:-1] = F, f, clip_indefinite(S)
    x0_mean, x0_covar = initial_state_distribution(X[:, 0], initial_state_var)
    return LinearGaussianDynamics(Fm, fv, dyn_covar, x0_mean, x0_covar)


# --------------------------------------------------------------------------- #
# GMM priors
# --------------------------------------------------------------------------- #
@dataclass
class GMMPrior:
    """A Gaussian mixture over points, queried as a per-step NIW prior.

    Attributes:
        min_samples_per_cluster: points per cluster when choosing ``K``.
        max_clusters: upper bound on ``K``.
        strength: prior weight in pseudo-samples (``kappa``).
        seed: seeds the k-means++ initialization.
        max_em_iterations, em_tol: EM stopping rule (see :func:`fit_gmm`).
    """

    min_samples_per_cluster: int = 40
    max_clusters: int = 20
    strength: float = 1.0
    seed: int = 0
    max_em_iterations: int = 100
    em_tol: float = 1e-2
    gmm: GaussianMixture | None = field(default=None, init=False)
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.min_samples_per_cluster < 1:
            raise ValueError(f"min_samples_per_cluster must be >= 1; got {self.min_samples_per_cluster}")
        if self.max_clusters < 1:
            raise ValueError(f"max_clusters must be >= 1; got {self.max_clusters}")
        if self.strength <= 0:
            raise ValueError(f"strength must be > 0; got {self.strength}")
        self._rng = np.random.default_rng(self.seed)

    def fit(self, points: np.ndarray) -> GaussianMixture:
        """(Re)fit the mixture to ``points`` (``(n, D)``), warm-starting from the
        previous fit when the cluster count is unchanged."""
        K = num_clusters_for(points.shape[0], self.min_samples_per_cluster, self.max_clusters)
        self.gmm = fit_gmm(
            points, K, self._rng, self.gmm, max_iterations=self.max_em_iterations, tol=self.em_tol
        )
        return self.gmm

    def state_dict(self) -> dict:
        """The fitted mixture (the next fit's warm start) and the generator."""
        return {
            "mixture": optional(self.gmm, GaussianMixture.state_dict),
            "rng": generator_state(self._rng),
        }

    def load_state_dict(self, state: dict) -> None:
        self.gmm = optional(state["mixture"], GaussianMixture.from_state_dict)
        set_generator_state(self._rng, state["rng"])

    def query(self, points: np.ndarray) -> NIWPrior:
        """The prior at each step, from that step's points ``(..., N, D)``.

        Returns a :class:`NIWPrior` with ``mean (..., D)``, ``covar (..., D, D)``.
        """
        if self.gmm is None:
            raise RuntimeError("GMMPrior.query() called before fit()")
        lead, (N, D) = points.shape[:-2], points.shape[-2:]
        resp = self.gmm.responsibilities(points.reshape(-1, D)).reshape(lead + (N, -1))
        weights = resp.mean(axis=-2)
        mean, covar = self.gmm.moments(weights)
        return NIWPrior(mean=mean, covar=covar, strength=self.strength)


@dataclass
class DynamicsPriorGMM:
    """GMM prior for :func:`fit_dynamics` over the last ``max_trajectories``
    trajectories' transition points ``[x_t; u_t; x_{t+1}]``.

    Attributes:
        max_trajectories: how many trajectories the buffer keeps.
        gmm: the mixture settings (``min_samples_per_cluster``, ``max_clusters``,
            ``strength``, EM stopping rule).
    """

    max_trajectories: int = 20
    gmm: GMMPrior = field(default_factory=GMMPrior)
    _buffer: np.ndarray | None = field(default=None, init=False, repr=False)

    def update(self, X: np.ndarray, U: np.ndarray) -> None:
        """Add trajectories ``(N, T, dX), (N, T, dU)`` and refit the mixture."""
        check_finite("X", X)
        check_finite("U", U)
        pts = transition_points(np.asarray(X, float), np.asarray(U, float))
        self._buffer = pts if self._buffer is None else np.concatenate([self._buffer, pts])
        self._buffer = self._buffer[-self.max_trajectories :]
        self.gmm.fit(self._buffer.reshape(-1, self._buffer.shape[-1]))

    def state_dict(self) -> dict:
        """The trajectory buffer and the mixture fitted to it."""
        return {"buffer": optional(self._buffer), "gmm": self.gmm.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self._buffer = optional(state["buffer"], lambda b: np.array(b, dtype=float))
        self.gmm.load_state_dict(state["gmm"])

    @property
    def num_trajectories(self) -> int:
        return 0 if self._buffer is None else self._buffer.shape[0]

    def prior(self, X: np.ndarray, U: np.ndarray) -> NIWPrior:
        """The per-step prior queried at the samples ``X, U`` (``mean (T-1, D)``)."""
        return self.gmm.query(np.swapaxes(transition_points(X, U), 0, 1))

    def fit(self, X: np.ndarray, U: np.ndarray, **kwargs) -> LinearGaussianDynamics:
        """:func:`fit_dynamics` with this prior queried at ``X, U``."""
        return fit_dynamics(X, U, self.prior(X, U), **kwargs)
