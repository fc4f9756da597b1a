"""Tests of the peg_sort task: model, physics, task logic, Gymnasium env."""

from __future__ import annotations

import os
import warnings

from memgps.tasks import arm, peg_sort as ps  # first: it picks MUJOCO_GL before mujoco loads

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from armhelpers import gaussian_torques, min_jerk, site_positions, solve_ik, track_joints  # noqa: E402
from conftest import strict_check_env  # noqa: E402

from memgps.core.costs import ActionCost, CostSum, PointCost  # noqa: E402
from memgps.tasks.base import rollout  # noqa: E402
from memgps.tasks.env import make_env  # noqa: E402
from memgps.tasks.mujoco_task import MujocoTask  # noqa: E402
from memgps.tasks.peg_sort import HOLE_DEPTH, PR2_GAINS, PegSortCostConfig  # noqa: E402
from memgps.tasks.registry import build_task, register_envs  # noqa: E402

MOVED_HOLES = np.array([[0.70, 0.30, -0.55], [0.80, -0.20, -0.50]])


def peg(**options) -> MujocoTask:
    """The peg_sort task with these task options (the cue of each condition is its hole)."""
    return build_task("peg_sort", options)


def PegSortEnv(**kwargs):
    return make_env("peg_sort", **kwargs)


@pytest.fixture(scope="module")
def task() -> MujocoTask:
    return peg()


@pytest.fixture(scope="module")
def moved_task() -> MujocoTask:
    return peg(hole_positions=MOVED_HOLES)


# --------------------------------------------------------------------------- #
# Helpers: inverse kinematics and a hand-made insertion controller
# --------------------------------------------------------------------------- #
def vertical_peg(bottom: np.ndarray) -> np.ndarray:
    return np.concatenate([bottom, bottom + [0.0, 0.0, ps.PEG_LENGTH]])


def joint_reference(task: MujocoTask, goal: np.ndarray, clearance: float = 0.06) -> np.ndarray:
    """(T, 7) joint angles moving the (vertical) peg bottom from its start over
    ``goal`` (at ``clearance`` above the socket rims) and then down to ``goal``."""
    T = task.horizon
    start = task.initial_state(0)[ps.BOTTOM]
    rim = task.cues[:, 2].max() + HOLE_DEPTH
    above = np.array([goal[0], goal[1], max(rim + clearance, start[2])])
    t = np.arange(T)
    a = min_jerk((t - 1) / 45.0)[:, None]
    b = min_jerk((t - 50) / 35.0)[:, None]
    path = start + a * (above - start) + b * (goal - above)
    qs = np.empty((T, 7))
    q = task.initial_qpos[0].copy()
    for k in range(T):
        q, err = solve_ik(task.model, vertical_peg(path[k]), q, ps.PEG_SITES)
        assert err < 1e-6, f"goal {goal} is out of reach at step {k} (IK error {err:.2e})"
        qs[k] = q
    return qs


# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
def test_model_options_and_layout(task):
    m = task.model
    assert m.opt.timestep == pytest.approx(0.01)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert np.all(m.opt.gravity == 0.0)
    assert task.dt == pytest.approx(0.05) and task.horizon == 100
    assert (task.state_dim, task.action_dim, task.obs_dim, task.num_conditions) == (26, 7, 29, 2)
    assert tuple(m.joint(j).name for j in range(m.njnt)) == ps.JOINT_NAMES
    assert np.allclose(m.dof_armature, 0.04)
    assert np.allclose(m.dof_damping, [10, 10, 0.1, 1, 0.1, 0.1, 0.1])
    assert np.all(m.actuator_gear[:, 0] == 1.0)
    assert np.allclose(task.action_high, -task.action_low)
    assert task.action_high[0] == 100.0
    assert np.allclose(task.action_high, np.maximum(100 * PR2_GAINS / PR2_GAINS[0], 10.0), rtol=0.02)
    # PR2-like link lengths
    assert m.body("elbow_flex_link").pos[0] == pytest.approx(0.4)
    assert m.body("wrist_flex_link").pos[0] == pytest.approx(0.321)


