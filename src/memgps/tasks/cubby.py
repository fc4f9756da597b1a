r"""Bottle and plate cubby: push the held object through a slot (Zhang et al. 2016).

The paper's second manipulation task, on memgps's arm (:mod:`memgps.tasks.arm`):
it holds a flat plate or a tall bottle and must push it through the slot of a
cubby -- horizontal or vertical -- to a target pose behind it. Four
conditions, {plate, bottle} x {horizontal, vertical}. The flat plate and the
lying bottle fit only the horizontal slot, the plate on edge and the upright
bottle only the vertical one, so the roll needed (90 degrees about the tool
axis) is an XOR of the two (:func:`needs_roll`). In front of the slot, a
*mouth* (a tunnel open in a cross, the same in every condition) admits the
object aligned with either orientation and keeps it from turning inside.
Only the object collides with the cubby.

Two designs (``CubbyOptions.cue``):

* **cue** (``cue = true``): the policy is told the object and the slot, as
  ``(object, slot)`` in ``{-1, +1}^2``, at the first step only; the object
  must be rolled before the mouth, which needs the cue.
* **touch** (``cue = false``, :class:`CubbyTouch`): no cue. The policy sees
  the state and a touch sensor on the object's front end. The cost walks
  the teachers of the conditions that need the roll through a probe (push
  in unrolled until the slot stops the object, back out, roll, push in
  again); the policy must remember, from the touch at the mouth's end,
  which way to go once nothing touches.

State, start, cost and metric are the arm tasks' (:func:`memgps.tasks.arm.arm_spec`):
the two points ``object_bottom`` / ``object_top`` on the object's axis, its
centre's target 0.10 m behind the front face with the axis vertical or
rolled, the cost :class:`CubbyCostConfig`, success when both points end
within 0.05 m of their targets. :func:`spec` builds the task from
:class:`CubbyOptions` (``task_options``); every condition is its own
compiled model of one layout (:func:`scene_mjcf`), so one batch steps any
mix. Every dimension is a field of :class:`CubbyGeometry`;
``docs/tasks/cubby.md`` has both designs, their measurements and how they
were chosen.
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

import dataclasses  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402

from memgps.settings import check_finite, check_non_negative, check_positive, require  # noqa: E402
from memgps.tasks.arm import BOTTOM, JOINT_NAMES, POINTS, PR2_GAINS, STATE_DIM, TOP  # noqa: E402, F401
from memgps.tasks.base import ConditionDistribution  # noqa: E402
from memgps.tasks.mujoco_task import (  # noqa: E402
    ConditionSpec,
    MetricSpec,
    ModelSpec,
    MujocoTaskSpec,
    ObservationSpec,
    TargetSpec,
    Waypoint,
)

OBJECTS = ("plate", "bottle")
SLOTS = ("horizontal", "vertical")
CONDITIONS = tuple((obj, slot) for obj in OBJECTS for slot in SLOTS)
"""``(object, slot)`` of conditions 0..3."""

POINT_SITES = ("object_bottom", "object_top")
CAMERA = "overview"
TOUCH_SITE = "object_nose"
TOUCH_SENSOR = "object_touch"
"""The touch sensor on the object's front end (the touch design's one sense of the slot)."""

DEFAULT_INITIAL_QPOS = (0.0, 1.2563, 0.0, -2.3186, 0.0, 1.0623, 0.0)
"""Gripper level and unrolled, the object's centre at about (0.60, 0, -0.10),
0.15 m in front of the cubby's mouth: as far back as the elbow allows (its
limit is -2.32), to leave room for the roll before the mouth."""

SUCCESS_TOLERANCE = 0.05
"""Both object points within this distance (m) of their targets at the end."""


def needs_roll(obj: str, slot: str) -> bool:
    """Whether the object must be rolled 90 degrees to pass the slot: the flat
    plate fits the horizontal slot, the upright bottle the vertical one."""
    return (obj == "plate") == (slot == "vertical")


@dataclass(frozen=True)
class CubbyGeometry:
    """Every dimension of the cubby scene (metres, kilograms).

    Attributes:
        slot_center: the slot's centre on the cubby's front face (world).
        slot_length, slot_width: the slot's long and short sides (the long
            side along y for the horizontal slot, along z for the vertical one).
        front_thickness: the front wall's thickness (along x).
        cubby_half_size: the cubby's outer half-size across (y and z).
        interior_depth: from the front wall's back face to the back wall.
        wall_thickness: back and side walls.
        grip_offset: the object's centre ``O`` from the wrist along the tool
            axis (the tool point is at 0.16).
        point_offset: the points at ``O -/+ point_offset`` along the object's axis.
        plate_size: the plate's full extents (depth along the tool axis, width
            across, thickness along its axis).
        plate_mass: its mass.
        bottle_radius, bottle_length: the bottle (a capsule, length tip to tip).
        bottle_mass: its mass.
        target_depth: the target centre's distance behind the front face.
        cubby_friction: sliding friction of the cubby's walls (a contact takes
            the larger of its two geoms' values; the object's is the arm's 0.5).
        plate_roll, bottle_roll: the target roll (degrees about +x, the tool
            axis) of each object where it must roll to pass the slot (+90
            or -90; +90 lays the object's axis along -y).
        mouth_depth: the depth (along x) of the cubby's mouth, a tunnel in
            front of the front wall whose opening is a cross: a horizontal
            and a vertical arm, ``mouth_length`` x ``mouth_width`` each. The
            object enters it in one of the two orientations or not at all,
            the same in every condition, and cannot turn inside it, so the
            slot is felt only at the tunnel's end (0: no mouth; then the slot's
            edges turn an object rolled halfway into the slot, which a
            reactive policy can exploit).
        mouth_length, mouth_width: the long and the short side of the
            mouth's arms (the long side only 2 cm longer than the bottle on
            each side, so that an object cannot turn the corner from one arm
            into the other).
    """

    slot_center: tuple[float, float, float] = (0.85, 0.0, -0.10)
    slot_length: float = 0.34
    slot_width: float = 0.13
    front_thickness: float = 0.03
    cubby_half_size: float = 0.22
    interior_depth: float = 0.30
    wall_thickness: float = 0.02
    grip_offset: float = 0.22
    point_offset: float = 0.10
    plate_size: tuple[float, float, float] = (0.12, 0.20, 0.015)
    plate_mass: float = 0.35
    bottle_radius: float = 0.03
    bottle_length: float = 0.24
    bottle_mass: float = 1.0
    target_depth: float = 0.10
    cubby_friction: float = 0.5
    plate_roll: float = 90.0
    bottle_roll: float = 90.0
    mouth_depth: float = 0.10
    mouth_length: float = 0.28
    mouth_width: float = 0.11

    def __post_init__(self) -> None:
        check_finite(self)
        for name in ("plate_roll", "bottle_roll"):
            require(self, name, getattr(self, name) in (90.0, -90.0), "+90 or -90 (degrees)")
        check_non_negative(self, "mouth_depth")
        require(self, "mouth_width", self.mouth_depth == 0.0 or 0.0 < self.mouth_width < self.mouth_length
                < 2.0 * self.cubby_half_size,
                f"in (0, mouth_length) with mouth_length < 2 * cubby_half_size; mouth_length = {self.mouth_length!r}, "
                f"cubby_half_size = {self.cubby_half_size!r}")

    def target_center(self) -> np.ndarray:
        """``O*``, the object centre's target (world)."""
        return np.array(self.slot_center) + [self.target_depth, 0.0, 0.0]

    def target_roll(self, obj: str, slot: str) -> float:
        """The roll (degrees about +x) of the object's target pose: 0 where it
        fits unrolled, else ``plate_roll`` or ``bottle_roll``."""
        if not needs_roll(obj, slot):
            return 0.0
        return self.plate_roll if obj == "plate" else self.bottle_roll

    def target_points(self, roll: float, center=None) -> np.ndarray:
        """``(6,)``: the two points' targets, the object's axis rolled ``roll``
        degrees about +x from vertical (+90: along -y), its centre at
        ``center`` (None: :meth:`target_center`)."""
        theta = np.radians(roll)
        axis = np.array([0.0, -np.sin(theta), np.cos(theta)])
        c = self.target_center() if center is None else np.asarray(center, dtype=float)
        return np.concatenate([c - self.point_offset * axis, c + self.point_offset * axis])

    def nose(self, obj: str) -> float:
        """The object's front end along the tool axis, from its centre ``O``."""
        return 0.5 * self.plate_size[0] if obj == "plate" else self.bottle_radius


