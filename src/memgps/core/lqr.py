r"""KL-constrained LQR: the trajectory-optimization step of guided policy search.

Problem (``y = [x; u]``, one condition; conditions are batched along a leading
axis ``B`` and solved together):

.. math::
    \min_p\ \sum_t E_p\big[\ell_t(y_t) + \nu_t\,\mathrm{KL}(p(u_t|x_t)\,\|\,\pi(u_t|x_t))\big]
    \quad\text{s.t.}\quad \mathrm{KL}(p(\tau)\,\|\,\bar p(\tau)) \le \epsilon

under fitted linear-Gaussian dynamics, with ``p`` and the reference ``pbar``
linear-Gaussian controllers and ``pi`` an optional second linear-Gaussian
(the linearized policy, weighted per step by ``nu_t``; BADMM uses it,
trajectory optimization alone does not). ``ell_t`` is quadratic
(``0.5 y^T C_t y + c_t^T y``).

With a multiplier ``eta`` on the constraint, step ``t`` of the Lagrangian divided
by ``eta + nu_t`` is a maximum-entropy LQR with cost

.. math::
    \tilde\ell_t = \frac{\ell_t - \eta \log \bar p_t - \nu_t \log \pi_t}{\eta + \nu_t},

whose optimum is ``p(u|x) ∝ exp(-Q_t(x, u))``: the LQR gains with covariance
``Q_uu^{-1}``. Because each step is divided by a different ``eta + nu_t``, the
value function passed back from step ``t+1`` is multiplied by
``(eta + nu_{t+1}) / (eta + nu_t)``.

The dual search on ``eta`` (:func:`solve_kl_constrained`) finds ``eta`` with
``|KL - epsilon| <= tol * epsilon``; ``KL(eta)`` decreases with ``eta``, and the
search runs a safeguarded secant (false position, Illinois variant) on
``log KL`` against ``log eta``, which is close to linear, inside a bracket grown
geometrically from the warm start. A non-positive-definite ``Q_uu`` at any step
raises ``eta`` (which pulls ``p`` towards ``pbar``, whose precision is PD) until
the sweep succeeds; if none succeeds below ``eta_max`` the solver returns the
reference controller with status ``NOT_POSITIVE_DEFINITE`` rather than raise.

Shapes: ``C (B, T, D, D)``, ``c (B, T, D)``, ``D = dX + dU``; controllers and
dynamics carry the same leading ``B`` (see :mod:`memgps.core.lingauss`,
:mod:`memgps.core.dynamics`). Unbatched inputs are accepted and returned
unbatched.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from memgps.core import compiled
from memgps.core.dynamics import LinearGaussianDynamics, check_finite, indefinite
from memgps.core.lingauss import LinearGaussianController


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


# --------------------------------------------------------------------------- #
# Results
# --------------------------------------------------------------------------- #
class SolveStatus(str, enum.Enum):
    """How an eta search ended."""

    CONVERGED = "converged"
    """``|KL - epsilon| <= tol * epsilon``."""
    CONSTRAINT_INACTIVE = "constraint_inactive"
    """``KL < epsilon`` even at ``eta_min``: the (nearly) unconstrained optimum."""
    MAX_ITERATIONS = "max_iterations"
    """The search ended without meeting the tolerance; the best feasible
    controller found (``KL <= (1 + tol) epsilon``) is returned, or the
    reference controller if there was none."""
    NOT_POSITIVE_DEFINITE = "not_positive_definite"
    """No PD ``Q_uu`` even at ``eta_max``; the reference controller is returned."""


@dataclass(frozen=True)
class TrajOptReport:
    """What one condition's eta search did.

    Attributes:
        status: how the search ended.
        eta: the multiplier of the returned controller.
        kl: its KL to the reference (trajectory distributions).
        kl_target: ``epsilon``.
        backward_passes: backward sweeps run (including those redone to make
            ``Q_uu`` positive definite).
        iterations: eta values tried.
    """

    status: SolveStatus
    eta: float
    kl: float
    kl_target: float
    backward_passes: int
    iterations: int

    @property
    def ok(self) -> bool:
        return self.status in (SolveStatus.CONVERGED, SolveStatus.CONSTRAINT_INACTIVE)


@dataclass(frozen=True)
class Marginals:
    """State-action marginals ``y_t ~ N(mean_t, covar_t)`` of a controller under dynamics.

    Attributes:
        mean: ``(..., T, D)``; covar: ``(..., T, D, D)``.
    """

    mean: np.ndarray
    covar: np.ndarray


@dataclass(frozen=True)
class QuadraticTerm:
    """``0.5 y^T C_t y + c_t^T y + cc_t`` per step.

    Attributes:
        C: ``(..., T, D, D)``; c: ``(..., T, D)``; cc: ``(..., T)`` (optional constant).
    """

    C: np.ndarray
    c: np.ndarray
    cc: np.ndarray | None = None


# --------------------------------------------------------------------------- #
# Building blocks
# --------------------------------------------------------------------------- #
def _state_marginals(
    controller: LinearGaussianController, dynamics: LinearGaussianDynamics
) -> tuple[np.ndarray, np.ndarray]:
    """State marginals ``x_t ~ N(mean_t, covar_t)``: ``(..., T, dX)``, ``(..., T, dX, dX)``.

    The closed loop ``x_{t+1} = A_t x_t + a_t + noise`` with ``A_t = F_x + F_u K_t``,
    ``a_t = F_u k_t + f_t`` and noise covariance ``N_t = F_u Sigma_t F_u^T + W_t``
    is formed for all steps at once, so the recursion itself is a
    ``dX x dX`` congruence and a product per step; with Numba the whole
    recursion runs in one compiled call instead, bit for bit
    (:func:`memgps.core.compiled.state_marginals`).
    """
    K, k, Sig = controller.K, controller.k, controller.covar
    Fm, fv, W = dynamics.Fm, dynamics.fv, dynamics.covar
    T, dU, dX = K.shape[-3:]
    lead = np.broadcast_shapes(K.shape[:-3], Fm.shape[:-3])
    mean = np.empty(lead + (T, dX, 1))
    covar = np.empty(lead + (T, dX, dX))
    mean[..., 0, :, :] = np.asarray(dynamics.x0_mean, dtype=float)[..., None]
    covar[..., 0, :, :] = dynamics.x0_covar
    if compiled.compiled_for(dX, dU):
        # The same recursion in one compiled call, bit for bit (memgps.core.compiled).
        rows = int(np.prod(lead, dtype=int))

        def flat(x, *tail):
            return np.ascontiguousarray(np.broadcast_to(x, lead + x.shape[-len(tail) - 1 :])).reshape(
                (rows, T) + tail
            )

        compiled.state_marginals(
            flat(Fm, dX, dX + dU), flat(fv, dX), flat(W, dX, dX), flat(K, dU, dX), flat(k, dU),
            flat(Sig, dU, dU), mean.reshape(rows, T, dX), covar.reshape(rows, T, dX, dX),
        )
        return mean[..., 0], covar
    Fx, Fu = Fm[..., :dX], Fm[..., dX:]
    A = Fx + Fu @ K
    a = Fu @ k[..., None] + fv[..., None]
    noise = Fu @ Sig @ Fu.swapaxes(-1, -2) + W
    # Steps along the first axis: iterating yields the per-step views.
    A_t = np.moveaxis(A, -3, 0)
    a_t = np.moveaxis(a, -3, 0)
    N_t = np.moveaxis(noise, -3, 0)
    m_t = np.moveaxis(mean, -3, 0)
    S_t = np.moveaxis(covar, -3, 0)
    for t in range(T - 1):
        At, S = A_t[t], S_t[t + 1]
        np.matmul(At, m_t[t], out=m_t[t + 1])
        m_t[t + 1] += a_t[t]
        np.matmul(At @ S_t[t], At.swapaxes(-1, -2), out=S)
        S += N_t[t]
        S += S.swapaxes(-1, -2)  # overlapping operands: NumPy buffers them
        S *= 0.5
    return mean[..., 0], covar


def forward_pass(controller: LinearGaussianController, dynamics: LinearGaussianDynamics) -> Marginals:
    """Propagate ``x_0 ~ N(x0_mean, x0_covar)`` through controller and dynamics.

    ``y_t = [x_t; K_t x_t + k_t + noise]``, ``x_{t+1} = Fm_t y_t + fv_t + noise``.
    Leading batch dimensions of controller and dynamics must agree.
    """
    K, k, Sig = controller.K, controller.k, controller.covar
    mx, Sx = _state_marginals(controller, dynamics)
    T, dU, dX = K.shape[-3:]
    lead = Sx.shape[:-3]
    KS = K @ Sx  # (..., T, dU, dX): the u-x block
    mean = np.empty(lead + (T, dX + dU))
    covar = np.empty(lead + (T, dX + dU, dX + dU))
    mean[..., :dX] = mx
    mean[..., dX:] = (K @ mx[..., None])[..., 0] + k
    covar[..., :dX, :dX] = Sx
    covar[..., dX:, :dX] = KS
    covar[..., :dX, dX:] = KS.swapaxes(-1, -2)
    covar[..., dX:, dX:] = KS @ K.swapaxes(-1, -2) + Sig
    return Marginals(mean, covar)


def _homogeneous_dynamics(dynamics: LinearGaussianDynamics) -> np.ndarray:
    """``[[1, 0], [fv_t, Fm_t]]``: ``[1; x; u] -> [1; x']``, ``(..., T, dX+1, dX+dU+1)``."""
    Fm, fv = dynamics.Fm, dynamics.fv
    lead, (T, dX, Dy) = Fm.shape[:-3], Fm.shape[-3:]
    F = np.zeros(lead + (T, dX + 1, Dy + 1))
    F[..., 0, 0] = 1.0
    F[..., 1:, 0] = fv
    F[..., 1:, 1:] = Fm
    return F


def gaussian_log_det(chol: np.ndarray) -> np.ndarray:
    """``log|Sigma|`` from a Cholesky factor ``(..., n, n) -> (...)``."""
    return 2.0 * np.sum(np.log(np.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def controller_kl(
    new: LinearGaussianController, reference: LinearGaussianController, marginals: Marginals
) -> np.ndarray:
    r"""Per-step ``E_{x_t}[KL(new(u|x_t) || reference(u|x_t))]`` under ``marginals``.

    With ``dK = K - Kr``, ``dk_t = dK mu_x + k - kr`` and the state marginal
    ``N(mu_x, S)``:

    .. math::
        \tfrac12\big[\mathrm{tr}(P_r\Sigma) - d_U + \log|\Sigma_r| - \log|\Sigma|
        + dk^\top P_r dk + \mathrm{tr}(dK^\top P_r dK\, S)\big].

    Summed over ``t`` under ``new``'s own marginals this is the KL between the
    two trajectory distributions (the dynamics terms cancel).

    Returns:
        ``(..., T)``, clipped at 0 against round-off.
    """
    dX = new.dX
    return _expected_kl(new, reference, marginals.mean[..., :dX], marginals.covar[..., :dX, :dX])


def _expected_kl(
    new: LinearGaussianController, reference: LinearGaussianController, mu_x: np.ndarray, S: np.ndarray
) -> np.ndarray:
    """:func:`controller_kl` from the state marginals ``N(mu_x, S)`` alone."""
    Pr = reference.precision
    dK = new.K - reference.K
    dk = (dK @ mu_x[..., None])[..., 0] + new.k - reference.k
    tr_cov = np.sum(Pr * new.covar, axis=(-1, -2))  # both symmetric
    quad = np.sum(dk * (Pr @ dk[..., None])[..., 0], axis=-1)
    tr_fb = np.sum((Pr @ dK) * (dK @ S), axis=(-1, -2))
    logdets = gaussian_log_det(reference.chol) - gaussian_log_det(new.chol)
    kl = 0.5 * (tr_cov - new.dU + logdets + quad + tr_fb)
    return np.maximum(kl, 0.0)


def kl_penalty_term(reference: LinearGaussianController) -> QuadraticTerm:
    """``-log reference(u|x)`` as a quadratic in ``y = [x; u]`` (constant included).

    ``C = [[K^T P K, -K^T P], [-P K, P]]``, ``c = [K^T P k; -P k]``,
    ``cc = 0.5 k^T P k + 0.5 log|2 pi Sigma|``.
    """
    K, k, P = reference.K, reference.k, reference.precision
    KtP = np.swapaxes(K, -1, -2) @ P
    top = np.concatenate([KtP @ K, -KtP], axis=-1)
    bottom = np.concatenate([-np.swapaxes(KtP, -1, -2), P], axis=-1)
    C = np.concatenate([top, bottom], axis=-2)
    Pk = np.einsum("...ij,...j->...i", P, k)
    c = np.concatenate([np.einsum("...xu,...u->...x", KtP, k), -Pk], axis=-1)
    cc = 0.5 * np.sum(k * Pk, axis=-1) + 0.5 * (reference.dU * math.log(2 * math.pi) + gaussian_log_det(reference.chol))
    return QuadraticTerm(C, c, cc)


def expected_cost(term: QuadraticTerm, marginals: Marginals) -> np.ndarray:
    """Laplace estimate ``E[0.5 y^T C y + c^T y + cc]`` per step, ``(..., T)``."""
    mu, Sig = marginals.mean, marginals.covar
    value = (
        0.5 * np.sum(mu * (term.C @ mu[..., None])[..., 0], axis=-1)
        + np.sum(term.c * mu, axis=-1)
        + 0.5 * np.sum(term.C * Sig, axis=(-1, -2))  # both symmetric
    )
    if term.cc is not None:
        value = value + term.cc
    return value


def backward_pass(
    dynamics: LinearGaussianDynamics,
    C: np.ndarray,
    c: np.ndarray,
    value_scale: np.ndarray | None = None,
) -> tuple[LinearGaussianController, np.ndarray]:
    """Maximum-entropy LQR backward sweep from ``V_T = 0``.

    ``Q_t = C_t + s_t Fm_t^T V_{t+1} Fm_t``, ``q_t = c_t + s_t Fm_t^T (v_{t+1} + V_{t+1} fv_t)``,
    ``K = -Q_uu^{-1} Q_ux``, ``k = -Q_uu^{-1} q_u``, covariance ``Q_uu^{-1}``,
    ``V = Q_xx + Q_xu K``, ``v = q_x + Q_xu k``.

    The sweep works on homogeneous coordinates ``[1; x; u]`` (see
    :func:`_backward_homogeneous`).

    Args:
        dynamics: batched ``(B, ...)``.
        C: ``(B, T, D, D)``; c: ``(B, T, D)``.
        value_scale: ``(B, T)`` the factor ``s_t`` (1 if ``None``), finite and ``> 0``.

    Returns:
        The controller ``(B, ...)`` and a ``(B,)`` bool mask of conditions whose
        sweep failed (``Q_uu`` not positive definite at some step, or a
        non-finite result); failed conditions hold placeholder values.
    """
    F = _homogeneous_dynamics(dynamics)
    Ch = homogeneous_cost(C, c)
    scale = None
    if value_scale is not None:
        # Step t's Q-function times a_t = s_0 ... s_{t-1} needs no rescaling
        # between steps (see _backward_homogeneous).
        s = np.asarray(value_scale, dtype=float)
        scale = np.ones_like(s)
        scale[:, 1:] = np.cumprod(s[:, :-1], axis=1)
        Ch = Ch * scale[..., None, None]
    return _backward_homogeneous(F, np.swapaxes(F, -1, -2), Ch, scale)


def homogeneous_cost(C: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``0.5 y^T C y + c^T y`` as ``0.5 [1; y]^T [[0, c^T], [c, C]] [1; y]``: ``(..., D+1, D+1)``."""
    D = C.shape[-1]
    Ch = np.zeros(C.shape[:-2] + (D + 1, D + 1))
    Ch[..., 0, 1:] = c
    Ch[..., 1:, 0] = c
    Ch[..., 1:, 1:] = C
    return Ch


def _backward_homogeneous(
    F: np.ndarray, Ft: np.ndarray, Cu: np.ndarray, scale: np.ndarray | None
) -> tuple[LinearGaussianController, np.ndarray]:
    r"""The backward sweep on homogeneous dynamics ``F (B, T, dX+1, D+1)``
    (``Ft`` its transpose) and homogeneous costs ``Cu (B, T, D+1, D+1)``,
    each step's cost multiplied by ``scale (B, T)`` (``a_t``; 1 if ``None``).

    The Q-function of the problem whose step ``t`` is divided by ``a_t`` (the
    KL-constrained problem with ``a_t = eta + nu_t``) is ``Q_t = Q~_t / a_t``,
    where ``Q~`` runs the plain recursion ``Q~_t = Cu_t + F_t^T V~_{t+1} F_t``,
    ``V~ = Q~_xx - Q~_xu Q~_uu^{-1} Q~_ux``: the gains are those of ``Q~``, the
    covariance is ``a_t Q~_uu^{-1}`` and the precision ``Q~_uu / a_t``.

    Per step and condition ``Q~_uu`` is factored by LAPACK directly (one
    Cholesky factorization and one triangular inverse; NumPy's batched
    inverse costs several times more at this size). Factoring the reversed
    matrix ``J Q~_uu J = L L^T`` (``J`` reverses the order) gives the lower
    Cholesky factor of the inverse itself, ``Q~_uu^{-1} = R R^T`` with
    ``R = J L^{-T} J``; then ``W = R^T Q~_ux``, the gains are ``R W`` and the
    value ``V~ = Q~_xx - W^T W``. A factorization that fails marks the
    condition as failed (``Q_uu`` not positive definite). With Numba the
    sweep runs in one compiled call, bit for bit
    (:func:`memgps.core.compiled.backward_sweep`); :func:`_backward_steps`
    is the NumPy loop.
    """
    B, T, n, D1 = F.shape
    dU = D1 - n
    Q = np.empty((B, T, D1, D1))
    gains = np.empty((B, T, dU, n))  # Q_uu^{-1} [q_u, Q_ux]
    chol = np.empty((B, T, dU, dU))  # lower factor of Q~_uu^{-1}
    failed = np.zeros(B, dtype=bool)
    eye = np.eye(dU)
    if compiled.compiled_for(dU):  # n = dX + 1 >= 2
        # The same sweep in one compiled call, bit for bit (memgps.core.compiled).
        compiled.backward_sweep(np.ascontiguousarray(F), np.ascontiguousarray(Cu), Q, gains, chol, failed)
    else:
        _backward_steps(F, Ft, Cu, Q, gains, chol, failed)
    precision = _sym(Q[..., n:, n:])
    if scale is not None:
        chol *= np.sqrt(scale)[..., None, None]
        precision /= scale[..., None, None]
    covar = _sym(chol @ chol.swapaxes(-1, -2))
    K = -gains[..., 1:]
    k = -gains[..., 0]
    failed |= ~(np.isfinite(gains).all(axis=(1, 2, 3)) & np.isfinite(covar).all(axis=(1, 2, 3)))
    # A failed condition's later steps are meaningless: placeholders.
    covar[failed] = eye
    precision[failed] = eye
    chol[failed] = eye
    K[failed] = 0.0
    k[failed] = 0.0
    return LinearGaussianController(K, k, covar, chol, precision), failed


def _backward_steps(F, Ft, Cu, Q, gains, chol, failed) -> None:
    """The NumPy loop of :func:`_backward_homogeneous` (the compiled kernel's
    fallback): fills ``Q``, ``gains``, ``chol`` and ``failed`` in place."""
    B, T, n, D1 = F.shape
    dU = D1 - n
    eye = np.eye(dU)
    potrf, trtri = lapack.dpotrf, lapack.dtrtri
    V = None
    for t in range(T - 1, -1, -1):
        Qt, Rt = Q[:, t], chol[:, t]
        if V is None:
            Qt[...] = Cu[:, t]
        else:
            np.matmul(Ft[:, t], V @ F[:, t], out=Qt)
            Qt += Cu[:, t]
        Quu = Qt[:, n:, n:]
        for b in range(B):
            L, info = potrf(Quu[b, ::-1, ::-1], lower=1)
            if info == 0:
                L, info = trtri(L, lower=1)
            if info == 0:
                Rt[b] = L.T[::-1, ::-1]
            else:
                failed[b] = True
                Rt[b] = eye
        W = Rt.swapaxes(-1, -2) @ Qt[:, n:, :n]
        np.matmul(Rt, W, out=gains[:, t])
        V = Qt[:, :n, :n] - W.swapaxes(-1, -2) @ W
        V += V.swapaxes(-1, -2)  # overlapping operands: NumPy buffers them
        V *= 0.5


# --------------------------------------------------------------------------- #
# The dual search on eta
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class PolicyTerm:
    """The BADMM term ``nu_t KL(p(u|x) || pi(u|x))`` of the trajectory objective.

    Attributes:
        policy: the linearized policy ``pi`` (``(B, ...)`` controller).
        nu: ``(B, T)`` per-step weights, ``>= 0``.
    """

    policy: LinearGaussianController
    nu: np.ndarray


FIRST_SLOPE = -1.5
"""Assumed ``d log KL / d log eta`` for the first step of a search, before a
second point gives a secant (KL falls off like ``eta^-1 .. eta^-2``)."""


@dataclass
class _Search:
    """Per-condition bracket state of the eta search (log-eta coordinates)."""

    target: float
    lo: float = -math.inf  # log eta with KL > target
    hi: float = math.inf  # log eta with KL <= target
    h_lo: float = math.nan  # log(KL/target) at lo
    h_hi: float = math.nan
    side: int = 0  # Illinois bookkeeping: which end was kept last
    done: bool = False
    status: SolveStatus = SolveStatus.MAX_ITERATIONS
    iterations: int = 0
    last: tuple[float, float] | None = None  # (log eta, h) of the latest evaluation
    prev: tuple[float, float] | None = None


class _AugmentedCost:
    """``C + eta Ckl + nu Cpol`` in homogeneous form, the Lagrangian of each
    step times ``a_t = eta + nu_t`` (see :func:`_backward_homogeneous`), with
    the parts that do not depend on ``eta`` computed once per solve."""

    def __init__(self, cost: QuadraticTerm, kl_term: QuadraticTerm, policy_terms):
        self.kl = homogeneous_cost(kl_term.C, kl_term.c)
        if policy_terms is None:
            self.base = homogeneous_cost(cost.C, cost.c)
            self.nu = None
        else:
            pol, nu = policy_terms
            self.nu = nu  # (B, T)
            self.base = homogeneous_cost(
                cost.C + nu[..., None, None] * pol.C, cost.c + nu[..., None] * pol.c
            )

    def __call__(self, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cost ``(B, T, D+1, D+1)`` and the step multipliers ``a_t (B, T)``."""
        Cu = self.kl * eta[:, None, None, None]
        Cu += self.base
        if self.nu is None:
            return Cu, np.broadcast_to(eta[:, None], self.base.shape[:2])
        return Cu, eta[:, None] + self.nu


def solve_kl_constrained(
    cost: QuadraticTerm,
    dynamics: LinearGaussianDynamics,
    reference: LinearGaussianController,
    kl_target: np.ndarray | float,
    eta0: np.ndarray | float = 1.0,
    *,
    policy_term: PolicyTerm | None = None,
    reference_term: QuadraticTerm | None = None,
    eta_min: float = 1e-8,
    eta_max: float = 1e16,
    tol: float = 0.1,
    max_iterations: int = 50,
    pd_initial_increase: float = 1e-4,
    check_problem: bool = True,
) -> tuple[LinearGaussianController, list[TrajOptReport]]:
    """Minimize the cost subject to ``KL(p || reference) <= kl_target``.

    Args:
        cost: quadratic cost ``C (B, T, D, D)``, ``c (B, T, D)`` (the BADMM
            Lagrange-multiplier term already folded in).
        dynamics: fitted dynamics ``(B, ...)``.
        reference: the controller the KL is measured against, ``(B, ...)``.
        kl_target: ``epsilon`` per condition, ``(B,)`` or scalar, finite and ``> 0``.
        eta0: warm start per condition, finite and ``> 0`` (clipped to the bracket).
        policy_term: the BADMM ``nu_t KL(p || pi)`` term, or ``None``.
        reference_term: ``kl_penalty_term(reference)`` if already computed
            (BADMM solves against the same reference several times).
        eta_min, eta_max: the search bracket, ``0 < eta_min < eta_max < inf``.
        tol: relative tolerance on the KL.
        max_iterations: eta values tried per condition at most.
        pd_initial_increase: first increment of eta when ``Q_uu`` is not
            positive definite; it doubles (and is at least a quarter of eta)
            on every retry.
        check_problem: check that ``cost.C``, the dynamics (finite, covariances
            positive semi-definite) and the reference are valid. ``False``
            skips these checks (shapes, ``cost.c`` and the policy term are
            always checked): for a caller that solves again a problem it has
            already passed once, as BADMM does in its inner iterations (the
            dynamics' positive semi-definiteness test costs about 3% of an
            iteration).

    Returns:
        The new controllers ``(B, ...)`` and one :class:`TrajOptReport` per
        condition. A condition whose search found no controller with
        ``KL <= (1 + tol) epsilon`` gets the reference controller back (status
        ``NOT_POSITIVE_DEFINITE`` or ``MAX_ITERATIONS``); a returned controller
        is always finite.

    Raises:
        ValueError: non-finite or mis-shaped inputs, a dynamics covariance
            that is not positive semi-definite, or search settings out of
            range (naming the argument).
    """
    unbatched = reference.K.ndim == 3
    if unbatched:
        cost = QuadraticTerm(cost.C[None], cost.c[None], None if cost.cc is None else cost.cc[None])
        dynamics = dynamics_batch(dynamics)
        reference = controller_batch(reference)
        if policy_term is not None:
            policy_term = PolicyTerm(controller_batch(policy_term.policy), np.asarray(policy_term.nu)[None])
        if reference_term is not None:
            reference_term = QuadraticTerm(reference_term.C[None], reference_term.c[None])
    B, T, dU, dX = reference.K.shape
    D = dX + dU
    _check_inputs(cost, dynamics, reference, policy_term, B, T, D, check_problem)
    _check_search_settings(eta_min, eta_max, tol, max_iterations, pd_initial_increase)
    target = _per_condition_values("kl_target", kl_target, B)
    eta = np.clip(_per_condition_values("eta0", eta0, B), eta_min, eta_max)

    kl_term = kl_penalty_term(reference) if reference_term is None else reference_term
    pol_terms = None
    if policy_term is not None:
        pol_terms = (kl_penalty_term(policy_term.policy), np.asarray(policy_term.nu, float))
    augmented = _AugmentedCost(cost, kl_term, pol_terms)
    F = _homogeneous_dynamics(dynamics)
    Ft = np.swapaxes(F, -1, -2)

    searches = [_Search(target=float(target[b])) for b in range(B)]
    # The returned controller per condition: the best feasible one found
    # (KL <= (1 + tol) * target, closest to the target); the reference until then.
    out = {f: getattr(reference, f).copy() for f in ("K", "k", "covar", "chol", "precision")}
    out_eta = np.full(B, np.nan)
    out_kl = np.zeros(B)
    best_gap = np.full(B, np.inf)
    passes = np.zeros(B, dtype=int)

    def evaluate(eta_try: np.ndarray, active: np.ndarray):
        """Backward passes (raising eta where Q_uu is not PD), forward pass, KL."""
        eta_eff = eta_try.copy()
        delta = np.maximum(pd_initial_increase, 0.25 * eta_eff)
        pending = active.copy()
        ctrl = None
        hopeless = np.zeros(B, dtype=bool)
        while True:
            Cu, scale = augmented(eta_eff)
            new, failed = _backward_homogeneous(F, Ft, Cu, scale)
            passes[pending] += 1
            ctrl = new if ctrl is None else _merge(ctrl, new, pending)
            failed &= pending
            raise_to = eta_eff + delta
            hopeless |= failed & (raise_to > eta_max)
            retry = failed & ~hopeless
            if not retry.any():
                break
            eta_eff[retry] = raise_to[retry]
            delta[retry] *= 2.0
            pending = retry
        kl = _expected_kl(ctrl, reference, *_state_marginals(ctrl, dynamics)).sum(axis=-1)
        kl[hopeless | ~np.isfinite(kl)] = np.inf
        return ctrl, eta_eff, kl, hopeless

    active = np.ones(B, dtype=bool)
    eta_next = eta.copy()
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(max_iterations):
            if not active.any():
                break
            ctrl, eta_eff, kl, hopeless = evaluate(eta_next, active)
            for b in np.flatnonzero(active):
                s = searches[b]
                s.iterations += 1
                if hopeless[b]:
                    s.done, s.status = True, SolveStatus.NOT_POSITIVE_DEFINITE
                    continue
                gap = abs(kl[b] - s.target)
                if kl[b] <= s.target * (1 + tol) and gap < best_gap[b]:
                    best_gap[b] = gap
                    for f in out:
                        out[f][b] = getattr(ctrl, f)[b]
                    out_eta[b], out_kl[b] = eta_eff[b], kl[b]
                if gap <= tol * s.target:
                    s.done, s.status = True, SolveStatus.CONVERGED
                    continue
                if kl[b] < s.target and eta_eff[b] <= eta_min * (1 + 1e-12):
                    s.done, s.status = True, SolveStatus.CONSTRAINT_INACTIVE
                    continue
                # The sweep may have raised eta to reach a PD solution: no
                # solution exists below the eta asked for, a lower bound.
                if eta_eff[b] > eta_next[b]:
                    s.lo = max(s.lo, math.log(eta_next[b]))
                _update_bracket(s, math.log(eta_eff[b]), math.log(max(kl[b], 1e-300) / s.target))
                nxt = _next_log_eta(s, math.log(eta_min), math.log(eta_max))
                if nxt is None:
                    s.done = True
                else:
                    eta_next[b] = math.exp(nxt)
            active = np.array([not s.done for s in searches])

    reports = []
    for b, s in enumerate(searches):
        status = s.status
        if status == SolveStatus.NOT_POSITIVE_DEFINITE and np.isfinite(best_gap[b]):
            status = SolveStatus.MAX_ITERATIONS  # a feasible controller was found before
        reports.append(
            TrajOptReport(
                status=status,
                eta=float(out_eta[b]) if np.isfinite(best_gap[b]) else float(eta_next[b]),
                kl=float(out_kl[b]),
                kl_target=float(s.target),
                backward_passes=int(passes[b]),
                iterations=s.iterations,
            )
        )
    result = LinearGaussianController(**out)
    if unbatched:
        result = result[0]
    return result, reports


def _update_bracket(s: _Search, le: float, h: float) -> None:
    """Record an evaluation ``h = log(KL / target)`` at ``le = log eta``."""
    if h > 0:  # KL too large: eta is a lower bound
        if le >= s.lo:
            s.lo, s.h_lo = le, h
            if s.side == -1 and math.isfinite(s.hi):
                s.h_hi *= 0.5  # Illinois: the same end moved twice
            s.side = -1
    elif le <= s.hi:
        s.hi, s.h_hi = le, h
        if s.side == 1 and math.isfinite(s.lo):
            s.h_lo *= 0.5
        s.side = 1
    s.prev, s.last = s.last, (le, h)


def _next_log_eta(s: _Search, lmin: float, lmax: float) -> float | None:
    """Next log-eta to try, or ``None`` when the bracket has collapsed."""
    le, h = s.last
    if math.isfinite(s.lo) and math.isfinite(s.hi):
        width = s.hi - s.lo
        if width < 1e-9:
            return None
        if math.isnan(s.h_lo) or math.isnan(s.h_hi):
            return 0.5 * (s.lo + s.hi)
        # False position on (log eta, log KL/target), kept off the ends.
        x = s.lo + width * s.h_lo / (s.h_lo - s.h_hi)
        margin = 0.02 * width
        if not (s.lo + margin < x < s.hi - margin):
            x = 0.5 * (s.lo + s.hi)
        return x
    # No bracket yet: a secant step from the last two points, or from one point
    # with the typical slope of log KL against log eta; at most a factor 1e3
    # in eta per step.
    slope = FIRST_SLOPE
    if s.prev is not None and s.prev[0] != le and s.prev[1] != h:
        secant = (h - s.prev[1]) / (le - s.prev[0])
        if secant < 0:
            slope = secant
    step = min(max(abs(h / slope), math.log(1.05)), math.log(1e3))
    if h > 0:  # KL too large: increase eta
        x = le + step
        if math.isfinite(s.hi):
            x = min(x, s.hi)
        if le >= lmax:
            return None
        return min(x, lmax)
    x = le - step
    if math.isfinite(s.lo):
        x = max(x, s.lo)
    return max(x, lmin)


def _merge(old: LinearGaussianController, new: LinearGaussianController, rows: np.ndarray) -> LinearGaussianController:
    fields = []
    for f in ("K", "k", "covar", "chol", "precision"):
        a = getattr(old, f).copy()
        a[rows] = getattr(new, f)[rows]
        fields.append(a)
    return LinearGaussianController(*fields)


def _per_condition_values(name: str, value, B: int) -> np.ndarray:
    """``value`` (a scalar or ``(B,)``) as ``(B,)``, each finite and ``> 0``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != B):
        raise ValueError(f"{name} must be a scalar or have one entry per condition, shape ({B},); got shape {arr.shape}")
    arr = np.broadcast_to(arr, (B,)).copy()
    bad = ~(np.isfinite(arr) & (arr > 0))
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} must be finite and > 0 for every condition; got {arr[b]} for condition {b}")
    return arr


def _check_search_settings(eta_min, eta_max, tol, max_iterations, pd_initial_increase) -> None:
    # Each of these can otherwise stall the search: log(0), an empty bracket,
    # or a PD repair that never leaves a non-finite eta.
    for name, value in (("eta_min", eta_min), ("eta_max", eta_max), ("tol", tol),
                        ("pd_initial_increase", pd_initial_increase)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0; got {value}")
    if not eta_min < eta_max:
        raise ValueError(f"eta_min must be < eta_max; got eta_min={eta_min}, eta_max={eta_max}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations must be >= 1; got {max_iterations}")


def _check_covariance(name: str, covar: np.ndarray) -> None:
    """Symmetric positive semi-definite up to round-off
    (:func:`~memgps.core.dynamics.indefinite`), else ``ValueError`` (``covar`` finite)."""
    covar = np.asarray(covar, dtype=float)
    transposed = covar.swapaxes(-1, -2)
    # np.allclose(covar, transposed, rtol=1e-8, atol=1e-12) for finite input
    if not (np.abs(covar - transposed) <= 1e-12 + 1e-8 * np.abs(transposed)).all():
        raise ValueError(f"{name} must be symmetric")
    found = indefinite(covar)
    if found is not None:
        bad, eig, _ = found
        index = tuple(int(i) for i in np.argwhere(bad.any(axis=-1))[0])
        raise ValueError(
            f"{name} must be positive semi-definite; at index {index} its smallest eigenvalue is "
            f"{eig[index].min():.3g}"
        )


def _check_inputs(cost, dynamics, reference, policy_term, B, T, D, check_problem: bool) -> None:
    if cost.C.shape != (B, T, D, D) or cost.c.shape != (B, T, D):
        raise ValueError(
            f"cost.C must be {(B, T, D, D)} and cost.c {(B, T, D)} to match the reference controller; "
            f"got {cost.C.shape} and {cost.c.shape}"
        )
    if dynamics.Fm.shape != (B, T, D - reference.dU, D):
        raise ValueError(f"dynamics.Fm must be {(B, T, D - reference.dU, D)}; got {dynamics.Fm.shape}")
    check_finite("cost.c", cost.c)
    if check_problem:
        check_finite("cost.C", cost.C)
        dynamics.check_finite()
        _check_covariance("dynamics.covar", dynamics.covar)
        _check_covariance("dynamics.x0_covar", dynamics.x0_covar)
        for f in ("K", "k", "covar", "precision", "chol"):
            check_finite(f"reference.{f}", getattr(reference, f))
    if policy_term is not None:
        nu = np.asarray(policy_term.nu)
        if nu.shape != (B, T):
            raise ValueError(f"policy_term.nu must be {(B, T)}; got {nu.shape}")
        check_finite("policy_term.nu", nu)
        if np.any(nu < 0):
            raise ValueError("policy_term.nu must be >= 0")
        for f in ("K", "k", "precision"):
            check_finite(f"policy_term.policy.{f}", getattr(policy_term.policy, f))


def controller_batch(c: LinearGaussianController) -> LinearGaussianController:
    """Add a leading batch axis of size 1."""
    return LinearGaussianController(c.K[None], c.k[None], c.covar[None], c.chol[None], c.precision[None])


def dynamics_batch(d: LinearGaussianDynamics) -> LinearGaussianDynamics:
    """Add a leading batch axis of size 1."""
    return LinearGaussianDynamics(d.Fm[None], d.fv[None], d.covar[None], d.x0_mean[None], d.x0_covar[None])


# --------------------------------------------------------------------------- #
# Step-size adaptation
# --------------------------------------------------------------------------- #
def adapt_step_multiplier(
    previous: np.ndarray | float,
    predicted: np.ndarray | float,
    actual: np.ndarray | float,
    multiplier: np.ndarray | float,
    *,
    min_multiplier: float = 0.01,
    max_multiplier: float = 10.0,
) -> np.ndarray | float:
    """The KL step multiplier after one iteration.

    Models the cost improvement as ``I(eps) = a eps + b eps^2`` from the
    predicted improvement ``previous - predicted`` (the new controller under the
    old model) and the actual one ``previous - actual`` (under the new model);
    the maximizer is ``eps* = predicted_gain / (2 (predicted_gain - actual_gain)) eps``.
    The factor is clipped to ``[0.1, 5]`` and the multiplier to
    ``[min_multiplier, max_multiplier]``.

    Args:
        previous: Laplace cost of the previous controller under the previous model.
        predicted: Laplace cost of the sampled controller under the previous model.
        actual: Laplace cost of the sampled controller under the new model.
        multiplier: current step multiplier.

    All four may be arrays (one entry per condition).
    """
    predicted_gain = np.asarray(previous, float) - predicted
    actual_gain = np.asarray(previous, float) - actual
    factor = np.clip(predicted_gain / (2.0 * np.maximum(1e-4, predicted_gain - actual_gain)), 0.1, 5.0)
    out = np.clip(factor * multiplier, min_multiplier, max_multiplier)
    return float(out) if out.ndim == 0 else out
