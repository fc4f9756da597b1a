r"""Costs with analytic first and second derivatives, and their quadratic model.

Each cost is a per-step function :math:`\ell_t(x_t, u_t)`. Evaluating a cost on
``N`` trajectories returns a :class:`CostExpansion`: the value and the
derivatives at every sample and step,

.. math::
    \ell,\ \ell_x,\ \ell_u,\ \ell_{xx},\ \ell_{uu},\ \ell_{ux}
    \quad\text{with shapes}\quad
    (N,T),\ (N,T,d_X),\ (N,T,d_U),\ (N,T,d_X,d_X),\ (N,T,d_U,d_U),\ (N,T,d_U,d_X).

:func:`quadratize` turns an expansion into the model the LQR uses, averaged over
samples and written in absolute coordinates (``y = [x; u]``):

.. math::
    \ell_t(y) \approx cc_t + cv_t^\top y + \tfrac12 y^\top C_t y .

Penalty shapes on a residual ``d`` (``(N, T, D)``) with per-step weights
``W = wp * ramp_t`` (``(T, D)``) and ``s = sum_j W_j^2 d_j^2``:

* ``"l2"``:    ``0.5 * l2 * sum_j W_j d_j^2``
* ``"l1l2"``:  ``0.5 * l2 * sum_j W_j d_j^2 + l1 * sqrt(alpha + s)``
* ``"logl2"``: ``0.5 * l2 * sum_j W_j d_j^2 + 0.5 * l1 * log(alpha + s)``

(as in the reference implementation, the quadratic part weighs by ``W`` and the
root/log part by ``W^2``). The exact Hessian of the log shape is indefinite
away from the target; ``hessian="psd"`` halves its negative outer-product term,
which makes it positive semi-definite (the reference code's choice, which keeps
the LQR's Q-functions better conditioned). ``hessian="exact"`` is the true
Hessian. The root shape's exact Hessian is already PSD, so both options agree.

Residuals that are nonlinear in the state (end-effector points) use the
Gauss-Newton chain rule ``lx = J^T g``, ``lxx = J^T H J`` with the Jacobian
``J`` recorded along each sample; the residual's own curvature is dropped.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

RampKind = Literal["constant", "linear", "quadratic", "final_only"]
PenaltyKind = Literal["l2", "l1l2", "logl2"]
HessianKind = Literal["exact", "psd"]


# --------------------------------------------------------------------------- #
# Data
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class CostExpansion:
    """Cost value and derivatives at every sample and step.

    Attributes (``N`` samples, ``T`` steps):
        l: ``(N, T)``; lx: ``(N, T, dX)``; lu: ``(N, T, dU)``;
        lxx: ``(N, T, dX, dX)``; luu: ``(N, T, dU, dU)``; lux: ``(N, T, dU, dX)``.
    """

    l: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray

    @staticmethod
    def zeros(N: int, T: int, dX: int, dU: int) -> CostExpansion:
        return CostExpansion(
            l=np.zeros((N, T)),
            lx=np.zeros((N, T, dX)),
            lu=np.zeros((N, T, dU)),
            lxx=np.zeros((N, T, dX, dX)),
            luu=np.zeros((N, T, dU, dU)),
            lux=np.zeros((N, T, dU, dX)),
        )

    def scaled(self, weight: float) -> CostExpansion:
        return CostExpansion(*(weight * a for a in self._arrays()))

    def __add__(self, other: CostExpansion) -> CostExpansion:
        return CostExpansion(*(a + b for a, b in zip(self._arrays(), other._arrays())))

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.l, self.lx, self.lu, self.lxx, self.luu, self.lux)


@dataclass(frozen=True)
class QuadraticCost:
    """Sample-averaged quadratic model ``cc_t + cv_t^T y + 0.5 y^T C_t y``.

    Attributes:
        cc: ``(..., T)`` constant terms.
        cv: ``(..., T, dX+dU)`` linear terms (absolute coordinates).
        C: ``(..., T, dX+dU, dX+dU)`` Hessians.
        sample_costs: ``(..., N, T)`` the true per-step costs of the samples.
    """

    cc: np.ndarray
    cv: np.ndarray
    C: np.ndarray
    sample_costs: np.ndarray

    def evaluate(self, y: np.ndarray) -> np.ndarray:
        """Model value at ``y`` (``(..., T, dX+dU)``) -> ``(..., T)``."""
        return (
            self.cc
            + np.einsum("...i,...i->...", self.cv, y)
            + 0.5 * np.einsum("...i,...ij,...j->...", y, self.C, y)
        )


# --------------------------------------------------------------------------- #
# Time ramps and penalty shapes
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Ramp:
    """Per-step multiplier ``w_t``.

    Attributes:
        kind: ``"constant"`` (1), ``"linear"`` ((t+1)/T), ``"quadratic"``
            (((t+1)/T)^2) or ``"final_only"`` (0 except 1 at t = T-1).
        final_multiplier: extra factor on step ``T-1``.
        start, stop: the cost is active on steps ``start <= t < stop`` only
            (``stop=None``: to the end); a window for tasks with phases.
    """

    kind: RampKind = "constant"
    final_multiplier: float = 1.0
    start: int = 0
    stop: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("constant", "linear", "quadratic", "final_only"):
            raise ValueError(
                f"Ramp.kind must be one of 'constant', 'linear', 'quadratic', "
                f"'final_only'; got {self.kind!r}"
            )
        if self.start < 0 or (self.stop is not None and self.stop <= self.start):
            raise ValueError(f"Ramp window needs 0 <= start < stop; got start={self.start}, stop={self.stop}")

    def weights(self, T: int) -> np.ndarray:
        """``(T,)`` multipliers."""
        frac = np.arange(1, T + 1) / T
        if self.kind == "constant":
            w = np.ones(T)
        elif self.kind == "linear":
            w = frac
        elif self.kind == "quadratic":
            w = frac**2
        else:
            w = np.zeros(T)
            w[-1] = 1.0
        w[-1] *= self.final_multiplier
        w[: self.start] = 0.0
        if self.stop is not None:
            w[self.stop :] = 0.0
        return w


@dataclass(frozen=True)
class Penalty:
    """A penalty shape on a weighted residual (see the module docstring).

    Attributes:
        kind: ``"l2"``, ``"l1l2"`` or ``"logl2"``.
        l2: weight of the quadratic part.
        l1: weight of the root (``l1l2``) or log (``logl2``) part.
        alpha: smoothing constant inside the root or the log.
        hessian: ``"exact"`` or ``"psd"`` (see the module docstring).
    """

    kind: PenaltyKind = "l2"
    l2: float = 1.0
    l1: float = 0.0
    alpha: float = 1e-2
    hessian: HessianKind = "psd"

    def __post_init__(self) -> None:
        if self.kind not in ("l2", "l1l2", "logl2"):
            raise ValueError(f"Penalty.kind must be 'l2', 'l1l2' or 'logl2'; got {self.kind!r}")
        if self.hessian not in ("exact", "psd"):
            raise ValueError(f"Penalty.hessian must be 'exact' or 'psd'; got {self.hessian!r}")
        if self.alpha <= 0 and self.kind != "l2":
            raise ValueError(f"Penalty.alpha must be > 0 for kind {self.kind!r}; got {self.alpha}")

    def value(self, d: np.ndarray, W: np.ndarray) -> np.ndarray:
        """The value alone, ``(N, T)`` (what :meth:`evaluate` returns first)."""
        value = 0.5 * self.l2 * np.sum(W * d**2, axis=-1)
        if self.kind == "l2" or self.l1 == 0.0:
            return value
        r = self.alpha + np.sum(W**2 * d**2, axis=-1)
        return value + (self.l1 * np.sqrt(r) if self.kind == "l1l2" else 0.5 * self.l1 * np.log(r))

    def evaluate(self, d: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, gradient and Hessian with respect to the residual.

        Args:
            d: ``(N, T, D)`` residuals.
            W: ``(T, D)`` weights (already ramped).

        Returns:
            ``(N, T)``, ``(N, T, D)``, ``(N, T, D, D)``.
        """
        D = d.shape[-1]
        eye = np.eye(D)
        value = 0.5 * self.l2 * np.sum(W * d**2, axis=-1)
        grad = self.l2 * W * d
        hess = self.l2 * W[..., :, None] * eye
        hess = np.broadcast_to(hess, d.shape + (D,)).copy()
        if self.kind == "l2" or self.l1 == 0.0:
            return value, grad, hess
        W2 = W**2
        b = W2 * d  # (N, T, D): gradient of s/2
        s = np.sum(W2 * d**2, axis=-1)
        r = self.alpha + s
        outer = b[..., :, None] * b[..., None, :]
        diag = W2[..., :, None] * eye
        if self.kind == "l1l2":
            root = np.sqrt(r)
            value = value + self.l1 * root
            grad = grad + self.l1 * b / root[..., None]
            hess = hess + self.l1 * (diag / root[..., None, None] - outer / r[..., None, None] ** 1.5)
        else:  # logl2
            value = value + 0.5 * self.l1 * np.log(r)
            grad = grad + self.l1 * b / r[..., None]
            outer_factor = 2.0 if self.hessian == "exact" else 1.0
            hess = hess + self.l1 * (
                diag / r[..., None, None] - outer_factor * outer / r[..., None, None] ** 2
            )
        return value, grad, hess