GEOMETRY = CubbyGeometry()


def _fmt(*values: float) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def scene_mjcf(obj: str, slot: str, geometry: CubbyGeometry = GEOMETRY) -> ET.Element:
    """The cubby scene of one condition, for :func:`memgps.tasks.arm.build_mjcf`.

    Every condition has the same elements in the same order (one layout); only
    parameters differ: the object geom's type, size, mass and material, the
    cubby's orientation and the target markers.
    """
    if obj not in OBJECTS or slot not in SLOTS:
        raise ValueError(f"obj must be one of {OBJECTS} and slot one of {SLOTS}; got {obj!r}, {slot!r}")
    g = geometry
    root = ET.Element("mujoco", model="memgps_cubby")
    asset = ET.SubElement(root, "asset")
    for name, rgba in (
        ("cubby_front", "0.62 0.45 0.28 1"),
        ("cubby_shell", "0.75 0.6 0.42 0.18"),  # see-through, to show the inside
        ("cubby_mouth", "0.5 0.36 0.22 0.3"),  # see-through too, to show the slot behind it
        ("stand", "0.4 0.3 0.2 1"),
        ("plate", "0.92 0.92 0.85 1"),
        ("bottle", "0.15 0.55 0.3 1"),
        ("target", "1 0.85 0 0.6"),
    ):
        ET.SubElement(asset, "material", name=name, rgba=rgba)
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(
        world, "camera", name=CAMERA, pos="0.30 -0.90 0.40", xyaxes="0.849 -0.528 0 0.240 0.385 0.891", fovy="42"
    )

    # The held object, mounted on the gripper: its frame has x along the tool
    # axis and z along the object's axis (the gripper's z).
    body = ET.SubElement(world, "body", name="object", pos=_fmt(g.grip_offset, 0, 0))
    common = dict(name="object", contype="1", conaffinity="0", material=obj)
    if obj == "plate":
        ET.SubElement(body, "geom", type="box", size=_fmt(*(0.5 * np.array(g.plate_size))), mass=_fmt(g.plate_mass), **common)
    else:
        half_cylinder = 0.5 * g.bottle_length - g.bottle_radius
        ET.SubElement(body, "geom", type="capsule", size=_fmt(g.bottle_radius, half_cylinder), mass=_fmt(g.bottle_mass), **common)
    ET.SubElement(body, "site", name=POINT_SITES[0], pos=_fmt(0, 0, -g.point_offset))
    ET.SubElement(body, "site", name=POINT_SITES[1], pos=_fmt(0, 0, g.point_offset))
    # The touch sensor's volume: the front 1.5 cm of the object and 5 mm
    # around it (a touch sensor sums the normal forces of the contacts inside).
    half = (0.5 * np.array(g.plate_size[1:])) if obj == "plate" else np.array([g.bottle_radius, 0.5 * g.bottle_length])
    ET.SubElement(body, "site", name=TOUCH_SITE, type="box", pos=_fmt(g.nose(obj) - 0.0075, 0, 0),
                  size=_fmt(0.0125, *(half + 0.005)), rgba="1 0 0 0")

    # The cubby, in the frame of the horizontal slot: origin at the slot's
    # centre on the front face, x into the cubby, the slot's long side along y.
    # The vertical cubby is the same body turned +90 degrees about x.
    quat = "1 0 0 0" if slot == "horizontal" else _fmt(np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0)
    cubby = ET.SubElement(world, "body", name="cubby", pos=_fmt(*g.slot_center), quat=quat)
    H, ft, wt, D = g.cubby_half_size, g.front_thickness, g.wall_thickness, g.interior_depth
    sl, sw = 0.5 * g.slot_length, 0.5 * g.slot_width
    fx = 0.5 * ft  # the front wall's centre plane
    walls = {
        # front wall: four boxes around the slot opening
        "front_above": ((fx, 0, 0.5 * (sw + H)), (fx, H, 0.5 * (H - sw)), "cubby_front"),
        "front_below": ((fx, 0, -0.5 * (sw + H)), (fx, H, 0.5 * (H - sw)), "cubby_front"),
        "front_left": ((fx, 0.5 * (sl + H), 0), (fx, 0.5 * (H - sl), sw), "cubby_front"),
        "front_right": ((fx, -0.5 * (sl + H), 0), (fx, 0.5 * (H - sl), sw), "cubby_front"),
        # the box behind it
        "back": ((ft + D + 0.5 * wt, 0, 0), (0.5 * wt, H, H), "cubby_shell"),
        "side_left": ((ft + 0.5 * D, H - 0.5 * wt, 0), (0.5 * D, 0.5 * wt, H), "cubby_shell"),
        "side_right": ((ft + 0.5 * D, -H + 0.5 * wt, 0), (0.5 * D, 0.5 * wt, H), "cubby_shell"),
        "top": ((ft + 0.5 * D, 0, H - 0.5 * wt), (0.5 * D, H - wt, 0.5 * wt), "cubby_shell"),
        "bottom": ((ft + 0.5 * D, 0, -H + 0.5 * wt), (0.5 * D, H - wt, 0.5 * wt), "cubby_shell"),
    }
    if g.mouth_depth > 0.0:
        # the mouth: a tunnel of depth md in front of the face, open in a cross
        # (8 boxes around it), unchanged by the vertical cubby's 90 degree turn
        md, mw, ml = g.mouth_depth, 0.5 * g.mouth_width, 0.5 * g.mouth_length
        mx, corner, arm_end = -0.5 * md, 0.5 * (mw + H), 0.5 * (ml + H)
        for sy in (1, -1):
            for sz in (1, -1):
                walls[f"mouth_corner_{'lr'[sy < 0]}{'ab'[sz < 0]}"] = (
                    (mx, sy * corner, sz * corner), (0.5 * md, 0.5 * (H - mw), 0.5 * (H - mw)), "cubby_mouth")
            walls[f"mouth_end_{'lr'[sy < 0]}"] = ((mx, sy * arm_end, 0), (0.5 * md, 0.5 * (H - ml), mw), "cubby_mouth")
            walls[f"mouth_end_{'ab'[sy < 0]}"] = ((mx, 0, sy * arm_end), (0.5 * md, mw, 0.5 * (H - ml)), "cubby_mouth")
    for name, (pos, size, material) in walls.items():
        ET.SubElement(cubby, "geom", name=f"cubby_{name}", type="box", pos=_fmt(*pos), size=_fmt(*size),
                      material=material, friction=_fmt(g.cubby_friction, 0.005, 0.0001), **{"class": "collider"})

    # A post under the cubby, down to the floor (visual only; the floor is at z = -1.1).
    top = g.slot_center[2] - H
    ET.SubElement(world, "geom", name="stand", type="box", material="stand",
                  pos=_fmt(g.slot_center[0] + 0.5 * (ft + D + wt), 0, 0.5 * (top - 1.1)),
                  size=_fmt(0.06, 0.06, 0.5 * (top + 1.1)))
    # The targets of this condition's two points (markers only).
    target = g.target_points(g.target_roll(obj, slot))
    for k, name in enumerate(("target_bottom", "target_top")):
        ET.SubElement(world, "site", name=name, pos=_fmt(*target[3 * k : 3 * k + 3]), size="0.015", material="target")
    sensor = ET.SubElement(root, "sensor")
    ET.SubElement(sensor, "touch", name=TOUCH_SENSOR, site=TOUCH_SITE)
    return root


