"""Tests of the cubby task: model, physics, task logic, Gymnasium env, a training smoke run."""

from __future__ import annotations

import os

from memgps.tasks import arm, cubby as cb  # first: it picks MUJOCO_GL before mujoco loads

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from armhelpers import gaussian_torques, min_jerk, site_positions, solve_ik, track_joints  # noqa: E402
from conftest import strict_check_env  # noqa: E402

from memgps.core.costs import ActionCost, CostSum, PointCost  # noqa: E402
from memgps.tasks.arm import PR2_GAINS  # noqa: E402
from memgps.tasks.base import rollout  # noqa: E402
from memgps.tasks.cubby import CONDITIONS  # noqa: E402
from memgps.tasks.env import make_env  # noqa: E402
from memgps.tasks.mujoco_task import MujocoTask  # noqa: E402
from memgps.tasks.registry import build_task  # noqa: E402

M = len(CONDITIONS)


def CubbyTask(**options) -> MujocoTask:
    """The cubby task with these task options."""
    return build_task("cubby", options)


def CubbyEnv(**kwargs):
    return make_env("cubby", **kwargs)


@pytest.fixture(scope="module")
def task() -> MujocoTask:
    return CubbyTask()


def roll_angle(states: np.ndarray) -> np.ndarray:
    """The object's roll (degrees) about +x from the points: 0 axis up, 90 axis along -y."""
    a = states[..., cb.TOP] - states[..., cb.BOTTOM]
    return np.degrees(np.arctan2(-a[..., 1], a[..., 2]))


# --------------------------------------------------------------------------- #
# Helpers: inverse kinematics and a scripted push through the slot
# --------------------------------------------------------------------------- #
TRACKING_KP = 60.0
"""Joint PD stiffness of the scripted pushes (twice armhelpers' default): the
heavy bottle, rolled, would otherwise lag the path by a centimetre and touch
the mouth's walls."""


def ik_path(task: MujocoTask, centres: np.ndarray, rolls: np.ndarray) -> np.ndarray:
    """(T, 7) joint angles putting the object's centre at ``centres`` (T, 3)
    with its axis rolled ``rolls`` (T,) radians about +x (0: up), each step's
    inverse kinematics started from the previous step's answer."""
    g = cb.GEOMETRY
    qs = np.empty((len(centres), 7))
    q = task.initial_qpos[0].copy()
    for k, (centre, theta) in enumerate(zip(centres, rolls)):
        axis = np.array([0.0, -np.sin(theta), np.cos(theta)])
        q, err = solve_ik(task.model, np.concatenate([centre - g.point_offset * axis, centre + g.point_offset * axis]), q,
                          cb.POINT_SITES)
        assert err < 1e-6, f"the path is out of reach at step {k} (IK error {err:.2e})"
        qs[k] = q
    return qs


def start_centre(task: MujocoTask) -> np.ndarray:
    x0 = task.initial_state(0)
    return 0.5 * (x0[cb.BOTTOM] + x0[cb.TOP])


def joint_reference(task: MujocoTask, final_roll: float, T: int | None = None) -> np.ndarray:
    """(T, 7) joint angles rolling the object from its start roll to
    ``final_roll`` (radians about +x) in the first 25 steps while pushing its
    centre from the start to the target centre along x (steps 20 to 70)."""
    t = np.arange(T or task.horizon)
    roll0 = np.radians(roll_angle(task.initial_state(0)))
    start, goal = start_centre(task), cb.GEOMETRY.target_center()
    rolls = roll0 + min_jerk((t - 1) / 25.0) * (final_roll - roll0)
    centres = start + min_jerk((t - 20) / 50.0)[:, None] * (goal - start)
    return ik_path(task, centres, rolls)


@pytest.fixture(scope="module")
def scripted(task):
    """Every condition pushed with the right roll (copies 0-3) and with the
    wrong one (copies 4-7): the states and the conditions."""
    g = cb.GEOMETRY
    right = [g.target_roll(o, s) for o, s in CONDITIONS]
    # the wrong roll: the one the same object needs in the other slot
    wrong = [g.target_roll(o, "vertical" if s == "horizontal" else "horizontal") for o, s in CONDITIONS]
    references = {r: joint_reference(task, np.radians(r)) for r in set(right + wrong)}
    qref = np.stack([references[r] for r in right] + [references[r] for r in wrong])
    conditions = np.concatenate([np.arange(M), np.arange(M)])
    return track_joints(task, qref, conditions, kp=TRACKING_KP), conditions


# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
def test_conditions_share_one_layout_and_differ_where_they_should(task):
    assert (task.state_dim, task.action_dim, task.obs_dim, task.num_conditions) == (26, 7, 28, 4)
    assert task.dt == pytest.approx(0.05) and task.horizon == 100
    models = task.models
    assert len(models) == 4
    for m in models[1:]:
        for size in ("nq", "nv", "nu", "nbody", "ngeom", "nsite"):
            assert getattr(m, size) == getattr(models[0], size)
    obj = [m.geom("object") for m in models]
    # the object: a plate (box) or a bottle (capsule), of different masses
    kinds = [int(g.type[0]) for g in obj]
    assert kinds == [mujoco.mjtGeom.mjGEOM_BOX] * 2 + [mujoco.mjtGeom.mjGEOM_CAPSULE] * 2
    mass = [m.body("object").mass[0] for m in models]
    assert mass[0] == pytest.approx(cb.GEOMETRY.plate_mass) and mass[2] == pytest.approx(cb.GEOMETRY.bottle_mass)
    assert mass[2] > 2 * mass[0]
    # the vertical cubby is the horizontal one turned 90 degrees about x
    q_h, q_v = models[0].body("cubby").quat, models[1].body("cubby").quat
    np.testing.assert_allclose(q_h, [1, 0, 0, 0])
    np.testing.assert_allclose(q_v, [np.sqrt(0.5), np.sqrt(0.5), 0, 0])
    # the points sit at the same place in the gripper's frame for both objects
    for name in cb.POINT_SITES:
        np.testing.assert_array_equal(models[0].site(name).pos, models[2].site(name).pos)
    np.testing.assert_array_equal(models[0].body("object").pos, models[2].body("object").pos)


def test_only_the_object_collides_with_the_cubby(task):
    for m in task.models:
        obj = m.geom("object").id
        ct, ca = m.geom_contype, m.geom_conaffinity
        can = (ct[:, None] & ca[None, :]) | (ca[:, None] & ct[None, :])
        i, j = np.nonzero(np.triu(can, 1))
        assert np.all((i == obj) | (j == obj)), "only pairs with the object may collide"
        others = {m.geom(g).name for g in np.concatenate([i, j]) if g != obj}
        assert others == {m.geom(g).name for g in range(m.ngeom) if m.geom(g).name.startswith("cubby_")}


def test_what_fits_through_the_slot(task):
    """Cross-sections: the flat plate and the lying bottle fit the horizontal
    slot only, the plate on edge and the upright bottle the vertical one; the
    mouth admits both, aligned with one of its arms."""
    g = cb.GEOMETRY
    plate = (g.plate_size[1], g.plate_size[2])  # (across the tool axis, along the object axis)
    bottle = (2 * g.bottle_radius, g.bottle_length)
    slot = {"horizontal": (g.slot_length, g.slot_width), "vertical": (g.slot_width, g.slot_length)}  # (y, z)

    def fits(section, roll, slot_name):
        y, z = (section[0], section[1]) if not roll else (section[1], section[0])
        return y < slot[slot_name][0] and z < slot[slot_name][1]

    for obj, section in (("plate", plate), ("bottle", bottle)):
        for slot_name in slot:
            roll = cb.needs_roll(obj, slot_name)
            assert fits(section, roll, slot_name) and not fits(section, not roll, slot_name), (obj, slot_name)
    # the mouth's cross admits either object in either orientation, aligned
    # with an arm, but not rolled 45 degrees (the sections' corners outside it)
    arm_long, arm_short = g.mouth_length, g.mouth_width
    for section in (plate, bottle):
        assert max(section) < arm_long and min(section) < arm_short

    def inside_cross(points):
        y, z = np.abs(points).T
        return ((y <= 0.5 * arm_long) & (z <= 0.5 * arm_short)) | ((y <= 0.5 * arm_short) & (z <= 0.5 * arm_long))

    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    # points of each section's outline (y, z): the plate's corners, the bottle's tip
    outlines = {"plate": [[0.5 * plate[0], 0.5 * plate[1]], [-0.5 * plate[0], 0.5 * plate[1]]],
                "bottle": [[0.0, 0.5 * bottle[1]]]}
    for name, points in outlines.items():
        rolled = np.array(points) @ np.array([[c, s], [-s, c]])  # rolled 45 degrees
        assert not np.all(inside_cross(rolled)), name
    assert cb.needs_roll("plate", "vertical") and cb.needs_roll("bottle", "horizontal")
    assert not cb.needs_roll("plate", "horizontal") and not cb.needs_roll("bottle", "vertical")


