r"""Full-covariance Gaussian mixtures fitted by EM, with warm starts.

Model: :math:`p(z) = \sum_k w_k\, \mathcal N(z \mid \mu_k, \Sigma_k)` over
points ``Z`` of shape ``(N, D)``.

* **E-step.** ``log N(z | mu_k, Sigma_k)`` through the Cholesky factor:
  ``log|Sigma| = 2 sum log diag L`` and the Mahalanobis term
  ``|L^{-1} (z - mu_k)|^2``. The projection runs in float32, per cluster on the
  points centred at that cluster's mean, so that the large entries of
  ``L^{-1}`` (up to ``reg^{-1/2}`` along degenerate directions) multiply small
  numbers: the relative error of a Mahalanobis term is ~1e-6, far below what
  responsibilities can tell apart. Responsibilities use log-sum-exp.
* **M-step** (float64). Each cluster's mean and covariance are computed on the
  points whose responsibility exceeds ``1e-8``: responsibilities are nearly
  one-hot, so this is 5-10 times less work, and the mass left out is below
  ``N 1e-8`` points, a relative error under ``1e-6``.
* **Stopping.** EM stops when the total log-likelihood improves by less than
  ``tol * |ll|``, or decreases, or after ``max_iterations``. (The reference
  implementation's test ``|ll - ll_prev| < tol * ll_prev`` never passes for a
  negative log-likelihood, so its EM always ran 100 iterations, most of its
  run time.)
* **Starts.** A warm start reuses the previous mixture when the number of
  clusters is unchanged; otherwise clusters are seeded by k-means++ on
  standardized points (deterministic for a given generator), then one hard
  assignment. A cluster whose mass falls below ``1e-4 / K`` is re-seeded at a
  random point with the data covariance instead of collapsing.

``moments(weights)`` gives the mean and covariance of a re-weighted mixture,
which is how the GMM serves as a prior (:mod:`memgps.core.dynamics`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from memgps.core.state import value_state

LOG_2PI = np.log(2.0 * np.pi)
RESPONSIBILITY_FLOOR = 1e-8


@dataclass(frozen=True)
class GaussianMixture:
    """A fitted mixture.

    Attributes:
        weights: ``(K,)`` masses, summing to 1.
        means: ``(K, D)``.
        covars: ``(K, D, D)``.
        chol: ``(K, D, D)`` lower Cholesky factors of ``covars``.
        num_points: points the mixture was fitted to.
        iterations: EM iterations of the last fit.
    """

    weights: np.ndarray
    means: np.ndarray
    covars: np.ndarray
    chol: np.ndarray
    num_points: int
    iterations: int = 0

    @property
    def num_clusters(self) -> int:
        return self.weights.shape[0]

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    def log_joint(self, Z: np.ndarray) -> np.ndarray:
        """``log w_k + log N(z | mu_k, Sigma_k)`` for each point: ``(N, D) -> (N, K)``."""
        return _log_joint(np.asarray(Z, dtype=float), self.weights, self.means, self.chol)

    def responsibilities(self, Z: np.ndarray) -> np.ndarray:
        """Posterior cluster probabilities ``(N, K)``."""
        lj = self.log_joint(Z)
        return np.exp(lj - _logsumexp_rows(lj))

    def log_likelihood(self, Z: np.ndarray) -> float:
        return float(np.sum(_logsumexp_rows(self.log_joint(Z))))

    def state_dict(self) -> dict:
        """The mixture as a state tree (see :mod:`memgps.core.state`)."""
        return value_state(self)

    @classmethod
    def from_state_dict(cls, state: dict) -> GaussianMixture:
        return cls(
            weights=np.array(state["weights"], dtype=float),
            means=np.array(state["means"], dtype=float),
            covars=np.array(state["covars"], dtype=float),
            chol=np.array(state["chol"], dtype=float),
            num_points=int(state["num_points"]),
            iterations=int(state["iterations"]),
        )

    def moments(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of the mixture re-weighted by ``weights``.

        Args:
            weights: ``(..., K)``, each row summing to 1.

        Returns:
            ``mu0 (..., D)`` and ``Phi0 (..., D, D)`` with
            ``mu0 = sum_k w_k mu_k`` and
            ``Phi0 = sum_k w_k [Sigma_k + (mu_k - mu0)(mu_k - mu0)^T]``.
        """
        mu0 = weights @ self.means
        second = self.covars + self.means[:, :, None] * self.means[:, None, :]
        K, D = self.means.shape
        flat = weights.reshape(-1, K) @ second.reshape(K, D * D)
        Phi0 = flat.reshape(weights.shape[:-1] + (D, D)) - mu0[..., :, None] * mu0[..., None, :]
        return mu0, 0.5 * (Phi0 + np.swapaxes(Phi0, -1, -2))