def cues(conditions=CONDITIONS) -> np.ndarray:
    """``(M, 2)``: ``(object, slot)`` of each condition, object -1 plate / +1
    bottle, slot -1 horizontal / +1 vertical (never zero: zeros are what the
    policy sees after the first step)."""
    return np.array([[2.0 * OBJECTS.index(o) - 1.0, 2.0 * SLOTS.index(s) - 1.0] for o, s in conditions])


@dataclass(frozen=True)
class CubbyCostConfig(arm.PointsCostConfig):
    """Weights of the cubby cost: the fields and defaults of
    :class:`~memgps.tasks.arm.PointsCostConfig` (peg_sort's form), but for
    the point weights.

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,): 2 across the
            approach (y, z), 0.25 along it (x), so that the teachers roll the
            object before they push it into the mouth (with equal weights they
            advance as fast as they roll and jam at the mouth on the
            conditions that need the roll; docs/tasks/cubby.md).
    """

    point_weights: tuple[float, float, float, float, float, float] = (0.25, 2.0, 2.0, 0.25, 2.0, 2.0)


@dataclass(frozen=True)
class CubbyCondition:
    """A cubby condition with its own slot position (what its distribution draws).

    Attributes:
        object, slot: the condition's pair (``"plate"`` or ``"bottle"``,
            ``"horizontal"`` or ``"vertical"``).
        slot_center: the slot's centre on the front face (None: the geometry's).
    """

    object: str
    slot: str
    slot_center: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class CubbyTouch:
    """The touch design (``cue = false``): the slot found by pushing into it.

    No cue: the policy sees the state and the touch sensor on the object's
    front end (:data:`TOUCH_SENSOR`). The cost walks every condition's
    teacher through the same probe: push the object in unrolled, as far as
    the slot lets it (``probe_until``); where the unrolled object does not
    fit (:func:`needs_roll`) the slot stops it at the mouth's end, the sensor
    fires, and the teacher backs out to the start (``retreat_until``), rolls
    and pushes in again. Where it fits, it goes on through. The policy sees
    the same thing in every condition until the object does or does not
    stop, and the slot is behind the mouth, so the contact must be kept
    (memory) for the back-out, the roll and the second push, when nothing
    touches.

    Attributes:
        horizon: control steps ``T`` (the cue design's 100 leave no time for
            the back-out).
        probe_until: the steps ``t <`` this at which the cost of a condition
            that needs the roll pulls the object, unrolled, to ``probe_x``.
        probe_x: where (the object centre's x) the probe pushes: past the
            slot's front face, so that the slot stops it with a push the
            sensor feels.
        retreat_until: the steps ``probe_until <= t <`` this at which that
            cost pulls the object back to its start, unrolled; after it, to
            the target.
        sensor_scale: the touch reading (N) observed as ``tanh(1)``.
        hold_steps: the last steps of the retreat (before ``retreat_until``)
            at which the cost also pulls the arm's joint angles and
            velocities to the start's (``Waypoint.hold_start``), so that the
            arm is back in the state it started from, at rest, and nothing
            but memory carries what was felt: without it a feedforward
            policy kept it in the arm's posture or motion and solved all four
            conditions (docs/tasks/cubby.md). 0: no hold.
        hold_weight: that pull's weight (per radian squared, and per
            (rad/s) squared).
        probe: False drops the waypoints: every condition's cost is its
            target at every step, and nothing tells the teachers to probe
            (docs/tasks/cubby.md measures what then happens).
    """

    horizon: int = 150
    probe_until: int = 25
    probe_x: float = 0.84
    retreat_until: int = 55
    sensor_scale: float = 5.0
    hold_steps: int = 5
    hold_weight: float = 10.0
    probe: bool = True

    def __post_init__(self) -> None:
        check_finite(self)
        require(self, "retreat_until", 0 < self.probe_until < self.retreat_until < self.horizon,
                f"with 0 < probe_until < retreat_until < horizon; got {self.probe_until}, {self.retreat_until}, "
                f"{self.horizon}")
        check_positive(self, "sensor_scale")
        check_non_negative(self, "hold_weight")
        require(self, "hold_steps", 0 <= self.hold_steps < self.retreat_until - self.probe_until,
                f"in [0, retreat_until - probe_until) = [0, {self.retreat_until - self.probe_until})")