# --------------------------------------------------------------------------- #
# Physics and observation
# --------------------------------------------------------------------------- #
def test_initial_states_are_identical_and_the_first_action_has_no_effect(task):
    conds = np.arange(M)
    big = rollout(task, conds, lambda t, x, o: np.broadcast_to(task.action_high if t == 0 else 0.3 * PR2_GAINS, (M, 7)))
    zero = rollout(task, conds, lambda t, x, o: np.broadcast_to(0.0 if t == 0 else 0.3 * PR2_GAINS, (M, 7)))
    X = big.states
    # every condition starts in the same state, and stays there during step 0
    np.testing.assert_array_equal(X[:, 0], np.broadcast_to(task.initial_state(0), (M, 26)))
    np.testing.assert_array_equal(X[:, 1], X[:, 0])
    np.testing.assert_array_equal(big.states, zero.states)
    # the same torques move the plate and the heavier bottle differently
    assert np.abs(X[0, 5] - X[2, 5]).max() > 1e-3
    np.testing.assert_array_equal(X[0, :5], X[1, :5])  # same object, no contact yet: same motion


def test_cue_only_at_the_first_step(task):
    conds = np.array([0, 1, 2, 3, 2])
    r = rollout(task, conds, gaussian_torques(1, 5))
    O = r.observations
    np.testing.assert_array_equal(O[:, :, :26], r.states)
    np.testing.assert_array_equal(O[:, 0, 26:], [[-1, -1], [-1, 1], [1, -1], [1, 1], [1, -1]])
    np.testing.assert_array_equal(O[:, 1:, 26:], 0.0)
    # the cue tells the conditions apart; the rest of the first observation does not
    assert len({tuple(o) for o in O[:4, 0, 26:]}) == 4
    assert len({tuple(o) for o in O[:4, 0, :26]}) == 1


def test_state_layout_and_point_velocities(task):
    r = rollout(task, np.arange(M), gaussian_torques(0, M))
    X = r.states
    np.testing.assert_array_equal(X[:, :, 14:20], r.extras["points"])
    np.testing.assert_allclose(X[:, 1:, 20:26], np.diff(X[:, :, 14:20], axis=1) / task.dt, atol=1e-12)
    np.testing.assert_array_equal(X[:, 0, 20:26], 0.0)
    assert r.extras["points_jacobian"].shape == (M, 100, 6, 26)
    spacing = np.linalg.norm(X[:, :, cb.TOP] - X[:, :, cb.BOTTOM], axis=-1)
    np.testing.assert_allclose(spacing, 2 * cb.GEOMETRY.point_offset, atol=1e-9)  # rigidly held


def test_determinism_and_mixed_batches(task):
    conds = np.array([3, 0, 2, 1, 0, 3])
    a = rollout(task, conds, gaussian_torques(7, 6))
    b = rollout(task, conds, gaussian_torques(7, 6))
    c = rollout(task, conds, gaussian_torques(8, 6))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.extras["points_jacobian"], b.extras["points_jacobian"])
    assert not np.array_equal(a.states, c.states)
    # a copy in a mixed batch steps exactly as alone, on its condition's model
    rng = np.random.default_rng(7)
    U = np.stack([PR2_GAINS * rng.standard_normal((6, 7)) for _ in range(100)])
    for k in (0, 2):
        alone = rollout(task, conds[k : k + 1], lambda t, x, o: U[t, k : k + 1])
        np.testing.assert_array_equal(alone.states[0], a.states[k])


@pytest.mark.parametrize("nthread", [1, 2])
def test_batched_equals_one_mjdata_per_copy(task, nthread):
    B, T = 4, 40
    rng = np.random.default_rng(11)
    U = 2.0 * PR2_GAINS * rng.standard_normal((B, T, 7))
    system = MujocoTask(cb.spec(), nthread=nthread).make_system(B)
    conds = np.array([2, 0, 3, 1])
    system.reset(conds)
    X = np.empty((B, T, 26))
    for t in range(T):
        X[:, t] = system.state()
        system.step(t, U[:, t])
    for b in range(B):
        m = task.models[conds[b]]
        d = mujoco.MjData(m)
        d.qpos[:] = task.initial_qpos[0]
        mujoco.mj_kinematics(m, d)
        for t in range(T):
            np.testing.assert_array_equal(X[b, t, :7], d.qpos)
            np.testing.assert_array_equal(X[b, t, 7:14], d.qvel)
            np.testing.assert_allclose(X[b, t, 14:20], np.concatenate([d.site(s).xpos for s in cb.POINT_SITES]), atol=1e-15)
            d.ctrl[:] = 0.0 if t == 0 else np.clip(U[b, t], task.action_low, task.action_high)
            mujoco.mj_step(m, d, nstep=arm.SUBSTEPS)
            mujoco.mj_kinematics(m, d)


def test_jacobian_matches_mujoco(task):
    rng = np.random.default_rng(3)
    for c in range(M):
        q = task.initial_qpos[0] + 0.3 * rng.standard_normal(7)
        t = CubbyTask(initial_qpos=q)
        system = t.make_system(M)
        system.reset(np.arange(M))
        J = system.extras()["points_jacobian"][c]
        assert np.all(J[:, 7:] == 0.0)
        m = t.models[c]
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp = np.zeros((3, 7))
        for k, site in enumerate(cb.POINT_SITES):
            mujoco.mj_jacSite(m, d, jp, None, m.site(site).id)
            np.testing.assert_allclose(J[3 * k : 3 * k + 3, :7], jp, atol=1e-12)


