r"""memgps's 7-DOF arm: its model, a scene added to it, and what its tasks share.

The model (``assets/arm.xml``)
    A 7-DOF arm with PR2-like kinematics driven by torque motors (see the XML's
    header for links, masses, damping and torque limits): shoulder pan (z),
    shoulder lift (y), upper-arm roll (x), elbow flex (y), forearm roll (x),
    wrist flex (y), wrist roll (x). Zero gravity, RK4, a 0.01 s physics step.

A task's scene (:func:`build_mjcf`)
    An MJCF file or element tree with materials, fixtures, cameras and the
    held object, appended to the arm; named scene bodies are *mounted* on
    named arm bodies (the held object on ``gripper_link``), so that every arm
    task runs the same arm without a copy of it.

What the arm's tasks share (``peg_sort``, ``cubby``)
    Their spec's common parts (:func:`arm_spec`): the state ``x = [q (7),
    qdot (7), p_bottom (3), p_top (3), v_bottom (3), v_top (3)]`` of two
    points on the held object, ``T = 100`` control steps of 5 physics steps
    (``dt = 0.05`` s) with no torque during the first, the cost of the
    reference peg example (:class:`PointsCostConfig`), and its initial
    teachers (``init_lqr`` holding the start with gains ``1 / PR2_GAINS``).
"""

from __future__ import annotations

from memgps.tasks import mujoco_physics  # noqa: F401  (first: it picks MUJOCO_GL before mujoco is imported)

import copy  # noqa: E402
import os  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from collections.abc import Mapping  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from memgps.settings import check_finite, require  # noqa: E402
from memgps.tasks.mujoco_task import (  # noqa: E402
    ActionTerm,
    ConditionSpec,
    CostSpec,
    InitialSpec,
    MetricSpec,
    ModelSpec,
    MujocoTaskSpec,
    ObservationSpec,
    PointTerm,
    RenderSpec,
    StateSpec,
    TeacherSpec,
    TimeSpec,
    asset_path,
)

PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
"""Per-joint torque scale of the reference (PR2 controller gains); the arm's
joint-space inertia is of this order, so ``1 / PR2_GAINS`` are sensible
feedback gains and ``1e-3 / PR2_GAINS`` action-cost weights."""

JOINT_NAMES = (
    "shoulder_pan",
    "shoulder_lift",
    "upper_arm_roll",
    "elbow_flex",
    "forearm_roll",
    "wrist_flex",
    "wrist_roll",
)
"""The arm's hinges in chain order (also its actuators' order)."""

GRIPPER_BODY = "gripper_link"
"""The arm body held objects are mounted on; its local x is the tool axis."""

NUM_JOINTS = 7
HORIZON = 100
SUBSTEPS = 5
"""Physics steps per control step."""

# Layout of the arm tasks' x: [q, qdot, p_bottom, p_top, v_bottom, v_top].
Q = slice(0, 7)
QDOT = slice(7, 14)
POINTS = slice(14, 20)
POINT_VELOCITIES = slice(20, 26)
BOTTOM = slice(14, 17)
TOP = slice(17, 20)
STATE_DIM = 26

ARM_XML = asset_path("arm.xml")
"""The arm's MJCF (it compiles on its own to the bare arm)."""

# Scene sections whose children are appended to the arm's section of the same
# tag. Anything else (compiler, option, size, visual, keyframe, ...) would change
# what every arm task relies on (zero gravity, RK4, the offscreen buffer, ...).
_MERGED_SECTIONS = ("asset", "default", "worldbody", "actuator", "sensor", "contact", "equality", "tendon")


def _read_mjcf(source: str | os.PathLike | ET.Element, what: str) -> ET.Element:
    if isinstance(source, ET.Element):
        return copy.deepcopy(source)
    path = Path(source)
    if not path.is_file():
        raise ValueError(f"{what} must be an MJCF file or an xml.etree element; {str(path)!r} is not a file")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{what} {str(path)!r} is not valid XML: {exc}") from exc


