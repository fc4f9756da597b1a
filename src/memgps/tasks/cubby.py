r"""Bottle and plate cubby: push the held object through a slot (Zhang et al. 2016).

The paper's second manipulation task. The arm of :mod:`memgps.tasks.arm` holds
a flat plate or a tall bottle rigidly from the first step and must push it
through the slot of a cubby -- horizontal or vertical -- and place it at a
target pose behind the slot. Four conditions: {plate, bottle} x {horizontal,
vertical}. The policy is told the object and the slot at the first step only.

The model (the shared arm, ``assets/arm.xml``, with a scene built here)
    * **Objects**, held at the same place (their centre ``O`` 0.22 m along the
      tool axis from the wrist, 0.06 m beyond the tool point) with their axis
      along the gripper's z: the **plate**, a 0.12 x 0.20 x 0.015 m slab
      (depth along the tool axis x width x thickness) of 0.35 kg lying flat
      when the gripper is level, its axis its normal; the **bottle**, a capsule
      of radius 0.03 and 0.24 m tip to tip, 1.0 kg, standing upright.
    * **Points**: the sites ``object_bottom`` / ``object_top`` at ``O -/+ 0.10``
      along the object's axis: on the bottle's axis, on the plate's normal.
      They sit at the same place in the gripper's frame for both objects, so
      the state does not say which object is held; only the dynamics do (the
      bottle is 2.9 times heavier) and the contacts with the cubby.
    * **Cubby**: a closed box whose front wall (0.03 m thick, its front face at
      x = 0.85) has a 0.34 x 0.13 m slot centred at (0.85, 0, -0.10). It is
      open nowhere else, so the only way to the target is through the slot.
      The interior is 0.30 deep and 0.40 x 0.40 across. The horizontal slot's
      long side is along y; the vertical cubby is the same body turned 90
      degrees about x.
    * **What fits**: the object's cross-section (in the y-z plane) must pass
      the slot. The flat plate (0.20 x 0.015) and the lying bottle (0.24 x
      0.06) fit only the horizontal slot, the plate on edge and the upright
      bottle only the vertical one: the 0.13 m short side is narrower than the
      plate's width and the bottle's length, and leaves 5.75 cm (plate) and
      3.5 cm (bottle) on each side when the object is aligned. A roll error of
      about 36 degrees (plate) or 18 degrees (bottle) jams it.
    * **So the roll required depends on both** the object and the slot: the
      plate needs a 90 degree roll (about the tool axis, which the wrist roll
      provides) for the vertical slot, the bottle for the horizontal slot,
      none otherwise -- an XOR of the two cue bits.
    * **The mouth**: in front of the front wall, a 0.10 m deep tunnel (from
      x = 0.75 to 0.85) whose opening is a cross of two 0.28 x 0.11 m arms,
      one horizontal, one vertical: the same in every condition. Either
      object enters it aligned with one arm (to spare on each side: across
      the arm 2.5 cm for the bottle, 4.75 cm for the plate; along it 2 cm
      and 4 cm), is stopped at its entrance when rolled about 45 degrees
      (whichever slot is behind), and cannot turn once inside (the arms
      are too narrow to turn in and too short to turn the corner into the
      other). So the slot is
      felt only at the tunnel's end, where a wrong roll can be fixed only by
      backing out: the object must be rolled *before* the mouth, which needs
      the cue. Without the mouth (``geometry.mouth_depth = 0``), the slot's
      edges turned an object rolled halfway into the slot's orientation, and
      a feedforward policy solved all four conditions on 6 of 20 seeds.
    * Collisions: only the object (contype 1, conaffinity 0) against the cubby
      (class ``collider``); the arm never collides (as in peg_sort), so the
      gripper may follow the object into the slot. Zero gravity, RK4,
      0.01 s physics steps, as the arm.

Conditions (``condition_names()``)
    0 plate / horizontal (no roll), 1 plate / vertical (roll),
    2 bottle / horizontal (roll), 3 bottle / vertical (no roll). Each is its
    own compiled model (object geometry and mass, cubby orientation, target
    markers), all with one layout, so one :class:`mujoco.batch.Batch` steps
    any mix of conditions.

Time
    ``T = 100`` control steps of ``dt = 0.05`` s (5 physics steps each). The
    action chosen at ``t = 0`` has no physical effect (zero torque), so the
    arm holds its initial pose until the second time step.

State ``x`` (``dX = 26``), what the teachers and the cost see
    ``[q (7), qdot (7), p_bottom (3), p_top (3), v_bottom (3), v_top (3)]``,
    the object points in world coordinates and their finite-difference
    velocities (zero at ``t = 0``), as peg_sort.

Observation ``o`` (``dO = 28``), what the policy sees
    ``[x (26), cue (2)]``: at ``t = 0`` the cue is ``(object, slot)`` with
    object -1 plate / +1 bottle and slot -1 horizontal / +1 vertical; zeros
    for ``t >= 1``.

Start
    The same for every condition: gripper level, the object's centre at
    (0.60, 0, -0.10), on the slot's axis, 0.15 m in front of the mouth (the
    plate's front edge 0.09 m before it), unrolled; the elbow is then 1.4 mrad
    from its limit: the start is as far back as the arm allows.

Target and cost (per condition; see :class:`CubbyCostConfig`)
    The object's centre at (0.95, 0, -0.10), 0.10 m behind the front face
    (0.07 m behind the wall, so the plate is entirely inside), its axis
    vertical (no roll) or along -y (the +90 degree roll about +x):
    ``[O* - 0.1 a, O* + 0.1 a]`` for the two points. The cost is peg_sort's in
    form: a running :class:`~memgps.core.costs.PointCost` (``logl2``) on the 6
    point coordinates, a final-only one, and an
    :class:`~memgps.core.costs.ActionCost` ``1e-3 / PR2_GAINS``; the points
    are weighted 2 across the approach and 0.25 along it, so that the
    teachers roll the object before they push it into the mouth.

Metric
    At the last recorded state ``x_{T-1}``: the larger of the two points'
    distances to their targets. Success below **0.05 m**: both points within
    5 cm. A jammed object stays at least 0.13 m (bottle) or 0.16 m (plate)
    from its target (more if stopped at the mouth), and an object through
    the slot but with the wrong roll (the other target) is 0.14 m off at
    both points.

Initial teachers
    peg_sort's: the reference's ``init_lqr`` holding ``x0`` with gains
    ``1 / PR2_GAINS`` (:meth:`CubbyTask.initial_controller`).
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

import dataclasses  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import Cost  # noqa: E402
from memgps.tasks.arm import (  # noqa: E402, F401  (the layout names are part of this module's API)
    BOTTOM,
    HORIZON,
    JOINT_NAMES,
    NUM_JOINTS,
    POINTS,
    PR2_GAINS,
    QDOT,
    STATE_DIM,
    SUBSTEPS,
    TOP,
    ArmTaskEnv,
    PointsArmSystem,
    PointsCostConfig,
    Q,
    TwoPointArmTask,
)

__all__ = [
    "CONDITIONS",
    "ENV_ID",
    "CubbyCostConfig",
    "CubbyEnv",
    "CubbyGeometry",
    "CubbySystem",
    "CubbyTask",
    "needs_roll",
    "random_conditions",
    "register_envs",
    "scene_mjcf",
]

ENV_ID = "memgps/Cubby-v0"

OBJECTS = ("plate", "bottle")
SLOTS = ("horizontal", "vertical")
CONDITIONS = tuple((obj, slot) for obj in OBJECTS for slot in SLOTS)
"""``(object, slot)`` of conditions 0..3."""

POINT_SITES = ("object_bottom", "object_top")
CAMERA = "overview"
CUE_DIM = 2
OBS_DIM = STATE_DIM + CUE_DIM
CUE = slice(26, 28)  # of the observation; the state's layout is arm's

DEFAULT_INITIAL_QPOS = np.array([0.0, 1.2563, 0.0, -2.3186, 0.0, 1.0623, 0.0])
"""Gripper level and unrolled, the object's centre at about (0.60, 0, -0.10),
0.15 m in front of the cubby's mouth: as far back as the elbow allows (its
limit is -2.32), to leave room for the roll before the mouth (the task reads
the actual start off the model)"""

SUCCESS_TOLERANCE = 0.05
"""Both object points within this distance (m) of their targets at the end."""


def needs_roll(obj: str, slot: str) -> bool:
    """Whether the object must be rolled 90 degrees to pass the slot: the flat
    plate fits the horizontal slot, the upright bottle the vertical one."""
    return (obj == "plate") == (slot == "vertical")


# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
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
            slot is felt only at the tunnel's end (0: no mouth, the design
            before 2026-12-15, which a reactive policy can solve).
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
        for name in ("plate_roll", "bottle_roll"):
            if getattr(self, name) not in (90.0, -90.0):
                raise ValueError(f"geometry.{name} must be +90 or -90 (degrees); got {getattr(self, name)!r}")
        if self.mouth_depth < 0.0:
            raise ValueError(f"geometry.mouth_depth must be >= 0 (0: no mouth); got {self.mouth_depth!r}")
        if self.mouth_depth > 0.0 and not 0.0 < self.mouth_width < self.mouth_length < 2.0 * self.cubby_half_size:
            raise ValueError(
                "geometry needs 0 < mouth_width < mouth_length < 2 * cubby_half_size; got "
                f"mouth_width={self.mouth_width!r}, mouth_length={self.mouth_length!r}, "
                f"cubby_half_size={self.cubby_half_size!r}"
            )

    def target_center(self) -> np.ndarray:
        """``O*``, the object centre's target (world)."""
        return np.array(self.slot_center) + [self.target_depth, 0.0, 0.0]

    def target_roll(self, obj: str, slot: str) -> float:
        """The roll (degrees about +x) of the object's target pose: 0 where it
        fits unrolled, else ``plate_roll`` or ``bottle_roll``."""
        if not needs_roll(obj, slot):
            return 0.0
        return self.plate_roll if obj == "plate" else self.bottle_roll

    def target_points(self, roll: float) -> np.ndarray:
        """``(6,)``: the two points' targets, the object's axis rolled ``roll``
        degrees about +x from vertical (+90: along -y)."""
        theta = np.radians(roll)
        axis = np.array([0.0, -np.sin(theta), np.cos(theta)])
        c = self.target_center()
        return np.concatenate([c - self.point_offset * axis, c + self.point_offset * axis])


