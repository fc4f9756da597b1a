"""Tests of the shared arm (its MJCF builder) and of the batched MuJoCo
physics every MuJoCo task runs on (model variants, Jacobians, GL setup, threads)."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco loads
from memgps.tasks import mujoco_physics as mp  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

Q0 = np.array([0.0, 0.897, 0.0, -1.621, 0.0, 0.724, 0.0])


def held_box_scene(mass: float, half_x: float = 0.05) -> ET.Element:
    """A scene with one box held in front of the gripper (two sites on it) and a wall."""
    return ET.fromstring(
        f"""<mujoco model="test_scene">
          <asset><material name="box" rgba="1 0 0 1"/></asset>
          <worldbody>
            <camera name="cam" pos="1.5 -1.5 0.5" xyaxes="0.707 0.707 0 -0.2 0.2 0.96"/>
            <body name="box" pos="0.25 0 0">
              <geom name="box" type="box" size="{half_x} 0.05 0.05" mass="{mass}" material="box"
                    contype="1" conaffinity="0"/>
              <site name="a" pos="0 0 -0.1"/>
              <site name="b" pos="0 0 0.1"/>
            </body>
            <body name="wall" pos="1.0 0 -0.1">
              <geom name="wall" class="collider" type="box" size="0.02 0.3 0.3"/>
            </body>
          </worldbody>
        </mujoco>"""
    )


def build(mass: float = 1.0, half_x: float = 0.05) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(arm.build_mjcf(held_box_scene(mass, half_x), {"box": arm.GRIPPER_BODY}))


def check_arm_model(model: mujoco.MjModel) -> None:
    """The arm's layout: exactly its 7 hinges, in chain order, one actuator each."""
    assert model.nq == model.nv == model.nu == 7
    assert tuple(model.joint(j).name for j in range(model.njnt)) == arm.JOINT_NAMES
    assert np.all(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)


def test_the_arm_alone_compiles_with_its_documented_layout():
    m = mujoco.MjModel.from_xml_path(arm.ARM_XML)
    check_arm_model(m)
    assert tuple(m.actuator(i).name for i in range(m.nu)) == arm.JOINT_NAMES
    assert np.all(m.opt.gravity == 0.0) and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)  # the arm never collides


def test_build_mjcf_appends_the_scene_and_mounts_the_held_body():
    m = build()
    check_arm_model(m)
    assert m.body("box").parentid[0] == m.body(arm.GRIPPER_BODY).id
    assert m.body("wall").parentid[0] == 0
    assert m.names.decode().split("\x00")[0] == "test_scene"
    # the arm's elements keep the ids they have in the bare arm
    bare = mujoco.MjModel.from_xml_path(arm.ARM_XML)
    for g in range(bare.ngeom):
        assert m.geom(g).name == bare.geom(g).name
    # the box's pos is in the gripper's frame: 0.25 m along the tool axis
    d = mujoco.MjData(m)
    d.qpos[:] = Q0
    mujoco.mj_kinematics(m, d)
    grip = d.body(arm.GRIPPER_BODY)
    np.testing.assert_allclose(d.body("box").xpos, grip.xpos + grip.xmat.reshape(3, 3) @ [0.25, 0, 0], atol=1e-12)
    assert m.geom("wall").conaffinity[0] == 1  # the arm's class "collider"


def test_build_mjcf_rejects_what_it_cannot_merge(tmp_path):
    scene = held_box_scene(1.0)
    with pytest.raises(ValueError, match="no body 'nope'"):
        arm.build_mjcf(scene, {"nope": arm.GRIPPER_BODY})
    with pytest.raises(ValueError, match="arm has no body 'hand'"):
        arm.build_mjcf(scene, {"box": "hand"})
    bad = ET.fromstring('<mujoco><option gravity="0 0 -9.81"/></mujoco>')
    with pytest.raises(ValueError, match="<option> is not allowed"):
        arm.build_mjcf(bad)
    bad = ET.fromstring('<mujoco><default><geom density="5"/></default></mujoco>')
    with pytest.raises(ValueError, match="named classes"):
        arm.build_mjcf(bad)
    with pytest.raises(ValueError, match="not a file"):
        arm.build_mjcf(tmp_path / "missing.xml")
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody>")
    with pytest.raises(ValueError, match="not valid XML"):
        arm.build_mjcf(tmp_path / "broken.xml")


def test_divergence_warnings_are_contiguous():
    w = mujoco.mjtWarning
    ids = (w.mjWARN_BADQPOS.value, w.mjWARN_BADQVEL.value, w.mjWARN_BADQACC.value)
    assert list(range(64)[mp._DIVERGENCE_WARNINGS]) == sorted(ids)