def test_peg_and_hole_geometry(task):
    m = task.model
    assert np.allclose(m.site("peg_bottom").pos, [0, 0, -0.15])
    assert np.allclose(m.site("peg_top").pos, [0, 0, 0.15])
    peg = m.geom("peg")
    assert peg.size[0] == pytest.approx(ps.PEG_RADIUS)
    assert 2 * (peg.size[0] + peg.size[1]) == pytest.approx(ps.PEG_LENGTH)  # capsule tip to tip
    for hole in ps.HOLE_BODIES:
        walls = [m.geom(f"{hole}_wall_{s}") for s in ("px", "nx", "py", "ny")]
        for w in walls:  # walls from the hole bottom up to the depth
            assert w.pos[2] - w.size[2] == pytest.approx(0.0)
            assert w.pos[2] + w.size[2] == pytest.approx(HOLE_DEPTH)
        # the opening: inner faces at +-HOLE_HALF_WIDTH; outer faces at SOCKET_HALF_WIDTH
        assert walls[0].pos[0] - walls[0].size[0] == pytest.approx(ps.HOLE_HALF_WIDTH)
        assert walls[2].pos[1] - walls[2].size[1] == pytest.approx(ps.HOLE_HALF_WIDTH)
        assert walls[0].pos[0] + walls[0].size[0] == pytest.approx(ps.SOCKET_HALF_WIDTH)
    # every point outside a hole is farther than the depth from its bottom
    assert ps.SOCKET_HALF_WIDTH > HOLE_DEPTH
    assert ps.HOLE_HALF_WIDTH > 2 * ps.PEG_RADIUS


def test_only_the_peg_collides(task):
    m = task.model
    peg = m.geom("peg").id
    ct, ca = m.geom_contype, m.geom_conaffinity
    can = (ct[:, None] & ca[None, :]) | (ca[:, None] & ct[None, :])
    i, j = np.nonzero(np.triu(can, 1))
    assert len(i) > 0
    assert np.all((i == peg) | (j == peg)), "only pairs with the peg may collide"
    arm_bodies = {m.body(n).id for n in ("shoulder_pan_link", "upper_arm_link", "forearm_link", "gripper_link")}
    for g in range(m.ngeom):
        if m.geom_bodyid[g] in arm_bodies:
            assert ct[g] == 0 and ca[g] == 0
    others = {m.geom(g).name for g in np.concatenate([i, j]) if g != peg}
    assert "table_top" in others and "hole_left_floor" in others and "hole_right_wall_py" in others


# --------------------------------------------------------------------------- #
# Physics
# --------------------------------------------------------------------------- #
def test_jacobian_matches_mujoco_and_finite_differences(task):
    rng = np.random.default_rng(3)
    m = task.model
    d = mujoco.MjData(m)
    for _ in range(3):
        q = task.initial_qpos[0] + 0.3 * rng.standard_normal(7)
        t = peg(initial_qpos=q)
        system = t.make_system(1)
        system.reset(np.zeros(1, dtype=int))
        J = system.extras()["points_jacobian"][0]
        assert J.shape == (6, 26)
        assert np.all(J[:, 7:] == 0.0)
        # against MuJoCo's site Jacobians
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp = np.zeros((3, 7))
        for k, site in enumerate(ps.PEG_SITES):
            mujoco.mj_jacSite(m, d, jp, None, m.site(site).id)
            np.testing.assert_allclose(J[3 * k : 3 * k + 3, :7], jp, atol=1e-12)
        # the points move as the Jacobian predicts
        p = system.extras()["points"][0]
        np.testing.assert_allclose(p, site_positions(m, q, ps.PEG_SITES), atol=1e-12)
        dq = 1e-6 * rng.standard_normal(7)
        dp = site_positions(m, q + dq, ps.PEG_SITES) - site_positions(m, q, ps.PEG_SITES)
        np.testing.assert_allclose(dp, J[:, :7] @ dq, rtol=1e-4, atol=1e-12)
        # and a wrong Jacobian would be caught: dropping one column breaks it
        assert np.linalg.norm(J[:, 1:7] @ dq[1:] - dp) > 1e-3 * np.linalg.norm(dp)


