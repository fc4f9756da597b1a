"""Initial linear-Gaussian controllers.

* :func:`init_lqr`: a time-varying stabilizer around ``x0`` from LQR on a
  guessed double-integrator model (state ``[q (dU), qdot (dU), rest]``).
* :func:`init_pd`: a PD pull towards ``x0`` with constant covariance.
* :func:`constant_controller`: open-loop Gaussian noise around a constant.

On a memory-augmented system, build these on the *physical* system and pad
them with :func:`memgps.core.memory.pad_controller`: the double-integrator
guess assumes that the first ``dU`` states are the actuated positions, which
is no longer true once the action includes memory writes.
"""

from __future__ import annotations

import numpy as np

from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import backward_pass


def lqr_gains(
    Fm: np.ndarray, fv: np.ndarray, C: np.ndarray, c: np.ndarray
) -> LinearGaussianController:
    """Plain finite-horizon LQR on known linear dynamics and quadratic cost.

    Minimizes ``sum_t 0.5 y_t^T C_t y_t + c_t^T y_t`` with
    ``x_{t+1} = Fm_t y_t + fv_t``, ``y = [x; u]``, from ``V_T = 0``. The
    controller's covariance is ``Q_uu^{-1}`` (the maximum-entropy solution).

    Args:
        Fm: ``(T, dX, dX+dU)``; fv: ``(T, dX)``; C: ``(T, D, D)``; c: ``(T, D)``.

    Raises:
        ValueError: if ``Q_uu`` is not positive definite at some step.
    """
    T, dX, D = Fm.shape
    zeros = np.zeros((1, dX))
    dyn = LinearGaussianDynamics(Fm[None], fv[None], np.zeros((1, T, dX, dX)), zeros, np.zeros((1, dX, dX)))
    ctrl, failed = backward_pass(dyn, C[None], c[None])
    if failed[0]:
        raise ValueError("lqr_gains: Q_uu is not positive definite; the cost needs positive curvature in u")
    return ctrl[0]