@pytest.mark.parametrize("nthread", [1, 2])
def test_variants_step_like_one_mjdata_per_copy_on_its_own_model(nthread):
    """Copies on different variants (other mass and size of the held box) step
    bit-identically to a plain MjData on that variant's model; the variants
    really differ, and the sites' Jacobians match MuJoCo's."""
    models = [build(0.2, 0.05), build(3.0, 0.08)]
    B, T, n = 4, 30, 5
    variants = np.array([0, 1, 1, 0])
    physics = mp.BatchedMujoco(models, B, ("a", "b"), nthread=nthread)
    physics.reset(Q0, variants)
    rng = np.random.default_rng(0)
    U = 0.5 * arm.PR2_GAINS * rng.standard_normal((T, 7))  # the same torques for every copy
    qs = np.empty((B, T, 7))
    for t in range(T):
        physics.ctrl[:] = U[t]
        physics.step(n)
        qs[:, t] = physics.qpos
    for b in range(B):
        m = models[variants[b]]
        d = mujoco.MjData(m)
        d.qpos[:] = Q0
        for t in range(T):
            d.ctrl[:] = U[t]
            mujoco.mj_step(m, d, nstep=n)
            np.testing.assert_array_equal(qs[b, t], d.qpos)
    np.testing.assert_array_equal(qs[0], qs[3])
    assert np.abs(qs[0] - qs[1]).max() > 1e-3, "the heavier box should move the arm differently"
    # Jacobians against mj_jacSite at the final state
    J = physics.site_jacobians()
    for b in range(B):
        m = models[variants[b]]
        d = mujoco.MjData(m)
        d.qpos[:] = physics.qpos[b]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jp = np.zeros((3, 7))
        for s, name in enumerate(("a", "b")):
            mujoco.mj_jacSite(m, d, jp, None, m.site(name).id)
            np.testing.assert_allclose(J[b, s], jp, atol=1e-12)


def test_a_site_off_the_chain_has_zero_jacobian_columns():
    scene = held_box_scene(1.0)
    ET.SubElement(scene.find("worldbody/body[@name='wall']"), "site", name="fixed", pos="0 0 0")
    m = mujoco.MjModel.from_xml_string(arm.build_mjcf(scene, {"box": arm.GRIPPER_BODY}))
    physics = mp.BatchedMujoco(m, 2, ("a", "fixed"))
    physics.reset(Q0)
    J = physics.site_jacobians()
    assert np.abs(J[:, 0]).max() > 0.1
    np.testing.assert_array_equal(J[:, 1], 0.0)


def test_bad_physics_arguments():
    m = build()
    with pytest.raises(ValueError, match="no site 'c'"):
        mp.BatchedMujoco(m, 1, ("a", "c"))
    other = mujoco.MjModel.from_xml_path(arm.ARM_XML)
    with pytest.raises(ValueError, match="share the layout"):
        mp.BatchedMujoco([m, other], 1, ("a",))
    physics = mp.BatchedMujoco([m, build(2.0)], 2, ("a",))
    with pytest.raises(ValueError, match="variants"):
        physics.reset(Q0, np.array([0, 2]))


def test_default_gl_backend(monkeypatch):
    libs = {"EGL": "libEGL.so.1", "OpenGL": "libOpenGL.so.0", "GL": "libGL.so.1"}
    monkeypatch.setattr(mp.sys, "platform", "linux")
    monkeypatch.setattr(mp.ctypes.util, "find_library", lambda name: libs.get(name))
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert mp._default_gl_backend() == "egl" and os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # a user's choice is kept
    assert mp._default_gl_backend() is None and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    libs.pop("OpenGL"), libs.pop("GL")  # EGL without any GL library: leave it unset
    assert mp._default_gl_backend() is None and "MUJOCO_GL" not in os.environ
    monkeypatch.setattr(mp.sys, "platform", "darwin")
    assert mp._default_gl_backend() is None


def test_simulation_threads_follow_the_batch_size_and_the_environment_cap(monkeypatch):
    from memgps.experiments.sweep import SIM_THREADS_ENV, worker_sim_threads

    assert SIM_THREADS_ENV == mp.SIM_THREADS_ENV
    monkeypatch.delenv(mp.SIM_THREADS_ENV, raising=False)
    assert mp.default_nthread(2) == 1
    uncapped = mp.default_nthread(1000)
    assert uncapped >= 1
    monkeypatch.setenv(mp.SIM_THREADS_ENV, "1")
    assert mp.default_nthread(1000) == 1
    monkeypatch.setenv(mp.SIM_THREADS_ENV, "0")
    with pytest.raises(ValueError, match="MEMGPS_SIM_THREADS must be >= 1"):
        mp.default_nthread(10)
    monkeypatch.setenv(mp.SIM_THREADS_ENV, "two")
    with pytest.raises(ValueError, match="whole number"):
        mp.default_nthread(10)
    # a sweep's workers split the CPUs between them
    assert worker_sim_threads(1) == uncapped  # all the CPUs
    assert worker_sim_threads(10**6) == 1