def test_first_action_has_no_effect(task):
    conds = np.array([0, 1, 0])
    r_big = rollout(task, conds, lambda t, x, o: np.broadcast_to(task.action_high if t == 0 else 0.5 * PR2_GAINS, (3, 7)))
    r_zero = rollout(task, conds, lambda t, x, o: np.broadcast_to(0.0 if t == 0 else 0.5 * PR2_GAINS, (3, 7)))
    # the arm holds its pose during step 0 ...
    np.testing.assert_array_equal(r_big.states[:, 1, :7], r_big.states[:, 0, :7])
    np.testing.assert_array_equal(r_big.states[:, 1, 14:20], r_big.states[:, 0, 14:20])
    np.testing.assert_array_equal(r_big.states[:, 1, 7:14], 0.0)
    np.testing.assert_array_equal(r_big.states[:, 1, 20:26], 0.0)
    # ... whatever the first action was
    np.testing.assert_array_equal(r_big.states, r_zero.states)
    # and it does move afterwards
    assert np.abs(r_big.states[:, 2, :7] - r_big.states[:, 0, :7]).max() > 1e-4


def test_state_layout_and_point_velocities(task):
    r = rollout(task, np.array([0, 1]), gaussian_torques(0, 2))
    X = r.states
    np.testing.assert_array_equal(X[:, 0], np.broadcast_to(task.initial_state(0), (2, 26)))
    np.testing.assert_array_equal(X[:, :, 14:20], r.extras["points"])
    np.testing.assert_allclose(X[:, 1:, 20:26], np.diff(X[:, :, 14:20], axis=1) / task.dt, atol=1e-12)
    np.testing.assert_array_equal(X[:, 0, 20:26], 0.0)
    assert r.extras["points_jacobian"].shape == (2, 100, 6, 26)
    np.testing.assert_allclose(np.linalg.norm(X[:, :, 17:20] - X[:, :, 14:17], axis=-1), ps.PEG_LENGTH, atol=1e-9)


def test_observation_cue_only_at_first_step(task):
    r = rollout(task, np.array([0, 1, 1]), gaussian_torques(1, 3))
    O = r.observations
    np.testing.assert_array_equal(O[:, :, :26], r.states)
    np.testing.assert_array_equal(O[:, 0, 26:], task.cues[[0, 1, 1]])
    np.testing.assert_array_equal(O[:, 1:, 26:], 0.0)


def test_determinism(task):
    a = rollout(task, np.array([0, 1, 0, 1]), gaussian_torques(7, 4))
    b = rollout(task, np.array([0, 1, 0, 1]), gaussian_torques(7, 4))
    c = rollout(task, np.array([0, 1, 0, 1]), gaussian_torques(8, 4))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.extras["points_jacobian"], b.extras["points_jacobian"])
    assert not np.array_equal(a.states, c.states)


@pytest.mark.parametrize("nthread", [1, 2])
def test_batched_equals_sequential_mjdata(task, nthread):
    """The batched system steps exactly like one plain MjData per copy."""
    B, T = 5, 40
    rng = np.random.default_rng(11)
    U = 2.0 * PR2_GAINS * rng.standard_normal((B, T, 7))
    U[0] *= 40.0  # saturates: the clipping must agree as well
    system = MujocoTask(ps.spec(), nthread=nthread).make_system(B)
    system.reset(np.arange(B) % 2)
    X = np.empty((B, T, 26))
    for t in range(T):
        X[:, t] = system.state()
        system.step(t, U[:, t])
    m = task.model
    for b in range(B):
        d = mujoco.MjData(m)
        d.qpos[:] = task.initial_qpos[0]
        mujoco.mj_kinematics(m, d)
        for t in range(T):
            np.testing.assert_array_equal(X[b, t, :7], d.qpos)
            np.testing.assert_array_equal(X[b, t, 7:14], d.qvel)
            np.testing.assert_allclose(
                X[b, t, 14:20], np.concatenate([d.site("peg_bottom").xpos, d.site("peg_top").xpos]), atol=1e-15
            )
            d.ctrl[:] = 0.0 if t == 0 else np.clip(U[b, t], task.action_low, task.action_high)
            mujoco.mj_step(m, d, nstep=arm.SUBSTEPS)
            mujoco.mj_kinematics(m, d)
    assert np.abs(X[:, -1, :7] - X[:, 0, :7]).max() > 0.05  # it did move


