"""Test helpers for the tasks on the 7-DOF arm (peg_sort, cubby): random
torques, forward and inverse kinematics of tracked sites, smooth paths, and
joint-space PD tracking on a task's batched system."""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco loads

import mujoco  # noqa: E402
import numpy as np  # noqa: E402


def gaussian_torques(seed: int, B: int, scale: float = 1.0):
    """A controller of Gaussian torques scaled by ``PR2_GAINS``."""
    rng = np.random.default_rng(seed)
    return lambda t, x, o: scale * arm.PR2_GAINS * rng.standard_normal((B, 7))


def site_positions(model: mujoco.MjModel, q: np.ndarray, sites) -> np.ndarray:
    """``(3 S,)`` the sites' positions at joint angles ``q``, by plain forward kinematics."""
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    return np.concatenate([d.site(s).xpos for s in sites])


def solve_ik(model: mujoco.MjModel, target: np.ndarray, q: np.ndarray, sites, iters: int = 200) -> tuple[np.ndarray, float]:
    """Damped least squares on the sites' coordinates, within joint limits;
    the joint angles and the final error."""
    d = mujoco.MjData(model)
    ids = [model.site(s).id for s in sites]
    lo, hi = model.jnt_range.T.copy()
    free = ~model.jnt_limited.astype(bool)
    lo[free], hi[free] = -np.inf, np.inf
    jp = np.zeros((3, model.nv))
    n = 3 * len(ids)
    J = np.zeros((n, model.nv))
    q = np.array(q, dtype=float)
    e = np.zeros(n)
    for _ in range(iters):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        e = target - np.concatenate([d.site_xpos[i] for i in ids])
        if np.linalg.norm(e) < 1e-10:
            break
        for k, i in enumerate(ids):
            mujoco.mj_jacSite(model, d, jp, None, i)
            J[3 * k : 3 * k + 3] = jp
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(n), e), lo, hi)
    return q, float(np.linalg.norm(e))


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile from 0 to 1 over ``s`` in [0, 1] (clipped)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def track_joints(task, qref: np.ndarray, conditions: np.ndarray, kp: float = 30.0, kd: float = 6.0,
                 observations: bool = False):
    """Joint PD (gains scaled by PR2_GAINS) tracking ``qref`` (B, T, 7) on the
    task's batched system, copy ``b`` on ``conditions[b]``; the states (B, T, 26)
    (and the observations (B, T, dO), with ``observations``)."""
    B, T = qref.shape[:2]
    system = task.make_system(B)
    system.reset(conditions)
    X = np.empty((B, T, task.state_dim))
    O = np.empty((B, T, task.obs_dim))
    for t in range(T):
        X[:, t] = system.state()
        O[:, t] = system.observation(t)
        nxt = min(t + 1, T - 1)
        qd_ref = (qref[:, nxt] - qref[:, t]) / task.dt
        u = arm.PR2_GAINS * (kp * (qref[:, nxt] - X[:, t, :7]) + kd * (qd_ref - X[:, t, 7:14]))
        if t + 1 < T:
            system.step(t, u)
    return (X, O) if observations else X