def build_mjcf(
    scene: str | os.PathLike | ET.Element,
    mounts: Mapping[str, str] | None = None,
    arm: str | os.PathLike | ET.Element = ARM_XML,
) -> str:
    """The MJCF text of the arm with a task's scene added.

    Args:
        scene: an MJCF file or element tree (root ``<mujoco>``) holding only
            ``asset``, ``default`` (named classes only), ``worldbody``,
            ``actuator``, ``sensor``, ``contact``, ``equality`` and ``tendon``
            sections. Their children are appended to the arm's sections in
            order, so the arm's elements keep their ids (and a model built from
            the same scene always has the same ids). The scene's ``model``
            name becomes the model's. The scene may use the arm's default
            classes (``collider`` for fixtures).
        mounts: ``{scene body: arm body}``: each named body, a direct child of
            the scene's worldbody, is moved into the named arm body (as its
            last child), so that its ``pos`` / ``quat`` are in that body's
            frame and it moves with it, welded. The held object goes on
            ``gripper_link``.
        arm: the arm's MJCF (default ``assets/arm.xml``).

    Returns:
        MJCF text for :meth:`mujoco.MjModel.from_xml_string`.

    Raises:
        ValueError: a file is missing or not XML, a section is not allowed, a
            mounted body or its arm body does not exist.
    """
    root = _read_mjcf(arm, "arm")
    extra = _read_mjcf(scene, "scene")
    if root.tag != "mujoco" or extra.tag != "mujoco":
        raise ValueError(f"the arm and the scene must have a <mujoco> root; got <{root.tag}> and <{extra.tag}>")
    if "model" in extra.attrib:
        root.set("model", extra.get("model"))
    for section in extra:
        if not isinstance(section.tag, str):  # comments, processing instructions
            continue
        if section.tag not in _MERGED_SECTIONS:
            raise ValueError(
                f"scene section <{section.tag}> is not allowed (it would change the arm's settings); "
                f"a scene may hold {', '.join(_MERGED_SECTIONS)}"
            )
        if section.tag == "default":
            bad = [c.tag for c in section if isinstance(c.tag, str) and (c.tag != "default" or "class" not in c.attrib)]
            if bad:
                raise ValueError(
                    f"scene <default> may hold only named classes (<default class=...>); got <{bad[0]}>: "
                    "the arm's element defaults cannot be redefined"
                )
        target = root.find(section.tag)
        if target is None:
            target = ET.SubElement(root, section.tag)
        target.extend(list(section))
    world = root.find("worldbody")
    for scene_body, arm_body in dict(mounts or {}).items():
        body = next((b for b in world.findall("body") if b.get("name") == scene_body), None)
        if body is None:
            raise ValueError(f"mounts: the scene has no body {scene_body!r} directly in its worldbody")
        parent = next((b for b in world.iter("body") if b.get("name") == arm_body and b is not body), None)
        if parent is None:
            raise ValueError(f"mounts: the arm has no body {arm_body!r} to mount {scene_body!r} on")
        world.remove(body)
        parent.append(body)
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class PointsCostConfig:
    """Weights of the arm tasks' cost (the reference peg example's form): a
    running and a final-only ``logl2`` penalty on the two points' distances
    to their targets, and a torque cost. Each task's config is a subclass
    with its own defaults.

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,).
        l2, l1, alpha: the running ``logl2`` point penalty (constant ramp).
        final_l2, final_l1, final_alpha: the final-only ``logl2`` point penalty.
        final_multiplier: its weight at ``t = T-1``.
        action_weights: ``(7,)`` torque weights, ``1e-3 / PR2_GAINS``.
        hessian: ``"psd"`` or ``"exact"`` log-penalty Hessian (see costs.py).
    """

    point_weights: tuple[float, float, float, float, float, float] = (2.0,) * 6
    l2: float = 10.0
    l1: float = 0.1
    alpha: float = 1e-5
    final_l2: float = 0.0
    final_l1: float = 1.0
    final_alpha: float = 1e-5
    final_multiplier: float = 10.0
    action_weights: tuple[float, float, float, float, float, float, float] = tuple(float(w) for w in 1e-3 / PR2_GAINS)
    hessian: str = "psd"

    def __post_init__(self) -> None:
        check_finite(self)
        require(self, "hessian", self.hessian in ("psd", "exact"), "'psd' or 'exact'")

    def cost(self, sites: tuple[str, str]) -> CostSpec:
        """The cost of the two points ``sites``."""
        shared = dict(sites=sites, weights=tuple(self.point_weights), penalty="logl2", hessian=self.hessian)
        return CostSpec(
            points=(
                PointTerm(**shared, l2=self.l2, l1=self.l1, alpha=self.alpha),
                PointTerm(**shared, l2=self.final_l2, l1=self.final_l1, alpha=self.final_alpha, ramp="final_only",
                          final_multiplier=self.final_multiplier),
            ),
            action=ActionTerm(weights=tuple(self.action_weights)),
        )


def arm_spec(
    *,
    name: str,
    description: str,
    model: ModelSpec,
    conditions: tuple[ConditionSpec, ...],
    sites: tuple[str, str],
    initial_qpos: tuple[float, ...],
    cost: PointsCostConfig,
    metric: MetricSpec,
    initial_action_var: float,
    camera: str,
    landmarks: Mapping[str, tuple[tuple[float, ...], ...]] | None = None,
    horizon: int = HORIZON,
    observation: ObservationSpec | None = None,
) -> MujocoTaskSpec:
    """The spec of an arm task: its scene's model, its conditions and targets,
    the two tracked ``sites``, the start, the cost weights and the metric
    (and, if not the shared ones, the horizon and what the policy observes);
    the rest is what every arm task shares (see the module docstring)."""
    if len(initial_qpos) != NUM_JOINTS or not np.all(np.isfinite(initial_qpos)):
        raise ValueError(f"initial_qpos must be {NUM_JOINTS} finite joint angles; got {initial_qpos!r}")
    return MujocoTaskSpec(
        name=name,
        description=description,
        model=model,
        time=TimeSpec(horizon=horizon, substeps=SUBSTEPS, first_action="zero"),
        state=StateSpec(sites=sites),
        observation=observation or ObservationSpec(),
        initial=InitialSpec(qpos=tuple(float(q) for q in initial_qpos)),
        conditions=conditions,
        cost=cost.cost(sites),
        metric=metric,
        teacher=TeacherSpec(kind="lqr", init_var=initial_action_var, gains=tuple(float(g) for g in 1.0 / PR2_GAINS),
                            stiffness=1.0, stiffness_vel=0.5, final_weight=50.0),
        render=RenderSpec(camera=camera, width=640, height=480),
        landmarks=landmarks,
    )
