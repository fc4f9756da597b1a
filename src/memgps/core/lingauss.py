r"""Time-varying linear-Gaussian controllers.

A controller is :math:`p(u_t \mid x_t) = \mathcal N(K_t x_t + k_t, \Sigma_t)`
for :math:`t = 0 \dots T-1`. It stores

* ``K``: ``(..., T, dU, dX)`` feedback gains,
* ``k``: ``(..., T, dU)`` open-loop terms,
* ``covar``: ``(..., T, dU, dU)`` the covariance :math:`\Sigma_t`,
* ``chol``: ``(..., T, dU, dU)`` its *lower* Cholesky factor
  :math:`L_t` (:math:`\Sigma_t = L_t L_t^\top`),
* ``precision``: ``(..., T, dU, dU)`` the inverse :math:`\Sigma_t^{-1}`.

Leading batch dimensions ``...`` (for instance one controller per condition)
are allowed everywhere. Acting with unit noise :math:`\varepsilon_t` gives
:math:`u_t = K_t x_t + k_t + L_t \varepsilon_t`.

Also here: exploration noise, optionally smoothed in time and renormalized.
Initializations are in :mod:`memgps.core.initialization`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


@dataclass(frozen=True)
class LinearGaussianController:
    """``p(u_t | x_t) = N(K_t x_t + k_t, covar_t)``; see the module docstring."""

    K: np.ndarray
    k: np.ndarray
    covar: np.ndarray
    chol: np.ndarray
    precision: np.ndarray

    # ------------------------------------------------------------ creation
    @staticmethod
    def from_covariance(K: np.ndarray, k: np.ndarray, covar: np.ndarray) -> LinearGaussianController:
        """Build from gains and covariances (``(..., T, dU, dU)``, SPD)."""
        covar = _sym(np.asarray(covar, dtype=float))
        chol = np.linalg.cholesky(covar)
        precision = _sym(np.linalg.inv(covar))
        return LinearGaussianController(np.asarray(K, float), np.asarray(k, float), covar, chol, precision)

    @staticmethod
    def from_precision(K: np.ndarray, k: np.ndarray, precision: np.ndarray) -> LinearGaussianController:
        """Build from gains and precisions (``(..., T, dU, dU)``, SPD)."""
        precision = _sym(np.asarray(precision, dtype=float))
        covar = _sym(np.linalg.inv(precision))
        chol = np.linalg.cholesky(covar)
        return LinearGaussianController(np.asarray(K, float), np.asarray(k, float), covar, chol, precision)

    # ------------------------------------------------------------- shapes
    @property
    def T(self) -> int:
        return self.K.shape[-3]

    @property
    def dU(self) -> int:
        return self.K.shape[-2]

    @property
    def dX(self) -> int:
        return self.K.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.K.shape[:-3]

    def __getitem__(self, index) -> LinearGaussianController:
        """Index the leading batch dimensions (e.g. ``controllers[m]``)."""
        if not self.batch_shape:
            raise IndexError("this controller has no batch dimension to index")
        return LinearGaussianController(
            self.K[index], self.k[index], self.covar[index], self.chol[index], self.precision[index]
        )

    @staticmethod
    def stack(controllers: list[LinearGaussianController]) -> LinearGaussianController:
        """Stack controllers of equal shape along a new leading axis."""
        return LinearGaussianController(
            *(np.stack([getattr(c, f) for c in controllers]) for f in ("K", "k", "covar", "chol", "precision"))
        )

    def is_finite(self) -> bool:
        return all(np.all(np.isfinite(getattr(self, f))) for f in ("K", "k", "covar", "chol", "precision"))

    # ------------------------------------------------------------- acting
    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Action at step ``t``: ``K_t x + k_t (+ L_t noise)``.

        ``x`` is ``(B, dX)`` for an unbatched controller (``B`` states), or
        ``(..., dX)`` matching a batched one's leading dimensions (one state per
        controller); ``noise`` has the shape of the result, ``None`` gives the mean.
        """
        u = (self.K[..., t, :, :] @ x[..., None])[..., 0] + self.k[..., t, :]
        if noise is not None:
            u = u + (self.chol[..., t, :, :] @ noise[..., None])[..., 0]
        return u

    def mean_actions(self, X: np.ndarray) -> np.ndarray:
        """``K_t x_t + k_t`` for every sample and step: ``(..., N, T, dX) -> (..., N, T, dU)``
        (leading dimensions as the controller's)."""
        return np.einsum("...tux,...ntx->...ntu", self.K, X) + self.k[..., None, :, :]


def sample_noise(
    rng: np.random.Generator,
    shape: tuple[int, int, int],
    smooth_sigma: float = 0.0,
    renormalize: bool = True,
) -> np.ndarray:
    """Unit exploration noise ``(N, T, dU)``, optionally smoothed in time.

    Smoothing filters each action dimension along time with a Gaussian of
    standard deviation ``smooth_sigma`` time steps (reflecting at the ends,
    truncated at 4 sigma); renormalizing then divides each (sample, dimension)
    series by its empirical standard deviation over time, so each step again
    has roughly unit variance. Smoothed noise gives smoother motion at the
    price of the i.i.d. assumption the linear-Gaussian model makes.

    Args:
        rng: the generator.
        shape: ``(N, T, dU)``.
        smooth_sigma: filter width in time steps; 0 turns smoothing off.
        renormalize: rescale smoothed noise to unit variance.
    """
    noise = rng.standard_normal(shape)
    if smooth_sigma > 0:
        noise = gaussian_filter1d(noise, smooth_sigma, axis=1, mode="reflect", truncate=4.0)
        if renormalize:
            std = noise.std(axis=1, keepdims=True)
            noise = noise / np.maximum(std, 1e-12)
    return noise