@dataclass(frozen=True)
class CubbyOptions:
    """The options of ``cubby`` (``task_options``).

    Attributes:
        initial_qpos: the arm's 7 joint angles at the start of every condition
            (None: :data:`DEFAULT_INITIAL_QPOS`).
        cost_config: the cost weights.
        initial_action_var: exploration variance bound of the initial
            teachers, in N^2 m^2.
        geometry: every dimension of the scene.
        conditions: ``[object, slot]`` pairs (a subset of the four, in the
            order wanted), or :class:`CubbyCondition` tables with a slot
            position of their own (None: all four, :data:`CONDITIONS`).
        cue: True: the policy is told the object and the slot at ``t = 0``
            (the cue design). False: no cue; the slot is felt by touch
            (:class:`CubbyTouch`).
        touch: the touch design's settings (read only with ``cue = false``).
    """

    initial_qpos: tuple[float, float, float, float, float, float, float] | None = None
    cost_config: CubbyCostConfig = field(default_factory=CubbyCostConfig)
    initial_action_var: float = 1.0
    geometry: CubbyGeometry = GEOMETRY
    conditions: tuple[tuple[str, str] | CubbyCondition, ...] | None = None
    cue: bool = True
    touch: CubbyTouch = field(default_factory=CubbyTouch)

    def __post_init__(self) -> None:
        check_positive(self, "initial_action_var")
        if self.conditions is not None:
            pairs = [(c.object, c.slot, c.slot_center) if isinstance(c, CubbyCondition) else (*c, None)
                     for c in self.conditions]
            require(self, "conditions", all(len(c) == 3 and c[0] in OBJECTS and c[1] in SLOTS for c in pairs)
                    and 0 < len(pairs) == len(set(pairs)),
                    f"distinct [object, slot] pairs (or tables of object, slot and slot_center), object in "
                    f"{OBJECTS} and slot in {SLOTS}")

    def condition_list(self) -> list[tuple[str, str, CubbyGeometry]]:
        """``(object, slot, geometry)`` of every condition."""
        out = []
        for c in self.conditions or CONDITIONS:
            obj, slot, centre = (c.object, c.slot, c.slot_center) if isinstance(c, CubbyCondition) else (*c, None)
            geometry = self.geometry if centre is None else dataclasses.replace(self.geometry, slot_center=tuple(centre))
            out.append((obj, slot, geometry))
        return out