# --------------------------------------------------------------------------- #
# The slot, the metric and physical solvability
# --------------------------------------------------------------------------- #
def test_upright_bottle_pushed_into_the_horizontal_slot_is_stopped(task, scripted):
    """The scripted push without the roll: the bottle (condition 2, the paper's
    hard case) stays in front of the cubby, upright, and the metric says failure."""
    X, conds = scripted
    k = M + CONDITIONS.index(("bottle", "horizontal"))  # the wrong-roll copy
    assert conds[k] == 2
    g = cb.GEOMETRY
    centre = task.trace_points(X[k : k + 1])[0]
    face = g.slot_center[0]
    assert centre[:, 0].max() < face - g.bottle_radius + 0.005, "the upright bottle went through the horizontal slot"
    assert centre[-1, 0] > face - g.bottle_radius - 0.02  # it was pushed all the way to the face
    assert abs(roll_angle(X[k, -1])) < 15.0
    assert task.distance(X[k : k + 1], conds[k : k + 1])[0] > 0.1
    assert not task.success(X[k : k + 1], conds[k : k + 1])[0]


def test_scripted_push_with_the_right_roll_succeeds_and_the_wrong_roll_fails(task, scripted):
    X, conds = scripted
    ok = task.success(X, conds)
    assert np.all(ok[:M]), task.distance(X[:M], conds[:M])
    assert not np.any(ok[M:]), task.distance(X[M:], conds[M:])
    d = task.distance(X, conds)
    assert np.all(d[:M] < 0.02) and np.all(d[M:] > 0.1)
    # jammed in front of the face, not passed through the cubby's walls
    centre = task.trace_points(X)[:, -1]
    assert np.all(centre[M:, 0] < cb.GEOMETRY.slot_center[0])


def test_an_object_between_the_orientations_is_stopped_at_the_mouth_alike_in_both_slots(task):
    """Rolled 45 degrees, halfway between the mouth's two arms, either object
    is stopped in the mouth's entrance, and identically whichever slot is
    behind it: contact there says nothing about the slot. (Without the mouth,
    the slot's edges turned such an object into the slot's orientation, which
    a feedforward policy learned to use.)"""
    g = cb.GEOMETRY
    X = track_joints(task, np.stack([joint_reference(task, np.radians(45.0))] * M), np.arange(M), kp=TRACKING_KP)
    front = task.trace_points(X)[..., 0] + np.array([0.5 * g.plate_size[0]] * 2 + [g.bottle_radius] * 2)[:, None]
    assert np.all(front.max(axis=1) < g.slot_center[0] - 0.03), front.max(axis=1)  # it never came near the slot
    np.testing.assert_allclose(X[0], X[1], rtol=0, atol=1e-9)  # the plate: horizontal slot, vertical slot
    np.testing.assert_allclose(X[2], X[3], rtol=0, atol=1e-9)  # the bottle
    assert not np.any(task.success(X, np.arange(M)))


def blocked_then_rolled(task: MujocoTask, slide: np.ndarray, roll: float) -> np.ndarray:
    """(T, 7) joint angles: push the unrolled object to the slot wall (steps
    10-40), slide it by ``slide`` (3,) along the mouth's arm (40-50), roll it
    ``roll`` degrees while sliding back (50-70), then push on to the target
    (70-90): the most a reactive policy could try once it feels the wrong slot."""
    g = cb.GEOMETRY
    start = start_centre(task)
    wall = np.array([g.slot_center[0] - 0.01, g.slot_center[1], g.slot_center[2]])
    t = np.arange(task.horizon)
    push, shift, turn, on = (min_jerk((t - a) / (b - a))[:, None] for a, b in ((10, 40), (40, 50), (50, 70), (70, 90)))
    centres = start + push * (wall - start) + shift * (1 - turn) * slide + on * (g.target_center() - wall)
    return ik_path(task, centres, np.radians(roll) * turn[:, 0])


def test_an_object_in_the_wrong_arm_of_the_mouth_cannot_turn_into_the_slot(task):
    """Pushed unrolled into the mouth where it needs the roll (the plate before
    the vertical slot, the bottle before the horizontal one), the object is
    stopped at the slot wall and cannot be rolled there, slid along its arm
    or not, either way: it never passes the slot."""
    cases = [(c, s * axis, r) for c, axis in ((1, np.array([0, 1.0, 0])), (2, np.array([0, 0, 1.0])))
             for s in (0.0, 0.03, -0.03) for r in (90.0, -90.0)]
    qref = np.stack([blocked_then_rolled(task, slide, roll) for _, slide, roll in cases])
    conds = np.array([c for c, _, _ in cases])
    X = track_joints(task, qref, conds, kp=TRACKING_KP)
    centre_x = task.trace_points(X)[..., 0]
    assert np.all(centre_x.max(axis=1) < cb.GEOMETRY.slot_center[0]), centre_x.max(axis=1)
    assert not np.any(task.success(X, conds))