# --------------------------------------------------------------------------- #
# Cost terms
# --------------------------------------------------------------------------- #
class Cost:
    """Base class: ``evaluate(X, U, extras) -> CostExpansion``.

    ``X`` is ``(N, T, dX)``, ``U`` is ``(N, T, dU)``, ``extras`` maps names to
    per-step read-outs ``(N, T, ...)``. Costs combine with ``+`` and scalar ``*``.
    """

    def evaluate(
        self, X: np.ndarray, U: np.ndarray, extras: Mapping[str, np.ndarray] | None = None
    ) -> CostExpansion:
        raise NotImplementedError

    def value(self, X: np.ndarray, U: np.ndarray, extras: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """The per-step cost alone, ``(N, T)``: ``evaluate(...).l`` without the
        derivatives (an env's reward needs only this, at every step)."""
        return self.evaluate(X, U, extras).l

    def __add__(self, other: Cost) -> CostSum:
        return CostSum(terms=(self, other))

    def __mul__(self, weight: float) -> CostSum:
        return CostSum(terms=(self,), weights=(float(weight),))

    __rmul__ = __mul__


def _as_weights(values: Sequence[float] | np.ndarray, dim: int, name: str) -> np.ndarray:
    w = np.asarray(values, dtype=float)
    if w.ndim == 0:
        w = np.full(dim, float(w))
    if w.shape != (dim,):
        raise ValueError(f"{name} must have shape ({dim},) to match the residual; got {w.shape}")
    return w


@dataclass(frozen=True)
class ActionCost(Cost):
    """``0.5 * sum_i w_i u_i^2 * ramp_t``.

    Attributes:
        weights: ``(dU,)`` per-dimension weights (a scalar is broadcast).
        ramp: time profile.
    """

    weights: Sequence[float] | np.ndarray | float
    ramp: Ramp = field(default_factory=Ramp)

    def value(self, X, U, extras=None):
        w = _as_weights(self.weights, U.shape[-1], "ActionCost.weights")
        return 0.5 * np.sum(self.ramp.weights(U.shape[1])[:, None] * w * U**2, axis=-1)

    def evaluate(self, X, U, extras=None):
        N, T, dU = U.shape
        w = _as_weights(self.weights, dU, "ActionCost.weights")
        rw = self.ramp.weights(T)[:, None] * w  # (T, dU)
        out = CostExpansion.zeros(N, T, X.shape[-1], dU)
        luu = np.broadcast_to(rw[:, :, None] * np.eye(dU), (N, T, dU, dU)).copy()
        return CostExpansion(
            l=0.5 * np.sum(rw * U**2, axis=-1),
            lx=out.lx,
            lu=rw * U,
            lxx=out.lxx,
            luu=luu,
            lux=out.lux,
        )


@dataclass(frozen=True)
class StateCost(Cost):
    """A penalty on ``x[indices] - x[relative_to] - target``.

    Attributes:
        indices: which state entries the residual reads (``D`` of them).
        target: ``(D,)`` or ``(T, D)`` target values.
        weights: ``(D,)`` per-entry weights ``wp``.
        penalty: the penalty shape.
        ramp: time profile.
        relative_to: ``D`` more state entries subtracted from ``x[indices]``
            (e.g. a start position held in the state), or ``None``.
    """

    indices: Sequence[int]
    target: Sequence[float] | np.ndarray
    weights: Sequence[float] | np.ndarray | float = 1.0
    penalty: Penalty = field(default_factory=Penalty)
    ramp: Ramp = field(default_factory=Ramp)
    relative_to: Sequence[int] | None = None

    def selection(self, dX: int) -> np.ndarray:
        """The residual's Jacobian ``(D, dX)``: +1 at ``indices``, -1 at ``relative_to``."""
        idx = np.asarray(self.indices, dtype=int)
        J = np.zeros((len(idx), dX))
        J[np.arange(len(idx)), idx] = 1.0
        if self.relative_to is not None:
            rel = np.asarray(self.relative_to, dtype=int)
            if rel.shape != idx.shape:
                raise ValueError(
                    f"StateCost.relative_to must have {len(idx)} entries like indices; got {len(rel)}"
                )
            J[np.arange(len(idx)), rel] -= 1.0
        return J

    def value(self, X, U, extras=None):
        T, J = X.shape[1], self.selection(X.shape[-1])
        wp = _as_weights(self.weights, J.shape[0], "StateCost.weights")
        d = X @ J.T - np.broadcast_to(np.asarray(self.target, dtype=float), (T, J.shape[0]))
        return self.penalty.value(d, self.ramp.weights(T)[:, None] * wp)

    def evaluate(self, X, U, extras=None):
        N, T, dX = X.shape
        J = self.selection(dX)
        D = J.shape[0]
        wp = _as_weights(self.weights, D, "StateCost.weights")
        W = self.ramp.weights(T)[:, None] * wp
        d = X @ J.T - np.broadcast_to(np.asarray(self.target, dtype=float), (T, D))
        value, g, H = self.penalty.evaluate(d, W)
        out = CostExpansion.zeros(N, T, dX, U.shape[-1])
        return CostExpansion(value, g @ J, out.lu, J.T @ H @ J, out.luu, out.lux)


@dataclass(frozen=True)
class PointCost(Cost):
    """A penalty on points ``p(x)`` (e.g. end-effector points) minus a target,
    differentiated through the recorded point Jacobian ``J = dp/dx``.

    Attributes:
        target: ``(D,)`` or ``(T, D)`` target coordinates (``D = 3P``).
        weights: ``(D,)`` per-coordinate weights ``wp``.
        penalty: the penalty shape (typically ``logl2``).
        ramp: time profile.
        points_key: name in ``extras`` of the points, ``(N, T, D)``.
        jacobian_key: name in ``extras`` of the Jacobian, ``(N, T, D, dX)``.
    """

    target: Sequence[float] | np.ndarray
    weights: Sequence[float] | np.ndarray | float = 1.0
    penalty: Penalty = field(default_factory=lambda: Penalty(kind="logl2", alpha=1e-5))
    ramp: Ramp = field(default_factory=Ramp)
    points_key: str = "points"
    jacobian_key: str = "points_jacobian"

    def value(self, X, U, extras=None):
        if extras is None or self.points_key not in extras:
            raise KeyError(f"PointCost needs extras[{self.points_key!r}]; got {sorted(extras or {})}")
        P = np.asarray(extras[self.points_key], dtype=float)
        T, D = X.shape[1], P.shape[-1]
        wp = _as_weights(self.weights, D, "PointCost.weights")
        d = P - np.broadcast_to(np.asarray(self.target, dtype=float), (T, D))
        return self.penalty.value(d, self.ramp.weights(T)[:, None] * wp)

    def evaluate(self, X, U, extras=None):
        if extras is None or self.points_key not in extras or self.jacobian_key not in extras:
            raise KeyError(
                f"PointCost needs extras[{self.points_key!r}] and extras[{self.jacobian_key!r}]; "
                f"got {sorted(extras or {})}"
            )
        P = np.asarray(extras[self.points_key], dtype=float)
        J = np.asarray(extras[self.jacobian_key], dtype=float)
        N, T, dX = X.shape
        D = P.shape[-1]
        if J.shape != (N, T, D, dX):
            raise ValueError(
                f"extras[{self.jacobian_key!r}] has shape {J.shape}; expected {(N, T, D, dX)}"
            )
        wp = _as_weights(self.weights, D, "PointCost.weights")
        W = self.ramp.weights(T)[:, None] * wp
        d = P - np.broadcast_to(np.asarray(self.target, dtype=float), (T, D))
        value, g, H = self.penalty.evaluate(d, W)
        Jt = np.swapaxes(J, -1, -2)
        lx = (Jt @ g[..., None])[..., 0]
        lxx = Jt @ H @ J
        out = CostExpansion.zeros(N, T, dX, U.shape[-1])
        return CostExpansion(value, lx, out.lu, lxx, out.luu, out.lux)


@dataclass(frozen=True)
class CostSum(Cost):
    """Weighted sum of cost terms.

    Attributes:
        terms: the costs.
        weights: one weight per term (all 1 by default).
    """

    terms: tuple[Cost, ...]
    weights: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.weights is not None and len(self.weights) != len(self.terms):
            raise ValueError(
                f"CostSum has {len(self.terms)} terms but {len(self.weights)} weights"
            )

    def value(self, X, U, extras=None):
        weights = self.weights or (1.0,) * len(self.terms)
        total = np.zeros(X.shape[:2])
        for term, w in zip(self.terms, weights):
            total = total + w * term.value(X, U, extras)
        return total

    def evaluate(self, X, U, extras=None):
        weights = self.weights or (1.0,) * len(self.terms)
        total: CostExpansion | None = None
        for term, w in zip(self.terms, weights):
            e = term.evaluate(X, U, extras).scaled(w)
            total = e if total is None else total + e
        if total is None:
            return CostExpansion.zeros(X.shape[0], X.shape[1], X.shape[2], U.shape[2])
        return total


# --------------------------------------------------------------------------- #
# Quadratic model along samples
# --------------------------------------------------------------------------- #
def quadratize(expansion: CostExpansion, X: np.ndarray, U: np.ndarray) -> QuadraticCost:
    """Second-order model of the cost around each sample, averaged over samples.

    Around sample ``n`` the cost is ``l + c^T (y - yhat) + 0.5 (y - yhat)^T C (y - yhat)``
    with ``yhat = [x_nt; u_nt]``; in absolute coordinates that is
    ``cc + cv^T y + 0.5 y^T C y`` with ``cv = c - C yhat`` and
    ``cc = l - c^T yhat + 0.5 yhat^T C yhat``. The three terms are averaged over
    the ``N`` samples.

    Args:
        expansion: derivatives at each sample, ``(N, T, ...)``.
        X: ``(N, T, dX)`` sample states.
        U: ``(N, T, dU)`` sample actions.

    Returns:
        The :class:`QuadraticCost` with ``cc (T,)``, ``cv (T, dX+dU)``,
        ``C (T, dX+dU, dX+dU)``, and the samples' true costs ``(N, T)``.
    """
    e = expansion
    C = np.concatenate(
        [
            np.concatenate([e.lxx, np.swapaxes(e.lux, -1, -2)], axis=-1),
            np.concatenate([e.lux, e.luu], axis=-1),
        ],
        axis=-2,
    )
    c = np.concatenate([e.lx, e.lu], axis=-1)
    y = np.concatenate([X, U], axis=-1)
    Cy = np.einsum("ntij,ntj->nti", C, y)
    cv = c - Cy
    cc = e.l - np.sum(c * y, axis=-1) + 0.5 * np.sum(y * Cy, axis=-1)
    return QuadraticCost(cc=cc.mean(0), cv=cv.mean(0), C=C.mean(0), sample_costs=e.l)