def _points(points: np.ndarray) -> dict[str, tuple[float, ...]]:
    return {site: tuple(p) for site, p in zip(POINT_SITES, np.asarray(points).reshape(2, 3).tolist())}


def _probe(obj: str, slot: str, geometry: CubbyGeometry, touch: CubbyTouch) -> tuple[Waypoint, ...]:
    """The touch design's waypoints of one condition: where the unrolled
    object does not fit, push it in unrolled, then back to the start."""
    if not touch.probe or not needs_roll(obj, slot):
        return ()
    _, y, z = geometry.slot_center
    start = {site: TargetSpec(site=site) for site in POINT_SITES}
    hold_from = touch.retreat_until - touch.hold_steps
    waypoints = [
        Waypoint(until=touch.probe_until, targets=_points(geometry.target_points(0.0, (touch.probe_x, y, z)))),
        Waypoint(until=hold_from, targets=start),
    ]
    if touch.hold_steps:
        waypoints.append(Waypoint(until=touch.retreat_until, targets=start, hold_start=("qpos", "qvel"),
                                  hold_weight=touch.hold_weight))
    return tuple(waypoints)


def spec(options: CubbyOptions = CubbyOptions()) -> MujocoTaskSpec:
    """The cubby task with these options."""
    g = options.geometry
    listed = options.condition_list()
    touch = options.touch
    conditions = tuple(
        ConditionSpec(
            name=f"{obj}, {slot} slot",
            cue=tuple(cue) if options.cue else (),
            model=ModelSpec(xml=arm.build_mjcf(scene_mjcf(obj, slot, gc), mounts={"object": arm.GRIPPER_BODY})),
            targets=_points(gc.target_points(gc.target_roll(obj, slot))),
            waypoints=() if options.cue else _probe(obj, slot, gc, touch),
        )
        for (obj, slot, gc), cue in zip(listed, cues([(o, s) for o, s, _ in listed]).tolist())
    )
    how = ("object and slot cued at the first step only" if options.cue
           else "the slot found by touch, no cue")
    return arm.arm_spec(
        name="cubby",
        description=f"7-DOF arm pushing a plate or a bottle through a horizontal or vertical slot, {how} (MuJoCo)",
        model=conditions[0].model,
        conditions=conditions,
        sites=POINT_SITES,
        initial_qpos=options.initial_qpos or DEFAULT_INITIAL_QPOS,
        cost=options.cost_config,
        metric=MetricSpec(site=POINT_SITES, threshold=SUCCESS_TOLERANCE),
        initial_action_var=options.initial_action_var,
        camera=CAMERA,
        landmarks={"target": (tuple(g.target_center().tolist()),), "slot": (tuple(g.slot_center),)},
        horizon=arm.HORIZON if options.cue else touch.horizon,
        observation=None if options.cue else ObservationSpec(sensors=(TOUCH_SENSOR,), sensor_scale=touch.sensor_scale),
    )