def test_metric_at_the_targets_and_off_them(task):
    for c in range(M):
        X = np.zeros((1, 100, 26))
        X[0, -1, 14:20] = task.targets[c]
        X[0, :-1, 14:20] = 5.0  # only the last step counts
        assert task.distance(X, np.array([c]))[0] == pytest.approx(0.0, abs=1e-12)
        assert task.success(X, np.array([c]))[0]
        # the same pose judged against a condition that needs the other roll: both points 0.14 m off
        other = next(k for k in range(M) if cb.needs_roll(*CONDITIONS[k]) != cb.needs_roll(*CONDITIONS[c]))
        assert task.distance(X, np.array([other]))[0] == pytest.approx(np.sqrt(2) * cb.GEOMETRY.point_offset)
        assert not task.success(X, np.array([other]))[0]
    assert task.success_threshold == cb.SUCCESS_TOLERANCE
    # both points must be within the tolerance: one far point fails
    X = np.zeros((1, 100, 26))
    X[0, -1, 14:20] = task.targets[0] + np.array([0, 0, 0, 0.0, 0.06, 0.0])
    assert task.distance(X, np.array([0]))[0] == pytest.approx(0.06)


def test_initial_controller_holds_the_start(task):
    c = task.initial_controller(0)
    assert (c.T, c.dU, c.dX) == (100, 7, 26)
    x0 = task.initial_state(0)
    np.testing.assert_allclose(c.act(0, x0[None]), 0.0, atol=1e-9)
    rng = np.random.default_rng(0)
    r = rollout(task, np.arange(8) % M, lambda t, x, o: c.act(t, x, rng.standard_normal((8, 7))))
    start = task.trace_points(x0[None, None])
    drift = np.linalg.norm(task.trace_points(r.states) - start, axis=-1)
    assert drift.max() < 0.3
    assert np.mean(np.abs(r.actions) > task.action_high) < 1e-3  # hardly ever clipped
    # without feedback the same noise lets the arm wander much farther
    loose = rollout(task, np.arange(8) % M, lambda t, x, o: rng.standard_normal((8, 7)))
    assert np.linalg.norm(task.trace_points(loose.states)[:, -1] - start[:, -1], axis=-1).mean() > 2 * drift[:, -1].mean()


# --------------------------------------------------------------------------- #
# Cost
# --------------------------------------------------------------------------- #
def test_cost_structure(task):
    for c in range(M):
        cost = task.cost(c)
        assert isinstance(cost, CostSum) and len(cost.terms) == 3
        running, final, action = cost.terms
        assert isinstance(running, PointCost) and isinstance(final, PointCost) and isinstance(action, ActionCost)
        np.testing.assert_array_equal(running.target, task.targets[c])
        assert running.points_key == "points" and running.jacobian_key == "points_jacobian"
        assert (final.ramp.kind, running.ramp.kind) == ("final_only", "constant")
        np.testing.assert_allclose(action.weights, cb.CubbyCostConfig().action_weights)
    # the target centre is behind the front wall, inside the cubby
    g = cb.GEOMETRY
    centre = g.target_center()
    assert centre[0] > g.slot_center[0] + g.front_thickness + 0.5 * g.plate_size[0]


def test_cost_gradient_matches_finite_differences(task):
    r = rollout(task, np.arange(M), gaussian_torques(2, M))
    for b in range(M):
        cost = task.cost(b)
        X, U = r.states[b : b + 1], r.actions[b : b + 1]
        extras = {k: v[b : b + 1] for k, v in r.extras.items()}
        e = cost.evaluate(X, U, extras)
        assert all(np.all(np.isfinite(a)) for a in (e.l, e.lx, e.lu, e.lxx, e.luu))
        rng = np.random.default_rng(b)
        for t in (30, task.horizon - 1):
            dq = rng.standard_normal(7)
            eps = 1e-6
            values = []
            for sgn in (1.0, -1.0):
                pts = extras["points"].copy()
                pts[0, t] = site_positions(task.models[b], X[0, t, :7] + sgn * eps * dq, cb.POINT_SITES)
                values.append(cost.evaluate(X, U, {**extras, "points": pts}).l[0, t])
            fd = (values[0] - values[1]) / (2 * eps)
            np.testing.assert_allclose(e.lx[0, t, :7] @ dq, fd, rtol=1e-5, atol=1e-7)


