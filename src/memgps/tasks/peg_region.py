r"""Peg insertion into a hole anywhere in a region: a continuous memory.

peg_sort's arm and peg (:mod:`memgps.tasks.peg_sort`) above a table with one
socket, which lies anywhere in a 20 x 30 cm region of the table (x 0.65-0.85
m, y -0.15-0.15 m, its bottom at z = -0.52; its opening and depth those of
peg_sort's holes). The policy sees the hole's bottom position at step 0 only:
to insert the peg it must keep a continuous value, not one bit. Each
condition is one hole position (its own compiled model); the distribution of
conditions is uniform over the region (:data:`DISTRIBUTION`). State, cost,
metric and teachers are peg_sort's (the metric: the peg bottom's distance to
the hole bottom at ``x_{T-1}``, success below the hole depth, 0.12 m).
``docs/tasks/peg_region.md`` describes it.
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

import functools  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from collections.abc import Mapping  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402

from memgps.settings import check_positive, require  # noqa: E402
from memgps.tasks.base import ConditionDistribution, Task  # noqa: E402
from memgps.tasks.mujoco_task import ConditionSpec, MetricSpec, ModelSpec, MujocoTaskSpec, TargetSpec  # noqa: E402
from memgps.tasks.peg_sort import DEFAULT_INITIAL_QPOS, HOLE_DEPTH, PEG_SITES, SCENE_XML, PegSortCostConfig  # noqa: E402

HOLE = "hole_left"
"""The one socket (peg_sort's left one; the right one is removed)."""

REGION = ((0.65, -0.15), (0.85, 0.15))
"""``((x_min, y_min), (x_max, y_max))`` of the holes' centres, metres."""

HOLE_HEIGHT = -0.52
"""The hole bottom's height (the table top 2 cm below)."""

DEFAULT_HOLES = ((0.70, 0.10, HOLE_HEIGHT), (0.70, -0.10, HOLE_HEIGHT), (0.80, 0.10, HOLE_HEIGHT),
                 (0.80, -0.10, HOLE_HEIGHT))
"""Four holes inside the region, the default conditions."""


@dataclass(frozen=True)
class PegRegionOptions:
    """The options of ``peg_region`` (``task_options``).

    Attributes:
        holes: one hole-bottom position per condition, each inside :data:`REGION`
            at height :data:`HOLE_HEIGHT`.
        initial_qpos: the arm's 7 joint angles at the start (None: peg_sort's).
        cost_config: the cost weights (peg_sort's).
        initial_action_var: exploration variance bound of the initial teachers.
    """

    holes: tuple[tuple[float, float, float], ...] = DEFAULT_HOLES
    initial_qpos: tuple[float, float, float, float, float, float, float] | None = None
    cost_config: PegSortCostConfig = field(default_factory=PegSortCostConfig)
    initial_action_var: float = 1.0

    def __post_init__(self) -> None:
        check_positive(self, "initial_action_var")
        h = np.array(self.holes, dtype=float).reshape(-1, 3)
        (x0, y0), (x1, y1) = REGION
        inside = (h[:, 0] >= x0) & (h[:, 0] <= x1) & (h[:, 1] >= y0) & (h[:, 1] <= y1) & (h[:, 2] == HOLE_HEIGHT)
        require(self, "holes", len(h) > 0 and bool(inside.all()),
                f"at least one [x, y, z] inside x {x0}-{x1}, y {y0}-{y1} at z = {HOLE_HEIGHT}")


@functools.cache
def _scene() -> str:
    """peg_sort's scene with one socket: the arm, the peg, the table, ``hole_left``."""
    root = ET.parse(SCENE_XML).getroot()
    world = root.find("worldbody")
    world.remove(next(b for b in world.findall("body") if b.get("name") == "hole_right"))
    root.set("model", "memgps_peg_region")
    return arm.build_mjcf(root, mounts={"peg": arm.GRIPPER_BODY})


def spec(options: PegRegionOptions = PegRegionOptions()) -> MujocoTaskSpec:
    """The task with these options."""
    top = options.cost_config.top_height
    xml = _scene()
    conditions = tuple(
        ConditionSpec(name=f"hole ({x:+.3f}, {y:+.3f})", cue=(x, y, z), body_pos={HOLE: (x, y, z)},
                      targets={"peg_bottom": TargetSpec(body=HOLE), "peg_top": TargetSpec(body=HOLE, offset=(0.0, 0.0, top))})
        for x, y, z in options.holes
    )
    return arm.arm_spec(
        name="peg_region",
        description="7-DOF arm inserting a peg into a hole anywhere in a 20 x 30 cm region, shown at the first step only",
        model=ModelSpec(xml=xml),
        conditions=conditions,
        sites=PEG_SITES,
        initial_qpos=options.initial_qpos or DEFAULT_INITIAL_QPOS,
        cost=options.cost_config,
        metric=MetricSpec(site="peg_bottom", threshold=HOLE_DEPTH),
        initial_action_var=options.initial_action_var,
        camera="overview",
        landmarks={"region": ((REGION[0][0], REGION[0][1], HOLE_HEIGHT), (REGION[1][0], REGION[1][1], HOLE_HEIGHT))},
    )


@dataclass(frozen=True)
class HolesInRegion(ConditionDistribution):
    """A hole anywhere in :data:`REGION` (uniform), one per condition."""

    labels = ("hole x (m)", "hole y (m)")
    key = "holes"

    def draw(self, rng: np.random.Generator, count: int, task_options: Mapping) -> dict:
        (x0, y0), (x1, y1) = REGION
        xy = np.round(rng.uniform((x0, y0), (x1, y1), size=(count, 2)), 4)
        return {**dict(task_options), "holes": [[x, y, HOLE_HEIGHT] for x, y in xy.tolist()]}

    def coordinates(self, task: Task) -> np.ndarray:
        return np.asarray(task.cues, dtype=float)[:, :2]


DISTRIBUTION = HolesInRegion()