def double_integrator_guess(
    dX: int, dU: int, dt: float, T: int, gains: np.ndarray | float = 1.0, acc: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """A guessed model for a state laid out as ``[q (dU), qdot (dU), rest]``.

    ``q' = q + dt qdot + dt^2 g u + dt^2 a``, ``qdot' = qdot + dt g u + dt a``;
    the remaining state rows are zero.

    Returns:
        ``Fm (T, dX, dX+dU)``, ``fv (T, dX)``.
    """
    if dX < 2 * dU:
        raise ValueError(
            f"double_integrator_guess needs dX >= 2*dU (positions then velocities); got dX={dX}, dU={dU}"
        )
    g = np.broadcast_to(np.asarray(gains, float), (dU,))
    a = np.broadcast_to(np.asarray(acc, float), (dU,))
    F = np.zeros((dX, dX + dU))
    f = np.zeros(dX)
    I = np.eye(dU)
    F[:dU, :dU] = I
    F[:dU, dU : 2 * dU] = dt * I
    F[:dU, dX:] = dt**2 * np.diag(g)
    F[dU : 2 * dU, dU : 2 * dU] = I
    F[dU : 2 * dU, dX:] = dt * np.diag(g)
    f[:dU] = dt**2 * a
    f[dU : 2 * dU] = dt * a
    return np.broadcast_to(F, (T, dX, dX + dU)).copy(), np.broadcast_to(f, (T, dX)).copy()


def init_lqr(
    x0: np.ndarray,
    dU: int,
    T: int,
    dt: float,
    *,
    init_var: float = 1.0,
    stiffness: float = 1.0,
    stiffness_vel: float = 0.5,
    final_weight: float = 1.0,
    init_gains: np.ndarray | float = 1.0,
    init_acc: np.ndarray | float = 0.0,
) -> LinearGaussianController:
    """A time-varying stabilizer around ``x0`` from LQR on a guessed model.

    The state must be laid out ``[q (dU), qdot (dU), rest]``. The cost is
    ``0.5 (y - [x0; 0])^T L (y - [x0; 0])`` with
    ``L = diag(stiffness, stiffness*stiffness_vel, 0, 1) / init_var`` (blocks of
    ``dU, dU, dX-2dU, dU``), multiplied by ``final_weight`` at the last step.
    Scaling the cost by ``1/init_var`` leaves the gains unchanged and bounds the
    exploration variance by ``init_var`` (``Q_uu >= I/init_var``).

    Args:
        x0: ``(dX,)`` the state to hold.
        dU: action dimension; T: horizon; dt: seconds per step.
        init_var, stiffness, stiffness_vel, final_weight: see above.
        init_gains: ``(dU,)`` guessed action-to-acceleration gains.
        init_acc: ``(dU,)`` guessed constant acceleration.
    """
    x0 = np.asarray(x0, float)
    dX = x0.shape[0]
    Fm, fv = double_integrator_guess(dX, dU, dt, T, init_gains, init_acc)
    diag = np.concatenate(
        [
            np.full(dU, stiffness),
            np.full(dU, stiffness * stiffness_vel),
            np.zeros(dX - 2 * dU),
            np.ones(dU),
        ]
    ) / init_var
    L = np.broadcast_to(np.diag(diag), (T, dX + dU, dX + dU)).copy()
    L[-1] *= final_weight
    y0 = np.concatenate([x0, np.zeros(dU)])
    l = -np.einsum("tij,j->ti", L, y0)
    return lqr_gains(Fm, fv, L, l)


def init_pd(
    x0: np.ndarray,
    dU: int,
    T: int,
    *,
    init_var: float = 10.0,
    pos_gains: float = 10.0,
    vel_gains_mult: float = 0.01,
    num_positions: int | None = None,
) -> LinearGaussianController:
    """A PD pull towards ``x0``: ``u = K (x - x0)`` with
    ``K = -pos_gains [I, vel_gains_mult I, 0]`` and covariance ``init_var I``.

    Args:
        x0: ``(dX,)``; dU: action dimension; T: horizon.
        init_var: exploration variance.
        pos_gains: position gain (0 gives pure noise around ``u = 0``).
        vel_gains_mult: velocity gain as a multiple of the position gain.
        num_positions: ``dQ``, the number of positions (default ``dU``); the
            state is ``[q (dQ), qdot (dQ), rest]`` and the first ``dU``
            positions are actuated.
    """
    x0 = np.asarray(x0, float)
    dX = x0.shape[0]
    dQ = dU if num_positions is None else num_positions
    if dQ < dU:
        raise ValueError(f"num_positions ({dQ}) must be >= dU ({dU})")
    Kt = np.zeros((dU, dX))
    Kt[:, :dU] = -pos_gains * np.eye(dU)
    if dX >= dQ + dU:
        Kt[:, dQ : dQ + dU] = -pos_gains * vel_gains_mult * np.eye(dU)
    K = np.broadcast_to(Kt, (T, dU, dX)).copy()
    k = np.broadcast_to(-Kt @ x0, (T, dU)).copy()
    covar = np.broadcast_to(init_var * np.eye(dU), (T, dU, dU)).copy()
    return LinearGaussianController.from_covariance(K, k, covar)


def constant_controller(
    dX: int, dU: int, T: int, *, mean: np.ndarray | float = 0.0, variance: float = 1.0
) -> LinearGaussianController:
    """Open-loop ``N(mean, variance I)`` at every step, with no feedback."""
    K = np.zeros((T, dU, dX))
    k = np.broadcast_to(np.asarray(mean, float), (T, dU)).copy()
    covar = np.broadcast_to(variance * np.eye(dU), (T, dU, dU)).copy()
    return LinearGaussianController.from_covariance(K, k, covar)