GEOMETRY = CubbyGeometry()


def _settings(value, cls, name: str):
    """``value`` as a ``cls`` (a frozen dataclass of floats and tuples of floats):
    an instance, a mapping of some of its fields (the rest at their defaults:
    a table in TOML), or None for the defaults."""
    default = cls()
    if value is None:
        return default
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a {cls.__name__} or a mapping of its fields; got {value!r}")
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(value) - set(fields))
    if unknown:
        raise ValueError(f"{name} has no field {unknown[0]!r}; its fields are {', '.join(fields)}")
    out = {}
    for key, v in value.items():
        current = getattr(default, key)
        if isinstance(current, str):
            out[key] = v
            continue
        arr = None if isinstance(v, (bool, str)) else np.asarray(v, dtype=float)
        if arr is None or arr.shape != np.shape(current) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}.{key} must be finite numbers shaped like {current!r}; got {v!r}")
        out[key] = tuple(float(x) for x in arr) if arr.ndim else float(arr)
    return dataclasses.replace(default, **out)


def _as_conditions(conditions: Sequence[Sequence[str]] | None) -> tuple[tuple[str, str], ...]:
    if conditions is None:
        return CONDITIONS
    out = []
    for c in conditions:
        pair = tuple(c) if isinstance(c, (list, tuple)) else None
        if pair is None or len(pair) != 2 or pair[0] not in OBJECTS or pair[1] not in SLOTS:
            raise ValueError(f"conditions must be [object, slot] pairs with object in {OBJECTS} and slot in {SLOTS}; got {c!r}")
        out.append(pair)
    if not out or len(set(out)) != len(out):
        raise ValueError(f"conditions must be distinct and at least one; got {list(conditions)!r}")
    return tuple(out)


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
    return root