def test_actions_beyond_the_limits_act_as_the_limits(task):
    rng = np.random.default_rng(4)
    signs = np.sign(rng.standard_normal((2, 100, 7)))
    a = rollout(task, np.array([0, 1]), lambda t, x, o: signs[:, t] * task.action_high)
    b = rollout(task, np.array([0, 1]), lambda t, x, o: signs[:, t] * task.action_high * 50.0)
    np.testing.assert_array_equal(a.states, b.states)


def test_bang_bang_torques_stay_stable(task):
    """At the torque limits, for a whole episode, nothing diverges."""
    rng = np.random.default_rng(5)
    signs = np.sign(rng.standard_normal((8, 100, 7)))
    r = rollout(task, np.arange(8) % 2, lambda t, x, o: signs[:, t] * task.action_high)
    assert np.all(np.isfinite(r.states))
    np.testing.assert_allclose(np.linalg.norm(r.states[:, :, 17:20] - r.states[:, :, 14:17], axis=-1), 0.3, atol=1e-9)


def test_divergence_is_reported(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the divergence to ./MUJOCO_LOG.TXT
    t = peg()
    t.model.actuator_ctrlrange[:] = [-1e5, 1e5]  # before the batch copies the model
    system = t.make_system(2)
    system.reset(np.array([0, 1]))
    with pytest.raises(RuntimeError, match="diverged"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for k in range(100):
                system.step(k, np.full((2, 7), 1e5) * (-1) ** k)
    system.reset(np.array([0, 1]))  # usable again
    system.step(0, np.zeros((2, 7)))
    np.testing.assert_array_equal(system.state()[:, :7], np.broadcast_to(t.initial_qpos[0], (2, 7)))


def test_bad_inputs(task):
    system = task.make_system(2)
    with pytest.raises(RuntimeError, match="reset"):
        system.state()
    with pytest.raises(ValueError):
        system.reset(np.array([0, 2]))
    system.reset(np.array([0, 1]))
    with pytest.raises(ValueError):
        system.step(1, np.zeros((2, 6)))
    with pytest.raises(ValueError):
        system.step(1, np.full((2, 7), np.nan))
    with pytest.raises(ValueError):
        peg(hole_positions=[[0.7, 0.2, -0.5]])
    with pytest.raises(ValueError, match="overlap"):
        peg(hole_positions=[[0.7, 0.1, -0.5], [0.7, -0.1, -0.5]])
    with pytest.raises(ValueError, match="initial_qpos must have 7 entries"):
        peg(initial_qpos=np.zeros(6))
    with pytest.raises(ValueError):
        task.initial_state(2)
    for bad in (0.0, float("inf"), True):
        with pytest.raises(ValueError, match="task_options.initial_action_var"):
            peg(initial_action_var=bad)
    with pytest.raises(ValueError, match="offscreen"):
        PegSortEnv(render_mode="rgb_array", width=1920, height=1080)


# --------------------------------------------------------------------------- #
# Hole positions, metric, and physical solvability
# --------------------------------------------------------------------------- #
def test_default_holes_and_reach(task):
    np.testing.assert_allclose(task.cues, [[0.75, 0.25, -0.52], [0.75, -0.25, -0.52]])
    start = task.initial_state(0)[ps.BOTTOM]
    for h in task.cues:
        assert 0.3 <= np.linalg.norm(h - start) <= 0.5
    # the peg starts vertical, above the socket rims
    x0 = task.initial_state(0)
    np.testing.assert_allclose(x0[17:20] - x0[14:17], [0, 0, ps.PEG_LENGTH], atol=1e-3)
    assert x0[16] > task.cues[:, 2].max() + HOLE_DEPTH + 0.05


def test_hole_positions_move_the_geometry(moved_task):
    m = moved_task.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(moved_task.cues, MOVED_HOLES)
    for name, h in zip(ps.HOLE_BODIES, MOVED_HOLES):
        np.testing.assert_allclose(d.site(f"{name}_bottom").xpos, h, atol=1e-12)
        floor = d.geom(f"{name}_floor")
        np.testing.assert_allclose(floor.xpos + [0, 0, m.geom(f"{name}_floor").size[2]], h, atol=1e-12)
    table_top = d.geom("table_top").xpos[2] + m.geom("table_top").size[2]
    assert table_top == pytest.approx(MOVED_HOLES[:, 2].min() - 2 * m.geom("hole_left_floor").size[2])
    # the cue and the cost follow the holes
    np.testing.assert_array_equal(moved_task.make_system(1).cues, MOVED_HOLES)
    np.testing.assert_allclose(moved_task.targets[1], np.concatenate([MOVED_HOLES[1], MOVED_HOLES[1] + [0, 0, 0.3]]))


@pytest.mark.parametrize("which", ["default", "moved"])
def test_metric_is_zero_with_peg_at_hole_bottom(task, moved_task, which):
    t0 = task if which == "default" else moved_task
    for c in range(2):
        q, err = solve_ik(t0.model, t0.targets[c], t0.initial_qpos[0], ps.PEG_SITES)
        assert err < 1e-8
        placed = peg(hole_positions=t0.cues, initial_qpos=q)
        X = np.broadcast_to(placed.initial_state(c), (1, 100, 26))
        assert t0.distance(X, np.array([c]))[0] < 1e-8
        assert t0.success(X, np.array([c]))[0]
        other = 1 - c
        assert t0.distance(X, np.array([other]))[0] > 0.4
        assert not t0.success(X, np.array([other]))[0]
        np.testing.assert_array_equal(t0.trace_points(X), X[..., 14:17])


@pytest.mark.parametrize("which", ["default", "moved"])
def test_hand_made_controller_inserts_the_peg(task, moved_task, which):
    """A joint PD tracking an IK path puts the peg into each hole: the task is
    physically solvable, and the holes are where the metric says."""
    t0 = task if which == "default" else moved_task
    goals = t0.cues + [0.0, 0.0, 0.005]
    qref = np.stack([joint_reference(t0, g) for g in goals])
    X = track_joints(t0, qref, np.arange(len(qref)) % t0.num_conditions)
    conds = np.array([0, 1])
    dist = t0.distance(X, conds)
    assert np.all(dist < 0.02), dist
    assert np.all(t0.success(X, conds))
    bottom = X[:, -1, ps.BOTTOM]
    inside = np.abs(bottom[:, :2] - t0.cues[:, :2]).max(axis=1) < ps.HOLE_HALF_WIDTH
    below_rim = bottom[:, 2] < t0.cues[:, 2] + HOLE_DEPTH - 0.05
    assert np.all(inside & below_rim)
    assert np.all(bottom[:, 2] > t0.cues[:, 2] - 0.005)  # resting on, not through, the floor


def test_walls_and_table_are_solid(task):
    """Aimed at the hole bottom height but into a socket wall, or at the table
    between the sockets, the peg is stopped on top and the metric says failure."""
    h = task.cues
    into_wall = h[0] + [0.0, 0.095, 0.0]  # under the outer wall of the left socket
    on_table = np.array([h[0, 0], 0.0, h[0, 2]])  # between the sockets, at the hole-bottom height
    qref = np.stack([joint_reference(task, into_wall), joint_reference(task, on_table)])
    X = track_joints(task, qref, np.arange(len(qref)) % task.num_conditions)
    bottom = X[:, -1, ps.BOTTOM]
    rim = h[0, 2] + HOLE_DEPTH
    table_top = h[0, 2] - 2 * task.model.geom("hole_left_floor").size[2]
    assert bottom[0, 2] > rim - 0.01, "the peg went through the socket wall"
    assert bottom[1, 2] > table_top - 0.01, "the peg went through the table"
    assert np.abs(bottom[1, 2] - table_top) < 0.02  # it did reach the table
    assert not task.success(X[:1], np.array([0]))[0]
    assert task.distance(X[1:], np.array([0]))[0] > HOLE_DEPTH


def test_initial_controller_holds_the_start_pose(task):
    """The reference's init_lqr teacher: zero action at x0, and under its own
    exploration noise the arm stays near the start, well inside the torque limits."""
    c = task.initial_controller(0)
    assert (c.T, c.dU, c.dX) == (100, 7, 26)
    x0 = task.initial_state(0)
    np.testing.assert_allclose(c.act(0, x0[None]), 0.0, atol=1e-9)
    assert np.abs(c.chol).max() <= np.sqrt(task.initial_action_var) + 1e-9
    rng = np.random.default_rng(0)
    B = 10
    r = rollout(task, np.arange(B) % 2, lambda t, x, o: c.act(t, x, rng.standard_normal((B, 7))))
    drift = np.linalg.norm(r.states[:, :, ps.BOTTOM] - x0[ps.BOTTOM], axis=-1)
    assert drift.max() < 0.3
    assert np.mean(np.abs(r.actions) > task.action_high) < 1e-3  # hardly ever clipped
    # without feedback the same noise lets the arm wander much farther
    zero_gain = rollout(task, np.arange(B) % 2, lambda t, x, o: rng.standard_normal((B, 7)))
    assert np.linalg.norm(zero_gain.states[:, -1, ps.BOTTOM] - x0[ps.BOTTOM], axis=-1).mean() > 2 * drift[:, -1].mean()


def test_landmarks(task):
    marks = task.landmarks()
    np.testing.assert_array_equal(marks["hole_left"], task.cues[:1])
    np.testing.assert_array_equal(marks["hole_right"], task.cues[1:])
    np.testing.assert_allclose(marks["start"][0], task.initial_state(0)[14:17])


# --------------------------------------------------------------------------- #
# Cost
# --------------------------------------------------------------------------- #
def test_cost_structure_defaults(task):
    cost = task.cost(0)
    assert isinstance(cost, CostSum) and len(cost.terms) == 3
    running, final, action = cost.terms
    assert isinstance(running, PointCost) and isinstance(final, PointCost) and isinstance(action, ActionCost)
    np.testing.assert_array_equal(running.weights, [2, 2, 1, 2, 2, 1])
    assert (running.penalty.kind, running.penalty.l2, running.penalty.l1, running.penalty.alpha) == ("logl2", 10, 0.1, 1e-5)
    assert running.ramp.kind == "constant"
    assert (final.penalty.kind, final.penalty.l2, final.penalty.l1, final.penalty.alpha) == ("logl2", 0.0, 1.0, 1e-5)
    assert (final.ramp.kind, final.ramp.final_multiplier) == ("final_only", 10.0)
    np.testing.assert_allclose(action.weights, 1e-3 / PR2_GAINS)
    assert running.points_key == "points" and running.jacobian_key == "points_jacobian"
    np.testing.assert_allclose(running.target, [0.75, 0.25, -0.52, 0.75, 0.25, -0.22])
    # overridable
    t2 = peg(cost_config=PegSortCostConfig(l2=3.0, action_weights=(1.0,) * 7))
    assert peg(cost_config={"l2": 3.0}).cost(1).terms[0].penalty.l2 == 3.0  # a table in TOML
    assert t2.cost(1).terms[0].penalty.l2 == 3.0
    np.testing.assert_array_equal(t2.cost(1).terms[2].weights, np.ones(7))


def test_cost_on_rollout_is_finite_and_its_gradient_matches_finite_differences(task):
    r = rollout(task, np.array([0, 1]), gaussian_torques(2, 2))
    m = task.model
    for b, c in enumerate(r.conditions):
        cost = task.cost(int(c))
        X, U = r.states[b : b + 1], r.actions[b : b + 1]
        extras = {k: v[b : b + 1] for k, v in r.extras.items()}
        e = cost.evaluate(X, U, extras)
        for arr in (e.l, e.lx, e.lu, e.lxx, e.luu):
            assert np.all(np.isfinite(arr))
        assert np.all(e.lx[..., 7:] == 0.0)
        rng = np.random.default_rng(b)
        for t in (30, task.horizon - 1):  # a running step, and the final one
            dq = rng.standard_normal(7)
            eps = 1e-6
            values = []
            for sgn in (1.0, -1.0):
                pts = extras["points"].copy()
                pts[0, t] = site_positions(m, X[0, t, :7] + sgn * eps * dq, ps.PEG_SITES)
                values.append(cost.evaluate(X, U, {**extras, "points": pts}).l[0, t])
            fd = (values[0] - values[1]) / (2 * eps)
            np.testing.assert_allclose(e.lx[0, t, :7] @ dq, fd, rtol=1e-5, atol=1e-7)


def test_distance_is_at_the_last_step(task):
    X = np.zeros((2, 100, 26))
    X[:, :, 14:17] = 5.0  # far away except at the end
    X[:, -1, 14:17] = task.cues + [0.0, 0.0, 0.05]
    np.testing.assert_allclose(task.distance(X, np.array([0, 1])), 0.05)
    assert task.success_threshold == HOLE_DEPTH


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #


def test_env_passes_check_env():
    env = PegSortEnv()
    strict_check_env(env.unwrapped)
    env.close()


def test_env_episode_and_reward():
    env = PegSortEnv()
    obs, info = env.reset(seed=0, options={"condition": 1})
    assert obs.shape == (29,) and obs.dtype == np.float64
    np.testing.assert_array_equal(obs[26:], env.unwrapped.task.cues[1])
    assert env.action_space.shape == (7,)
    np.testing.assert_array_equal(env.action_space.high, env.unwrapped.task.action_high)
    rng = np.random.default_rng(0)
    total, steps, truncated = 0.0, 0, False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(0.1 * PR2_GAINS * rng.standard_normal(7))
        assert not terminated and np.isfinite(reward)
        if steps == 0:
            np.testing.assert_array_equal(obs[26:], 0.0)
        total += reward
        steps += 1
    assert steps == 100
    assert "distance" in info and info["success"] == (info["distance"] < HOLE_DEPTH)
    assert np.isfinite(total)


def test_gym_make_after_register():
    register_envs()
    register_envs()  # idempotent
    env = gym.make("memgps/PegSort-v0", hole_positions=MOVED_HOLES)
    obs, _ = env.reset(seed=1, options={"condition": 0})
    np.testing.assert_allclose(obs[26:], MOVED_HOLES[0])
    env.close()


def _renderer_or_skip() -> None:
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        mujoco.Renderer(model, 8, 8).close()
    except Exception as err:  # no usable GL backend here
        pytest.skip(f"no offscreen renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err}")


def project(model: mujoco.MjModel, data: mujoco.MjData, camera: str, points: np.ndarray, H: int, W: int) -> np.ndarray:
    """(N, 2) pixel (column, row) of world points seen by a fixed camera."""
    cam = data.camera(camera)
    pc = (np.asarray(points) - cam.xpos) @ cam.xmat.reshape(3, 3)  # camera frame; it looks along -z
    f = 0.5 * H / np.tan(np.deg2rad(model.camera(camera).fovy[0]) / 2)
    return np.stack([W / 2 + f * pc[:, 0] / -pc[:, 2], H / 2 - f * pc[:, 1] / -pc[:, 2]], axis=1)


def test_rgb_array_rendering_and_check_env():
    _renderer_or_skip()
    H, W = 120, 160
    env = PegSortEnv(render_mode="rgb_array", width=W, height=H)
    env.reset(seed=0, options={"condition": 0})
    img = env.render()
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    # the overview camera shows the arm, the peg and both sockets: key points
    # project into the frame, and the pixels there have the right colours
    task = env.unwrapped.task
    m, d = task.model, mujoco.MjData(task.model)
    d.qpos[:] = task.initial_qpos[0]
    mujoco.mj_forward(m, d)
    h = task.cues
    rim = np.array([0.0975, 0.0, HOLE_DEPTH])  # on top of the +x wall
    peg_mid = d.body("peg").xpos
    keys = np.array([d.body("shoulder_lift_link").xpos, d.body("elbow_flex_link").xpos, peg_mid, h[0] + rim, h[1] + rim])
    uv = project(m, d, "overview", keys, H, W)
    assert np.all((uv > 4) & (uv < [W - 4, H - 4])), uv
    rgb = img[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(int)
    r, g, b = rgb.T
    assert r[2] > g[2] and r[2] > b[2], "the peg (orange) is not where the camera should see it"
    assert g[3] > r[3] and g[3] > b[3], "the left socket (green) is not where the camera should see it"
    assert b[4] > r[4] and b[4] > g[4], "the right socket (blue) is not where the camera should see it"
    for _ in range(5):  # the arm moves from the second step on
        env.step(0.3 * env.unwrapped.task.action_high)
    moved = env.render()
    assert np.abs(moved.astype(int) - img).sum(axis=-1).astype(bool).mean() > 0.005
    strict_check_env(env.unwrapped)
    env.close()
    assert PegSortEnv().render() is None