def test_bad_inputs(task):
    with pytest.raises(ValueError, match="initial_qpos"):
        CubbyTask(initial_qpos=np.zeros(6))
    with pytest.raises(ValueError, match="initial_action_var"):
        CubbyTask(initial_action_var=0.0)
    with pytest.raises(ValueError, match="geometry.slot_hight is not a known key"):
        CubbyTask(geometry={"slot_hight": 0.1})
    with pytest.raises(ValueError, match="geometry.slot_center"):
        CubbyTask(geometry={"slot_center": [0.8, 0.0]})
    with pytest.raises(ValueError, match="geometry.bottle_roll must be"):
        CubbyTask(geometry={"bottle_roll": 45.0})
    with pytest.raises(ValueError, match="geometry.mouth_depth must be a finite number >= 0"):
        CubbyTask(geometry={"mouth_depth": -0.1})
    with pytest.raises(ValueError, match="geometry.mouth_width must be in .0, mouth_length."):
        CubbyTask(geometry={"mouth_width": 0.3})
    with pytest.raises(ValueError, match="task_options.conditions must be"):
        CubbyTask(conditions=[["cup", "horizontal"]])
    with pytest.raises(ValueError):
        task.initial_state(4)
    system = task.make_system(2)
    with pytest.raises(RuntimeError, match="reset"):
        system.state()
    with pytest.raises(ValueError):
        system.reset(np.array([0, 4]))
    system.reset(np.array([0, 3]))
    with pytest.raises(ValueError):
        system.step(1, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="offscreen"):
        CubbyEnv(render_mode="rgb_array", width=1920, height=1080)


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #


def test_env_passes_check_env():
    env = CubbyEnv()
    strict_check_env(env.unwrapped)
    env.close()


def test_env_episode():
    env = CubbyEnv()
    obs, info = env.reset(seed=0, options={"condition": 2})
    assert obs.shape == (28,) and obs.dtype == np.float64
    np.testing.assert_array_equal(obs[26:], [1.0, -1.0])
    rng = np.random.default_rng(0)
    steps, truncated = 0, False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(0.1 * PR2_GAINS * rng.standard_normal(7))
        assert not terminated and np.isfinite(reward)
        np.testing.assert_array_equal(obs[26:], 0.0)
        steps += 1
    assert steps == 100 and info["success"] == (info["distance"] < cb.SUCCESS_TOLERANCE)


def test_gym_make_after_register():
    import memgps  # noqa: F401  (registers the envs)

    env = gym.make("memgps/Cubby-v0")
    obs, _ = env.reset(seed=1, options={"condition": 1})
    np.testing.assert_array_equal(obs[26:], [-1.0, 1.0])
    env.close()


def _renderer_or_skip() -> None:
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        mujoco.Renderer(model, 8, 8).close()
    except Exception as err:  # no usable GL backend here
        pytest.skip(f"no offscreen renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err}")


def test_rgb_array_rendering_shows_each_conditions_model():
    _renderer_or_skip()
    H, W = 120, 160
    env = CubbyEnv(render_mode="rgb_array", width=W, height=H)
    images = []
    for c in range(M):
        env.reset(seed=0, options={"condition": c})
        img = env.render()
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        images.append(img.astype(int))
    # plate vs bottle, horizontal vs vertical slot: every condition looks different
    for i in range(M):
        for j in range(i + 1, M):
            assert np.abs(images[i] - images[j]).sum(axis=-1).astype(bool).mean() > 0.002, (i, j)
    strict_check_env(env.unwrapped)
    env.close()
    assert CubbyEnv().render() is None


# --------------------------------------------------------------------------- #
# Training smoke run
# --------------------------------------------------------------------------- #
def test_short_memory_training_run(tmp_path):
    from memgps.experiments import runner
    from memgps.experiments.config import resolve

    cfg = resolve({"task": "cubby", "method": "memory", "iterations": 2, "policy": {"train_iterations": 20}})
    assert cfg.memory_dim == 7 and cfg.policy.hidden_sizes == (40, 40)
    results = runner.train(cfg, tmp_path, progress=False, plots=False)
    rows = results["iterations"]
    assert [r["samples"] for r in rows] == [20, 40]  # 4 conditions x 5 samples
    assert results["conditions"] == [f"{o}, {s} slot" for o, s in CONDITIONS]
    assert results["thresholds"] == pytest.approx([cb.SUCCESS_TOLERANCE] * 4)
    first, last = rows[0]["sample_cost"], rows[-1]["sample_cost"]
    assert all(b < a for a, b in zip(first, last)), (first, last)  # the teachers improve in every condition
    assert all(r["policy_loss"] < r["policy_loss_start"] for r in rows[1:])