def load_models(
    geometry: CubbyGeometry = GEOMETRY, conditions: Sequence[tuple[str, str]] = CONDITIONS
) -> tuple[mujoco.MjModel, ...]:
    """One model per ``(object, slot)`` condition, in order (all with one layout)."""
    return tuple(
        mujoco.MjModel.from_xml_string(
            arm.build_mjcf(scene_mjcf(obj, slot, geometry), mounts={"object": arm.GRIPPER_BODY})
        )
        for obj, slot in conditions
    )


# --------------------------------------------------------------------------- #
# Physics
# --------------------------------------------------------------------------- #
class CubbySystem(PointsArmSystem):
    """``B`` copies of the cubby arm, each on its condition's model
    (:class:`~memgps.tasks.arm.PointsArmSystem`).

    State (26) ``[q, qdot, p_bottom, p_top, v_bottom, v_top]``; observation
    (28) the state and, at ``t == 0``, the cue ``(object, slot)`` in
    ``{-1, +1}^2``; extras ``object_points`` ``(B, 6)`` and
    ``object_points_jacobian`` ``(B, 6, 26)``.

    Args:
        models: the four conditions' models (:func:`load_models`).
        batch_size: ``B``.
        initial_qpos: ``(7,)`` joint angles at reset (at rest), every condition.
        substeps: physics steps per control step.
        nthread: batch threads (None: :func:`~memgps.tasks.arm.default_nthread`).
        conditions: the ``(object, slot)`` of each model, which sets its cue.
    """

    def __init__(
        self,
        models: Sequence[mujoco.MjModel],
        batch_size: int,
        initial_qpos: np.ndarray,
        substeps: int = SUBSTEPS,
        nthread: int | None = None,
        conditions: Sequence[tuple[str, str]] = CONDITIONS,
    ):
        for m in models:
            arm.check_arm_model(m, JOINT_NAMES)
        super().__init__(
            list(models),
            batch_size,
            sites=POINT_SITES,
            initial_qpos=initial_qpos,
            cues=cues(conditions),
            points_key="object_points",
            camera=CAMERA,
            substeps=substeps,
            nthread=nthread,
        )