def _log_joint(Z: np.ndarray, weights: np.ndarray, means: np.ndarray, chol: np.ndarray) -> np.ndarray:
    K, D = means.shape
    N = Z.shape[0]
    Z32 = Z.astype(np.float32)
    means32 = means.astype(np.float32)
    # One buffer each for the centred points and their projection, reused
    # across clusters.
    centered = np.empty((N, D), dtype=np.float32)
    proj = np.empty((N, D), dtype=np.float32)
    maha = np.empty((N, K), dtype=np.float32)
    for k in range(K):
        Linv = lapack.dtrtri(chol[k], lower=1)[0].astype(np.float32)
        np.subtract(Z32, means32[k], out=centered)
        np.matmul(centered, Linv.T, out=proj)
        np.einsum("nd,nd->n", proj, proj, out=maha[:, k])
    logdet = 2.0 * np.sum(np.log(np.diagonal(chol, axis1=1, axis2=2)), axis=1)
    with np.errstate(divide="ignore"):
        logw = np.log(weights)
    return logw[None] - 0.5 * (D * LOG_2PI + logdet[None] + maha)


def _logsumexp_rows(a: np.ndarray) -> np.ndarray:
    """``log sum_k exp(a_nk)`` as an ``(N, 1)`` column; an all ``-inf`` row gives ``-inf``."""
    m = np.max(a, axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return m + np.log(np.sum(np.exp(a - m), axis=1, keepdims=True))


def _kmeans_pp_seeds(Z: np.ndarray, K: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Indices of ``K`` seeds chosen by k-means++ on standardized points."""
    std = Z.std(axis=0)
    Zs = (Z - Z.mean(axis=0)) / np.where(std > 0, std, 1.0)
    N = Zs.shape[0]
    seeds = [int(rng.integers(N))]
    d2 = np.sum((Zs - Zs[seeds[0]]) ** 2, axis=1)
    for _ in range(1, K):
        total = d2.sum()
        idx = int(rng.integers(N)) if total <= 0 else int(rng.choice(N, p=d2 / total))
        seeds.append(idx)
        d2 = np.minimum(d2, np.sum((Zs - Zs[idx]) ** 2, axis=1))
    return np.asarray(seeds), Zs


def _m_step(
    Z: np.ndarray, R: np.ndarray, reg: float, data_covar: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weights, means, covariances and Cholesky factors from responsibilities ``R (N, K)``."""
    N, D = Z.shape
    K = R.shape[1]
    Nk = R.sum(axis=0)
    weights = Nk / Nk.sum()
    dead = weights < 1e-4 / K
    means = np.empty((K, D))
    covars = np.empty((K, D, D))
    eye = np.eye(D)
    RT = np.ascontiguousarray(R.T)  # a cluster's responsibilities contiguous
    for k in range(K):
        if dead[k]:
            # Re-seed a collapsed cluster at a random point with the data covariance.
            means[k] = Z[rng.integers(N)]
            covars[k] = data_covar
            continue
        idx = np.flatnonzero(RT[k] > RESPONSIBILITY_FLOOR)
        r = RT[k, idx]
        Zk = Z[idx]
        mu = r @ Zk / r.sum()
        centered = Zk - mu
        covars[k] = (centered * r[:, None]).T @ centered / r.sum()
        means[k] = mu
    if np.any(dead):
        weights = np.where(dead, 1.0 / K, weights)
        weights = weights / weights.sum()
    covars = 0.5 * (covars + np.swapaxes(covars, 1, 2)) + reg * eye
    return weights, means, covars, _safe_cholesky(covars, reg)


def _safe_cholesky(covars: np.ndarray, reg: float) -> np.ndarray:
    """Cholesky factors, adding diagonal jitter to any factor that fails."""
    try:
        return np.linalg.cholesky(covars)
    except np.linalg.LinAlgError:
        D = covars.shape[-1]
        out = np.empty_like(covars)
        for i, c in enumerate(covars):
            jitter = max(reg, 1e-12)
            while True:
                try:
                    out[i] = np.linalg.cholesky(c + jitter * np.eye(D))
                    break
                except np.linalg.LinAlgError:
                    jitter *= 10.0
                    if jitter > 1e6 * (np.trace(c) / D + 1.0):
                        raise
        return out


def fit_gmm(
    Z: np.ndarray,
    num_clusters: int,
    rng: np.random.Generator,
    warm_start: GaussianMixture | None = None,
    *,
    max_iterations: int = 100,
    tol: float = 1e-3,
    reg: float = 1e-6,
) -> GaussianMixture:
    """Fit a ``num_clusters``-component full-covariance mixture to ``Z`` by EM.

    Args:
        Z: ``(N, D)`` points (finite).
        num_clusters: ``K``.
        rng: generator for seeding (used only without a usable warm start, or
            to re-seed collapsed clusters).
        warm_start: a previous mixture with ``K`` clusters and dimension ``D``
            to start from; otherwise k-means++ seeding.
        max_iterations: EM iterations at most.
        tol: relative log-likelihood improvement below which EM stops.
        reg: added to each covariance's diagonal.

    Returns:
        The fitted :class:`GaussianMixture` (``iterations`` says how many EM
        iterations ran).
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2 or Z.shape[0] < 1 or Z.shape[1] < 1:
        raise ValueError(f"Z must be (N, D) with at least one point and one dimension; got shape {Z.shape}")
    if not (np.isfinite(reg) and reg >= 0):
        # A negative ridge would make the covariances indefinite.
        raise ValueError(f"reg must be finite and >= 0; got {reg}")
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be finite and >= 0; got {tol}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be >= 1; got {max_iterations}")
    if not np.all(np.isfinite(Z)):
        bad = np.argwhere(~np.isfinite(Z))[0]
        raise ValueError(f"Z has non-finite entries (first at point {bad[0]}, dimension {bad[1]})")
    N, D = Z.shape
    K = int(num_clusters)
    if K < 1:
        raise ValueError(f"num_clusters must be >= 1; got {K}")
    center = Z.mean(axis=0)
    Zc = Z - center
    data_covar = Zc.T @ Zc / N + reg * np.eye(D)

    if warm_start is not None and warm_start.num_clusters == K and warm_start.dim == D:
        weights, means, covars, chol = warm_start.weights, warm_start.means, warm_start.covars, warm_start.chol
    else:
        K = min(K, N)
        seeds, Zs = _kmeans_pp_seeds(Z, K, rng)
        d2 = np.sum((Zs[:, None, :] - Zs[seeds][None]) ** 2, axis=2)
        R = np.zeros((N, K))
        R[np.arange(N), np.argmin(d2, axis=1)] = 1.0
        weights, means, covars, chol = _m_step(Z, R, reg, data_covar, rng)

    ll_prev = -np.inf
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        lj = _log_joint(Z, weights, means, chol)
        lse = _logsumexp_rows(lj)
        ll = float(np.sum(lse))
        if ll < ll_prev or (np.isfinite(ll_prev) and ll - ll_prev < tol * abs(ll_prev)):
            break  # converged, or stalled numerically
        ll_prev = ll
        weights, means, covars, chol = _m_step(Z, np.exp(lj - lse), reg, data_covar, rng)
    return GaussianMixture(weights, means, covars, chol, num_points=N, iterations=iterations)


def num_clusters_for(num_points: int, min_samples_per_cluster: int, max_clusters: int) -> int:
    """``max(2, min(max_clusters, num_points // min_samples_per_cluster))``."""
    return max(2, min(max_clusters, num_points // max(1, min_samples_per_cluster)))