def test_random_condition_sets_move_the_cubby_across_the_approach():
    from memgps.tasks.registry import random_task_options

    centres = []
    for seed in range(10):
        options = random_task_options("cubby", seed)
        centre = np.array(options["geometry"]["slot_center"])
        assert centre[0] == cb.GEOMETRY.slot_center[0]
        assert np.linalg.norm(centre[1:] - np.array(cb.GEOMETRY.slot_center[1:])) <= 0.03 + 1e-4
        centres.append(centre)
    assert np.ptp(np.array(centres)[:, 1:], axis=0).min() > 0.01  # they do move
    options = random_task_options("cubby", 0)
    task = CubbyTask(**options)
    centre = np.array(options["geometry"]["slot_center"])
    np.testing.assert_allclose(task.landmarks()["slot"][0], centre)
    np.testing.assert_allclose(task.landmarks()["target"][0], centre + [0.10, 0, 0])
    np.testing.assert_allclose(0.5 * (task.targets[:, :3] + task.targets[:, 3:]), np.broadcast_to(centre + [0.10, 0, 0], (M, 3)))


# --------------------------------------------------------------------------- #
# The bar (about 7 minutes on a quiet 2-core machine; `pytest -m slow`).
# MEMGPS_ROBUSTNESS_RUNS keeps the run folders (and resumes them).
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def cubby_bar_runs(tmp_path_factory):
    from memgps.experiments.robustness import run_cases

    runs = os.environ.get("MEMGPS_ROBUSTNESS_RUNS") or tmp_path_factory.mktemp("cubby_bar")
    cases = ["cubby_memory", "cubby_feedforward"]
    # tune: seeds 0-4, eval: 100-104 (the cases' own splits).
    return {split: run_cases(cases, split, runs, progress=False) for split in ("tune", "eval")}


@pytest.mark.slow
@pytest.mark.parametrize("split, rate", [("tune", 1.0), ("eval", 0.8)])
def test_cubby_memory_is_stable(cubby_bar_runs, split, rate):
    """All 4 conditions at each of the last 3 iterations: seeds 0-4 all, seeds 100-104 at least 4 of 5."""
    summary = cubby_bar_runs[split]["cubby_memory"]
    failing = [(r["seed"], r["success_per_iteration"][-3:]) for r in summary["per_run"] if not r["stable"]]
    assert summary["stable_rate"] >= rate, failing


@pytest.mark.slow
@pytest.mark.parametrize("split", ["tune", "eval"])
def test_cubby_feedforward_fails_a_condition_on_every_seed(cubby_bar_runs, split):
    runs = cubby_bar_runs[split]["cubby_feedforward"]["per_run"]
    assert not any(r["all_success"] for r in runs), [r["seed"] for r in runs if r["all_success"]]


# --------------------------------------------------------------------------- #
# The touch design (cue = false): the slot found by pushing into it
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def touch_task() -> MujocoTask:
    return CubbyTask(cue=False)


def test_touch_design_shows_no_cue_at_any_step(touch_task):
    """The observation is the state and the touch reading, at every step: no
    cue, and the four conditions' first observations are identical."""
    task = touch_task
    assert task.cue_dim == 0 and task.sensor_dim == 1 and task.obs_dim == 26 + 1
    r = rollout(task, np.array([0, 1, 2, 3]), gaussian_torques(1, 4))
    O = r.observations
    np.testing.assert_array_equal(O[:, :, :26], r.states)
    assert np.all((O[:, :, 26] >= 0.0) & (O[:, :, 26] < 1.0))
    assert len({tuple(o) for o in O[:, 0]}) == 1 and len({tuple(o) for o in O[:, 1]}) == 1
    env = CubbyEnv(cue=False)
    obs, _ = env.reset(seed=0, options={"condition": 1})
    assert obs.shape == (27,)
    np.testing.assert_array_equal(obs[:26], task.initial_state(1))
    assert obs[26] == 0.0
    env.close()