def cues(conditions: Sequence[tuple[str, str]] = CONDITIONS) -> np.ndarray:
    """``(M, 2)``: ``(object, slot)`` of each condition, object -1 plate / +1
    bottle, slot -1 horizontal / +1 vertical (never zero: zeros are what the
    policy sees after the first step)."""
    return np.array([[2.0 * OBJECTS.index(o) - 1.0, 2.0 * SLOTS.index(s) - 1.0] for o, s in conditions])


# --------------------------------------------------------------------------- #
# Task logic
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class CubbyCostConfig(PointsCostConfig):
    """Weights of the cubby cost: the fields and defaults of
    :class:`~memgps.tasks.arm.PointsCostConfig` (peg_sort's form), but for
    the point weights.

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,): 2 across the
            approach (y, z), 0.25 along it (x). The object must be rolled
            before it enters the mouth; with equal weights the teachers
            advance as fast as they roll and jam at the mouth on the
            conditions that need the roll (tuning seeds 0-4: 1 memory run in
            5 stable at 1 along x, 4 in 5 at 0.5, 5 in 5 at 0.25).
    """

    point_weights: tuple[float, ...] = (0.25, 2.0, 2.0, 0.25, 2.0, 2.0)


class CubbyTask(TwoPointArmTask):
    """Push a plate or a bottle through a horizontal or vertical slot.

    Args:
        initial_qpos: ``(7,)`` initial joint angles, every condition; None for
            :data:`DEFAULT_INITIAL_QPOS`.
        cost_config: a :class:`CubbyCostConfig`, or a mapping of some of its
            fields (a table in TOML); None for its defaults.
        nthread: threads per batch (None: see :class:`CubbySystem`).
        initial_action_var: exploration variance bound of the initial teachers
            (:meth:`initial_controller`), in N^2 m^2.
        geometry: a :class:`CubbyGeometry`, or a mapping of some of its fields
            (a table in TOML), the others at their defaults; None for the defaults.
        conditions: a subset of the ``[object, slot]`` pairs, in the order
            wanted (e.g. ``[["bottle", "horizontal"]]``); None for all four
            (:data:`CONDITIONS`).
    """

    name = "cubby"
    obs_dim = OBS_DIM
    num_conditions = len(CONDITIONS)

    def __init__(
        self,
        initial_qpos: Sequence[float] | np.ndarray | None = None,
        cost_config: CubbyCostConfig | Mapping[str, Any] | None = None,
        nthread: int | None = None,
        initial_action_var: float = 1.0,
        geometry: CubbyGeometry | Mapping[str, Any] | None = None,
        conditions: Sequence[Sequence[str]] | None = None,
    ):
        self.geometry = _settings(geometry, CubbyGeometry, "geometry")
        self.conditions = _as_conditions(conditions)
        self.num_conditions = len(self.conditions)
        self.models = load_models(self.geometry, self.conditions)
        self._set_arm(self.models[0], initial_qpos, DEFAULT_INITIAL_QPOS, nthread, initial_action_var)
        self.cost_config = _settings(cost_config, CubbyCostConfig, "cost_config")
        self.cues = cues(self.conditions)
        self._targets = np.array([self.geometry.target_points(self.geometry.target_roll(o, s)) for o, s in self.conditions])
        self._targets.flags.writeable = False
        self._x0 = self._initial_state()
        self._costs = [self._make_cost(m) for m in range(self.num_conditions)]

    def make_system(self, batch_size: int) -> CubbySystem:
        return CubbySystem(
            self.models, batch_size, self.initial_qpos, substeps=SUBSTEPS, nthread=self.nthread, conditions=self.conditions
        )

    def point_target(self, condition: int) -> np.ndarray:
        """``(6,)``: the targets of ``[p_bottom, p_top]`` behind the slot."""
        self._check_condition(condition)
        return self._targets[condition].copy()

    def point_distances(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B, 2)``: each point's distance to its target at ``x_{T-1}``."""
        states = np.asarray(states)
        conditions = np.asarray(conditions, dtype=int)
        d = states[:, -1, POINTS] - self._targets[conditions]
        return np.linalg.norm(d.reshape(-1, 2, 3), axis=-1)

    def distance(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B,)``: the larger of the two points' distances to their targets at ``x_{T-1}``."""
        return self.point_distances(states, conditions).max(axis=1)

    @property
    def success_threshold(self) -> float:
        """Both points within 5 cm of their targets."""
        return SUCCESS_TOLERANCE

    def trace_points(self, states: np.ndarray) -> np.ndarray:
        """``(B, T, 3)``: the object centre (midway between the points)."""
        states = np.asarray(states)
        return 0.5 * (states[..., BOTTOM] + states[..., TOP])

    def condition_names(self) -> list[str]:
        return [f"{obj}, {slot} slot" for obj, slot in self.conditions]

    def landmarks(self) -> dict[str, np.ndarray]:
        """The object centre's target, the slot's centre and the start."""
        return {
            "target": self.geometry.target_center()[None],
            "slot": np.array(self.geometry.slot_center)[None],
            "start": 0.5 * (self._x0[None, BOTTOM] + self._x0[None, TOP]),
        }

    # ------------------------------------------------------------ helpers
    def _initial_state(self) -> np.ndarray:
        system = self.make_system(self.num_conditions)
        system.reset(np.arange(self.num_conditions))
        x = system.state()
        system.close()
        if not np.all(x == x[0]):  # the objects' points coincide by construction
            raise AssertionError("the conditions' initial states differ")
        return x[0]

    def _make_cost(self, condition: int) -> Cost:
        return arm.points_task_cost(self.cost_config, self._targets[condition], "object_points", "object_points_jacobian")


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #
class CubbyEnv(ArmTaskEnv):
    """Gymnasium view of :class:`CubbyTask` (``B = 1``); see :mod:`memgps.tasks.env`.

    Args:
        initial_qpos, cost_config, geometry: as :class:`CubbyTask`.
        render_mode: None or ``"rgb_array"`` (offscreen, ``overview`` camera).
        width, height: image size for ``rgb_array`` (at most 640 x 480, the
            model's offscreen buffer).
    """

    def __init__(
        self,
        initial_qpos: Sequence[float] | np.ndarray | None = None,
        render_mode: str | None = None,
        cost_config: CubbyCostConfig | Mapping[str, Any] | None = None,
        width: int = 640,
        height: int = 480,
        geometry: CubbyGeometry | Mapping[str, Any] | None = None,
    ):
        task = CubbyTask(initial_qpos=initial_qpos, cost_config=cost_config, geometry=geometry)
        super().__init__(task, render_mode, width, height)


def random_conditions(rng: np.random.Generator, max_shift: float = 0.03) -> dict:
    """A random cubby condition set: the cubby (its slot, and the targets with
    it) moved across the approach by up to ``max_shift`` m (a uniform point of
    the disc of that radius in the y-z plane), the start unchanged;
    ``task_options`` for :class:`CubbyTask`."""
    angle = rng.uniform(0.0, 2.0 * np.pi)
    radius = max_shift * np.sqrt(rng.uniform(0.0, 1.0))
    x, y, z = GEOMETRY.slot_center
    centre = [x, y + radius * np.cos(angle), z + radius * np.sin(angle)]
    return {"geometry": {"slot_center": [round(float(c), 4) for c in centre]}}


def register_envs() -> None:
    """Register ``memgps/Cubby-v0`` with Gymnasium (a no-op if already done)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="memgps.tasks.cubby:CubbyEnv")
