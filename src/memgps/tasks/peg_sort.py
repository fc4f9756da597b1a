r"""Peg sorting: a 7-DOF arm puts a peg into one of two holes (Zhang et al. 2016).

memgps's arm (:mod:`memgps.tasks.arm`) holds a 0.30 m peg (a capsule of radius
0.025 whose tips carry the sites ``peg_bottom`` and ``peg_top``) above a table
with two sockets, left (+y, condition 0) and right (-y, condition 1): square
holes of half-width 0.055 and depth 0.12 whose walls reach out to a
half-width of 0.14 (the scene ``assets/peg_sort.xml``). Only the peg collides.

* State ``x = [q, qdot, p_bottom, p_top, v_bottom, v_top]`` (26), the arm
  tasks' (:mod:`memgps.tasks.arm`).
* Observation ``[x, cue]`` (29): the cue is the chosen hole's bottom position
  at ``t = 0`` and zero afterwards, so a policy has to remember it.
* Cost: the reference peg example's (:class:`PegSortCostConfig`), the peg
  bottom to the hole bottom and the peg top straight above it.
* Metric: the peg bottom's distance to the hole bottom at ``x_{T-1}``;
  success below the hole depth, which (given the socket geometry) means the
  peg bottom is inside the hole.

:func:`spec` builds the task's :class:`~memgps.tasks.mujoco_task.MujocoTaskSpec`
from :class:`PegSortOptions` (``task_options``); ``docs/tasks/peg_sort.md``
has the geometry, the torque limits and how the task was checked.
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

import functools  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Literal  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from memgps.settings import check_finite, check_positive, require  # noqa: E402
from memgps.tasks.base import ConditionDistribution  # noqa: E402
from memgps.tasks.arm import BOTTOM, JOINT_NAMES, PR2_GAINS, Q, QDOT, STATE_DIM, TOP  # noqa: E402, F401
from memgps.tasks.mujoco_task import (  # noqa: E402
    ConditionSpec,
    MetricSpec,
    ModelSpec,
    MujocoTaskSpec,
    TargetSpec,
    asset_path,
)

PEG_SITES = ("peg_bottom", "peg_top")
HOLE_BODIES = ("hole_left", "hole_right")
CAMERA = "overview"
SCENE_XML = asset_path("peg_sort.xml")
"""The peg, table and sockets, added to the shared arm."""

DEFAULT_INITIAL_QPOS = (0.0, 0.897, 0.0, -1.621, 0.0, 0.724, 0.0)
"""Peg vertical, its bottom at about (0.75, 0, -0.30): 0.10 m above the socket
rims, midway between the holes."""

DEFAULT_HOLE_POSITIONS = ((0.75, 0.25, -0.52), (0.75, -0.25, -0.52))
"""The hole bottoms of ``assets/peg_sort.xml`` (left, right)."""

HOLE_DEPTH = 0.12
HOLE_HALF_WIDTH = 0.055
SOCKET_HALF_WIDTH = 0.14
PEG_LENGTH = 0.30
PEG_RADIUS = 0.025


@dataclass(frozen=True)
class PegSortCostConfig(arm.PointsCostConfig):
    """Weights of the peg-sort cost; the defaults are the reference peg
    example's. The fields of :class:`~memgps.tasks.arm.PointsCostConfig`, and:

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,): the points' heights weigh half.
        top_height: the peg-top target's height above the hole bottom.
    """

    point_weights: tuple[float, float, float, float, float, float] = (2.0, 2.0, 1.0, 2.0, 2.0, 1.0)
    top_height: float = PEG_LENGTH


@dataclass(frozen=True)
class PegSortCondition:
    """A condition of peg_sort with holes of its own (what its distribution draws).

    Attributes:
        hole: the hole to sort the peg into, ``"left"`` or ``"right"``.
        hole_positions: where both holes are in this condition, ``(2, 3)``.
    """

    hole: Literal["left", "right"]
    hole_positions: tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class PegSortOptions:
    """The options of ``peg_sort`` (``task_options``).

    Attributes:
        hole_positions: the hole-bottom centres (left, right), ``(2, 3)``;
            None for the scene's (0.75, +-0.25, -0.52). The sockets move there
            and the table under them (centred between them, its top under
            the lower socket's floor).
        initial_qpos: the arm's 7 joint angles at the start of both
            conditions (None: :data:`DEFAULT_INITIAL_QPOS`).
        cost_config: the cost weights.
        initial_action_var: exploration variance bound of the initial
            teachers, in N^2 m^2.
        conditions: conditions with holes of their own, instead of the two
            conditions (left, right) of ``hole_positions``.
    """

    hole_positions: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    initial_qpos: tuple[float, float, float, float, float, float, float] | None = None
    cost_config: PegSortCostConfig = field(default_factory=PegSortCostConfig)
    initial_action_var: float = 1.0
    conditions: tuple[PegSortCondition, ...] | None = None

    def __post_init__(self) -> None:
        check_finite(self)
        check_positive(self, "initial_action_var")
        for holes in [self.hole_positions] + [c.hole_positions for c in self.conditions or ()]:
            if holes is not None:
                h = np.array(holes, dtype=float)
                require(self, "hole_positions", h.shape == (2, 3) and np.all(np.isfinite(h)),
                        "2 finite 3-D points (left, right)")
                gap = np.max(np.abs(h[0, :2] - h[1, :2]))
                require(self, "hole_positions", gap >= 2 * SOCKET_HALF_WIDTH,
                        f"2 points at least {2 * SOCKET_HALF_WIDTH} m apart along x or y (the sockets would overlap; "
                        f"they are {gap:.3f} m apart)")
        if self.initial_qpos is not None:
            require(self, "initial_qpos", len(self.initial_qpos) == 7 and np.all(np.isfinite(self.initial_qpos)),
                    "7 finite joint angles")


@functools.cache
def _scene() -> tuple[str, float]:
    """The arm with the peg scene (MJCF text), and the depth of the sockets'
    floor plate under the hole bottom."""
    xml = arm.build_mjcf(SCENE_XML, mounts={"peg": arm.GRIPPER_BODY})
    floor = mujoco.MjModel.from_xml_string(xml).geom(f"{HOLE_BODIES[0]}_floor")
    return xml, float(floor.pos[2] - floor.size[2])


def _moved_holes(hole_positions, floor_underside: float) -> tuple[tuple, dict]:
    """The holes as tuples and the body edits that put the sockets there, and the table under them."""
    h = np.array(hole_positions, dtype=float)
    holes = tuple(tuple(p) for p in h.tolist())
    body_pos = {name: tuple(p) for name, p in zip(HOLE_BODIES, holes)}
    body_pos["table"] = (*h[:, :2].mean(axis=0).tolist(), float(h[:, 2].min() + floor_underside))
    return holes, body_pos


def _condition(name: str, hole: str, holes: tuple, top: float, body_pos: dict | None = None) -> ConditionSpec:
    body = HOLE_BODIES[("left", "right").index(hole)]
    return ConditionSpec(name=name, cue=holes[("left", "right").index(hole)], body_pos=body_pos or {}, targets={
        "peg_bottom": TargetSpec(body=body), "peg_top": TargetSpec(body=body, offset=(0.0, 0.0, top))})


def spec(options: PegSortOptions = PegSortOptions()) -> MujocoTaskSpec:
    """The peg-sort task with these options."""
    xml, floor_underside = _scene()
    body_pos = {}
    holes = DEFAULT_HOLE_POSITIONS
    if options.hole_positions is not None:
        holes, body_pos = _moved_holes(options.hole_positions, floor_underside)
    top = options.cost_config.top_height
    if options.conditions is None:
        conditions = tuple(_condition(f"{hole} hole", hole, holes, top) for hole in ("left", "right"))
    else:
        conditions = []
        for m, c in enumerate(options.conditions):
            own, edits = _moved_holes(c.hole_positions, floor_underside)
            conditions.append(_condition(f"{c.hole} hole ({m})", c.hole, own, top, edits))
        conditions = tuple(conditions)
    return arm.arm_spec(
        name="peg_sort",
        description="7-DOF arm sorting a peg into the hole cued at the first step only (MuJoCo)",
        model=ModelSpec(xml=xml, body_pos=body_pos),
        conditions=conditions,
        sites=PEG_SITES,
        initial_qpos=options.initial_qpos or DEFAULT_INITIAL_QPOS,
        cost=options.cost_config,
        metric=MetricSpec(site="peg_bottom", threshold=HOLE_DEPTH),
        initial_action_var=options.initial_action_var,
        camera=CAMERA,
        landmarks={"hole_left": (holes[0],), "hole_right": (holes[1],)},
    )


def _shifted_holes(rng: np.random.Generator, max_shift: float) -> list:
    """The default holes, each moved horizontally by up to ``max_shift`` m (a
    uniform point of the disc of that radius)."""
    holes = np.array(DEFAULT_HOLE_POSITIONS)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=len(holes))
    radius = max_shift * np.sqrt(rng.uniform(0.0, 1.0, size=len(holes)))
    holes[:, 0] += radius * np.cos(angle)
    holes[:, 1] += radius * np.sin(angle)
    return np.round(holes, 4).tolist()


def random_conditions(rng: np.random.Generator, max_shift: float = 0.05) -> dict:
    """A random peg condition set: each hole moved horizontally by up to
    ``max_shift`` m from its default position; ``task_options`` for
    :class:`PegSortOptions`."""
    return {"hole_positions": _shifted_holes(rng, max_shift)}


@dataclass(frozen=True)
class HolesMoved(ConditionDistribution):
    """A peg_sort condition: the left or the right hole (each with
    probability 1/2), both holes moved horizontally by up to ``max_shift`` m
    from their defaults (as :func:`random_conditions`)."""

    max_shift: float = 0.05
    labels = ("hole x (m)", "hole y (m)")

    def draw(self, rng: np.random.Generator, count: int, task_options) -> dict:
        conditions = []
        for _ in range(count):
            hole = "left" if rng.uniform() < 0.5 else "right"
            conditions.append({"hole": hole, "hole_positions": _shifted_holes(rng, self.max_shift)})
        return {**dict(task_options), "conditions": conditions}

    def coordinates(self, task) -> np.ndarray:
        return np.asarray(task.cues, dtype=float)[:, :2]


DISTRIBUTION = HolesMoved()