def test_touch_design_probe_waypoints(touch_task):
    """Where the unrolled object fits, the cost's targets are the condition's
    at every step; where it needs the roll, the object's unrolled pose pushed
    to probe_x until probe_until, then its start until retreat_until, the
    last hold_steps of them with the arm's joints and velocities pulled to
    the start's too (a state cost that vanishes at x_0 and only there)."""
    task, touch, g = touch_task, cb.CubbyTouch(), cb.GEOMETRY
    assert task.horizon == touch.horizon
    x0 = task.initial_state(0)
    for m, (obj, slot) in enumerate(CONDITIONS):
        path = task.target_paths[m]
        np.testing.assert_allclose(path[touch.retreat_until:], np.broadcast_to(task.targets[m], path[touch.retreat_until:].shape))
        kinds = [type(term).__name__ for term in task.cost(m).terms]
        if not cb.needs_roll(obj, slot):
            np.testing.assert_allclose(path, np.broadcast_to(task.targets[m], path.shape))
            assert kinds == ["PointCost", "PointCost", "ActionCost"]
            continue
        probe = g.target_points(0.0, (touch.probe_x, *g.slot_center[1:]))
        np.testing.assert_allclose(path[: touch.probe_until], np.broadcast_to(probe, (touch.probe_until, 6)))
        np.testing.assert_allclose(path[touch.probe_until: touch.retreat_until],
                                   np.broadcast_to(x0[cb.POINTS], (touch.retreat_until - touch.probe_until, 6)), atol=1e-12)
        assert isinstance(task.cost(m).terms[0], PointCost) and np.shape(task.cost(m).terms[0].target) == (task.horizon, 6)
        assert kinds == ["PointCost", "PointCost", "StateCost", "ActionCost"]
        hold = task.cost(m).terms[2]
        X = np.broadcast_to(x0, (1, task.horizon, 26)).copy()
        U = np.zeros((1, task.horizon, 7))
        assert np.all(hold.value(X, U) == 0.0)
        X[0, :, arm.Q] += 0.01  # every joint 10 mrad off
        v = hold.value(X, U)[0]
        window = np.arange(task.horizon)
        inside = (window >= touch.retreat_until - touch.hold_steps) & (window < touch.retreat_until)
        np.testing.assert_allclose(v[inside], 0.5 * touch.hold_weight * 7 * 1e-4)
        assert np.all(v[~inside] == 0.0)


def test_touch_design_an_unrolled_push_is_felt_only_where_it_does_not_fit(touch_task):
    """Push every condition unrolled toward the target: where the object fits
    it goes through the slot and the sensor stays quiet but for grazes; where
    it needs the roll, the slot stops it at the mouth's end, and the sensor
    reads a sustained push, while the states up to the contact are the same
    as those of the condition with the same object that fits."""
    task = touch_task
    T = 80
    t = np.arange(T)
    start, goal = start_centre(task), cb.GEOMETRY.target_center()
    centres = start + min_jerk((t - 5) / 50.0)[:, None] * (goal - start)
    qref = np.broadcast_to(ik_path(task, centres, np.zeros(T)), (M, T, 7))
    X, O = track_joints(task, qref, np.arange(M), kp=TRACKING_KP, observations=True)
    touch = O[:, :, 26]
    g = cb.GEOMETRY
    face = g.slot_center[0]
    for m, (obj, slot) in enumerate(CONDITIONS):
        centre = task.trace_points(X[m: m + 1])[0]
        if cb.needs_roll(obj, slot):
            assert centre[:, 0].max() < face - g.nose(obj) + 0.005, f"{obj}/{slot}: went through unrolled"
            assert np.sum(touch[m] > np.tanh(1.0)) >= 10, f"{obj}/{slot}: the stop was not felt"
        else:
            assert centre[-1, 0] > face + 0.05, f"{obj}/{slot}: did not pass the slot"
            assert np.sum(touch[m] > np.tanh(1.0)) <= 2, f"{obj}/{slot}: felt a sustained push"
    # the plate in either slot moves alike until the vertical slot stops it
    first = int(np.argmax(touch[1] > 0.0))
    assert first > 10
    np.testing.assert_allclose(X[0, :first - 1], X[1, :first - 1], atol=1e-9)


# The touch design's bar (issue 26): seeds 100-109, memory stable on all 4
# conditions on at least 8 of 10, feedforward short of all 4 on every seed.
# About 25 minutes on a quiet 2-core machine; `pytest -m slow`. Not met on
# 2026-12-24 (docs/tasks/cubby.md): both tests are expected to fail until it
# is (strict: a pass fails them, to have the marks removed).
TOUCH_BAR_NOT_MET = pytest.mark.xfail(
    strict=True, reason="issue 26's touch bar is not met: measured 2026-12-24, see docs/tasks/cubby.md")
@pytest.fixture(scope="module")
def touch_bar_runs(tmp_path_factory):
    from memgps.experiments.robustness import run_cases

    runs = os.environ.get("MEMGPS_ROBUSTNESS_RUNS") or tmp_path_factory.mktemp("cubby_touch_bar")
    return run_cases(["cubby_touch_memory", "cubby_touch_feedforward"], "eval", runs, progress=False)


@pytest.mark.slow
@TOUCH_BAR_NOT_MET
def test_cubby_touch_memory_is_stable(touch_bar_runs):
    summary = touch_bar_runs["cubby_touch_memory"]
    assert summary["runs"] == 10
    failing = [(r["seed"], r["success_per_iteration"][-3:]) for r in summary["per_run"] if not r["stable"]]
    assert summary["stable_rate"] >= 0.8, failing


@pytest.mark.slow
@TOUCH_BAR_NOT_MET
def test_cubby_touch_feedforward_misses_a_condition_on_every_seed(touch_bar_runs):
    runs = touch_bar_runs["cubby_touch_feedforward"]["per_run"]
    assert len(runs) == 10
    assert not any(r["all_success"] for r in runs), [r["seed"] for r in runs if r["all_success"]]