TOUCH_TRAINING_DEFAULTS = {"iterations": 40, "trajopt": {"min_step_mult": 0.5}, "memory": {"action_cost": 0.1}}
"""The touch design's run settings above the cubby's (tuning seeds,
docs/tasks/cubby.md): 40 iterations, since the teachers of the conditions
that need the roll learn a longer path (in, out, roll, in) than the cue
design's 20 allow; a floor of 0.5 on the KL step multiplier (the
library's 0.01: the step rule froze those teachers 0.1 m short while BADMM
held them to a policy that could not yet follow, as on the task files); and
memory writes costing 0.1 (the library's 1e-3: two runs of the first touch
design had the policy's memory drift 35-225 off the teachers' on its own
rollout)."""


def training_defaults(task_options) -> dict:
    """RunConfig defaults that depend on the cubby's ``task_options``: the
    touch design (``cue = false``) gets :data:`TOUCH_TRAINING_DEFAULTS`."""
    return {} if task_options.get("cue", CubbyOptions.cue) else dict(TOUCH_TRAINING_DEFAULTS)


def _shifted_slot(rng: np.random.Generator, max_shift: float) -> list[float]:
    """The slot's centre moved across the approach by up to ``max_shift`` m
    (a uniform point of the disc of that radius in the y-z plane)."""
    angle = rng.uniform(0.0, 2.0 * np.pi)
    radius = max_shift * np.sqrt(rng.uniform(0.0, 1.0))
    x, y, z = GEOMETRY.slot_center
    return [round(float(c), 4) for c in (x, y + radius * np.cos(angle), z + radius * np.sin(angle))]


def random_conditions(rng: np.random.Generator, max_shift: float = 0.03) -> dict:
    """A random cubby condition set: the cubby (its slot, and the targets with
    it) moved across the approach by up to ``max_shift`` m, the start
    unchanged; ``task_options`` for :class:`CubbyOptions`."""
    return {"geometry": {"slot_center": _shifted_slot(rng, max_shift)}}


@dataclass(frozen=True)
class PairsAndSlots(ConditionDistribution):
    """A cubby condition: one of the four ``(object, slot)`` pairs (uniform),
    its cubby moved across the approach by up to ``max_shift`` m."""

    max_shift: float = 0.03
    labels = ("slot centre y (m)", "slot centre z (m)")

    def draw(self, rng: np.random.Generator, count: int, task_options) -> dict:
        conditions = []
        for _ in range(count):
            obj, slot = CONDITIONS[int(rng.integers(len(CONDITIONS)))]
            conditions.append({"object": obj, "slot": slot, "slot_center": _shifted_slot(rng, self.max_shift)})
        return {**dict(task_options), "conditions": conditions}

    def coordinates(self, task) -> np.ndarray:
        return task.metric_target_centres()[:, 1:]


DISTRIBUTION = PairsAndSlots()
