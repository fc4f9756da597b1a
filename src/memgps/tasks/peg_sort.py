r"""Peg sorting: a 7-DOF arm puts a peg into one of two holes (Zhang et al. 2016).

The model (the shared arm, ``assets/arm.xml``, with the scene ``assets/peg_sort.xml``)
    The 7-DOF arm of :mod:`memgps.tasks.arm` (PR2-like kinematics: shoulder
    pan (z), shoulder lift (y), upper-arm roll (x), elbow flex (y), forearm
    roll (x), wrist flex (y), wrist roll (x); upper arm 0.4 m, forearm 0.321 m;
    torque motors, gear 1, torques in N m) rigidly holds a 0.30 m peg (a
    capsule of radius 0.025) whose tips carry the sites ``peg_bottom`` and
    ``peg_top``, at -0.15 / +0.15 along the peg axis. On a table stand two
    sockets, left (+y, condition 0) and right (-y, condition 1): square holes of
    half-width 0.055 and depth 0.12 whose walls reach out to a half-width of
    0.14. As in the reference peg model: **zero gravity**, RK4, a 0.01 s physics
    step, joint armature 0.04 and damping (10 for the shoulder pan and lift, 1
    for the elbow, 0.1 for the rolls and the wrist flex). Only the peg collides,
    with the table and the sockets; the arm links never collide.

    Torque limits are the reference's +-100 N m scaled per joint by
    ``PR2_GAINS / PR2_GAINS[0]``, but at least +-10 N m (the PR2's wrist limit):
    ``[100, 35, 12.7, 21.8, 10, 10, 10]``. The link inertias are PR2-like, of
    the order of ``PR2_GAINS``; with +-100 N m on every joint the light roll
    links spin fast enough to make the simulation diverge, which these limits
    rule out (bang-bang torques at the limits stay stable). Actions are clipped
    to the limits.

Time
    ``T = 100`` control steps of ``dt = 0.05`` s (5 physics steps each, actions
    held). The action chosen at ``t = 0`` has no physical effect: the system
    applies zero torque during step 0, so (zero velocity, zero gravity, no
    contact) the arm holds its initial pose until the second time step.

State ``x`` (``dX = 26``)
    ``[q (7), qdot (7), p_bottom (3), p_top (3), v_bottom (3), v_top (3)]``
    with the peg points ``p`` in world coordinates and their velocities taken,
    as in the reference, as finite differences ``v_{t+1} = (p_{t+1} - p_t)/dt``
    (zero at ``t = 0``).

Observation ``o`` (``dO = 29``)
    ``[x (26), cue (3)]``: the cue is the chosen hole's bottom position at
    ``t = 0`` and zero afterwards, so a policy has to remember it.

Cost (per condition; see :class:`PegSortCostConfig`), as the reference peg example
    * :class:`~memgps.core.costs.PointCost` on the 6 peg-point coordinates, target
      ``[h, h + (0, 0, 0.3)]`` (peg bottom at the hole bottom ``h``, top straight
      above), ``wp = [2, 2, 1, 2, 2, 1]``, ``logl2`` with ``l2 = 10``,
      ``l1 = 0.1``, ``alpha = 1e-5``, constant ramp;
    * a final-only PointCost (``l2 = 0``, ``l1 = 1``, ``alpha = 1e-5``, final
      multiplier 10);
    * :class:`~memgps.core.costs.ActionCost` with weights ``1e-3 / PR2_GAINS``.

    The point costs read ``extras["peg_points"]`` ``(B, T, 6)`` and
    ``extras["peg_points_jacobian"]`` ``(B, T, 6, 26)``: the site Jacobians with
    respect to the joint angles in columns 0..6, zero elsewhere.

Metric
    The distance of the peg bottom to the chosen hole's bottom at the last
    recorded state ``x_{T-1}``; success below the hole depth (0.12 m), which,
    given the socket geometry, means the peg bottom is inside the hole.

Initial teachers
    The reference's ``init_lqr`` around ``x0`` with gains ``1 / PR2_GAINS``
    (:meth:`PegSortTask.initial_controller`).

Physics, speed, rendering
    :class:`~memgps.tasks.arm.PointsArmSystem`: all ``B`` copies step in one
    :class:`mujoco.batch.Batch` call per control step, bit-identical to one
    plain ``MjData`` per copy; ``render_mode="rgb_array"`` renders offscreen
    from the fixed camera ``overview`` (headless through EGL, see
    :mod:`memgps.tasks.arm`). See ``docs/tasks/peg_sort.md`` and
    ``benchmarks/bench_peg_rollouts.py``.
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import Cost  # noqa: E402
from memgps.tasks.arm import (  # noqa: E402, F401  (the layout names are part of this module's API)
    BOTTOM,
    HORIZON,
    JOINT_NAMES,
    NUM_JOINTS,
    POINT_VELOCITIES,
    POINTS,
    PR2_GAINS,
    QDOT,
    STATE_DIM,
    SUBSTEPS,
    ArmTaskEnv,
    PointsArmSystem,
    PointsCostConfig,
    Q,
    TwoPointArmTask,
    default_nthread,
)

__all__ = [
    "ENV_ID",
    "HOLE_DEPTH",
    "HOLE_HALF_WIDTH",
    "JOINT_NAMES",
    "PR2_GAINS",
    "PegSortCostConfig",
    "PegSortEnv",
    "PegSortSystem",
    "PegSortTask",
    "default_nthread",
    "load_model",
    "register_envs",
]

ENV_ID = "memgps/PegSort-v0"

PEG_SITES = ("peg_bottom", "peg_top")
HOLE_BODIES = ("hole_left", "hole_right")
CAMERA = "overview"

DEFAULT_INITIAL_QPOS = np.array([0.0, 0.897, 0.0, -1.621, 0.0, 0.724, 0.0])
"""Peg vertical, its bottom at about (0.75, 0, -0.30): 0.10 m above the socket
rims, midway between the holes."""

HOLE_DEPTH = 0.12
HOLE_HALF_WIDTH = 0.055
SOCKET_HALF_WIDTH = 0.14
PEG_LENGTH = 0.30
PEG_RADIUS = 0.025

CUE_DIM = 3
OBS_DIM = STATE_DIM + CUE_DIM
CUE = slice(26, 29)  # of the observation; the state's layout is arm's

# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
SCENE_XML = arm.asset_path("peg_sort.xml")
"""The peg, table and sockets; :func:`load_model` adds them to the shared arm."""


def _as_hole_positions(hole_positions: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    h = np.array(hole_positions, dtype=float)
    if h.shape != (len(HOLE_BODIES), 3):
        raise ValueError(
            f"hole_positions must be {len(HOLE_BODIES)} 3-D points (left, right), "
            f"shape ({len(HOLE_BODIES)}, 3); got shape {h.shape}"
        )
    if not np.all(np.isfinite(h)):
        raise ValueError(f"hole_positions must be finite; got {h.tolist()}")
    gap = np.max(np.abs(h[0, :2] - h[1, :2]))
    if gap < 2 * SOCKET_HALF_WIDTH:
        raise ValueError(
            "the two sockets would overlap: their centres must be at least "
            f"{2 * SOCKET_HALF_WIDTH} m apart along x or y; got {gap:.3f} m"
        )
    return h


def load_model(hole_positions: Sequence[Sequence[float]] | np.ndarray | None = None) -> mujoco.MjModel:
    """The peg-sort MjModel with the hole bottoms at ``hole_positions``.

    Args:
        hole_positions: ``(2, 3)`` hole-bottom centres (left, right), or None for
            the positions in the XML. The socket bodies are moved there, and the
            table under them: its top goes under the lower socket's floor plate,
            centred in x and y between the sockets.

    Returns:
        A fresh model (each call loads its own copy).
    """
    model = mujoco.MjModel.from_xml_string(arm.build_mjcf(SCENE_XML, mounts={"peg": arm.GRIPPER_BODY}))
    if hole_positions is None:
        return model
    h = _as_hole_positions(hole_positions)
    for name, pos in zip(HOLE_BODIES, h):
        model.body(name).pos[:] = pos
    floor = model.geom(f"{HOLE_BODIES[0]}_floor")
    floor_underside = float(floor.pos[2] - floor.size[2])  # below the hole bottom
    table = model.body("table")
    table.pos[:2] = h[:, :2].mean(axis=0)
    table.pos[2] = h[:, 2].min() + floor_underside
    return model


def _check_model(model: mujoco.MjModel) -> None:
    """The layout this module relies on: the arm's 7 hinges, all moving the peg."""
    arm.check_arm_model(model, JOINT_NAMES)
    body = model.site(PEG_SITES[0]).bodyid[0]
    ancestors = set()
    while body > 0:
        ancestors.add(int(body))
        body = model.body_parentid[body]
    if not all(int(b) in ancestors for b in model.jnt_bodyid):
        raise ValueError("every joint must move the peg")


# --------------------------------------------------------------------------- #
# Physics
# --------------------------------------------------------------------------- #
class PegSortSystem(PointsArmSystem):
    """``B`` copies of the peg-sort arm (:class:`~memgps.tasks.arm.PointsArmSystem`).

    State ``[q, qdot, p_bottom, p_top, v_bottom, v_top]`` (26); observation the
    state and, at ``t == 0``, the chosen hole's bottom (29); extras
    ``peg_points`` ``(B, 6)`` and ``peg_points_jacobian`` ``(B, 6, 26)``.

    Args:
        model: the model (from :func:`load_model`); the batch copies it.
        batch_size: ``B``.
        initial_qpos: ``(7,)`` joint angles at reset (zero velocity).
        hole_positions: ``(M, 3)`` hole bottoms, the cue of each condition.
        substeps: physics steps per control step; ``dt = substeps * timestep``.
        nthread: batch threads (None: :func:`~memgps.tasks.arm.default_nthread`).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        batch_size: int,
        initial_qpos: np.ndarray,
        hole_positions: np.ndarray,
        substeps: int = SUBSTEPS,
        nthread: int | None = None,
    ):
        _check_model(model)
        super().__init__(
            model,
            batch_size,
            sites=PEG_SITES,
            initial_qpos=initial_qpos,
            cues=hole_positions,
            points_key="peg_points",
            camera=CAMERA,
            substeps=substeps,
            nthread=nthread,
        )
        self.hole_positions = self.cues


# --------------------------------------------------------------------------- #
# Task logic
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class PegSortCostConfig(PointsCostConfig):
    """Weights of the peg-sort cost; the defaults are the reference peg
    example's. The fields of :class:`~memgps.tasks.arm.PointsCostConfig`, and:

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,): the points' heights weigh half.
        top_height: the peg-top target's height above the hole bottom.
    """

    point_weights: tuple[float, ...] = (2.0, 2.0, 1.0, 2.0, 2.0, 1.0)
    top_height: float = PEG_LENGTH


class PegSortTask(TwoPointArmTask):
    """Sort the peg into the left (condition 0) or right (condition 1) hole.

    Args:
        hole_positions: ``(2, 3)`` hole-bottom centres (left, right); None for the
            model's (0.75, +-0.25, -0.52). The model's sockets and table follow.
        initial_qpos: ``(7,)`` initial joint angles, the same for both
            conditions; None for :data:`DEFAULT_INITIAL_QPOS`.
        cost_config: cost weights; None for the reference's.
        nthread: threads per batch (None: see :class:`PegSortSystem`).
        initial_action_var: exploration variance bound of the initial teachers
            (:meth:`initial_controller`), in N^2 m^2.
    """

    name = "peg_sort"
    obs_dim = OBS_DIM
    num_conditions = len(HOLE_BODIES)

    def __init__(
        self,
        hole_positions: Sequence[Sequence[float]] | np.ndarray | None = None,
        initial_qpos: Sequence[float] | np.ndarray | None = None,
        cost_config: PegSortCostConfig | None = None,
        nthread: int | None = None,
        initial_action_var: float = 1.0,
    ):
        model = load_model(hole_positions)
        _check_model(model)
        self._set_arm(model, initial_qpos, DEFAULT_INITIAL_QPOS, nthread, initial_action_var)
        self.hole_positions = np.array([self.model.body(n).pos for n in HOLE_BODIES])
        self.hole_positions.flags.writeable = False
        self.cost_config = cost_config or PegSortCostConfig()
        self.hole_depth = HOLE_DEPTH
        self._x0 = self._initial_state()
        self._costs = [self._make_cost(m) for m in range(self.num_conditions)]

    def make_system(self, batch_size: int) -> PegSortSystem:
        return PegSortSystem(
            self.model,
            batch_size,
            initial_qpos=self.initial_qpos,
            hole_positions=self.hole_positions,
            substeps=SUBSTEPS,
            nthread=self.nthread,
        )

    def point_target(self, condition: int) -> np.ndarray:
        """``(6,)``: peg bottom at the hole bottom, peg top ``top_height`` above."""
        self._check_condition(condition)
        h = self.hole_positions[condition]
        return np.concatenate([h, h + np.array([0.0, 0.0, self.cost_config.top_height])])

    def distance(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B,)``: peg bottom at ``x_{T-1}`` to the chosen hole's bottom."""
        states = np.asarray(states)
        conditions = np.asarray(conditions, dtype=int)
        return np.linalg.norm(states[:, -1, BOTTOM] - self.hole_positions[conditions], axis=-1)

    @property
    def success_threshold(self) -> float:
        """The hole depth."""
        return self.hole_depth

    def trace_points(self, states: np.ndarray) -> np.ndarray:
        """``(B, T, 3)``: the peg-bottom trajectories."""
        return np.asarray(states)[..., BOTTOM]

    def condition_names(self) -> list[str]:
        return ["left hole", "right hole"]

    def landmarks(self) -> dict[str, np.ndarray]:
        """The hole bottoms (``(1, 3)`` each) and the peg bottom's start."""
        return {
            "hole_left": self.hole_positions[:1].copy(),
            "hole_right": self.hole_positions[1:].copy(),
            "start": self._x0[None, BOTTOM].copy(),
        }

    # ------------------------------------------------------------ helpers
    def _initial_state(self) -> np.ndarray:
        system = self.make_system(1)
        system.reset(np.zeros(1, dtype=int))
        return system.state()[0]

    def _make_cost(self, condition: int) -> Cost:
        return arm.points_task_cost(self.cost_config, self.point_target(condition), "peg_points", "peg_points_jacobian")


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #
class PegSortEnv(ArmTaskEnv):
    """Gymnasium view of :class:`PegSortTask` (``B = 1``); see :mod:`memgps.tasks.env`.

    Args:
        hole_positions, initial_qpos, cost_config: as :class:`PegSortTask`.
        render_mode: None or ``"rgb_array"`` (offscreen, ``overview`` camera).
        width, height: image size for ``rgb_array`` (at most 640 x 480, the
            model's offscreen buffer).
    """

    def __init__(
        self,
        hole_positions: Sequence[Sequence[float]] | np.ndarray | None = None,
        initial_qpos: Sequence[float] | np.ndarray | None = None,
        render_mode: str | None = None,
        cost_config: PegSortCostConfig | None = None,
        width: int = 640,
        height: int = 480,
    ):
        task = PegSortTask(hole_positions=hole_positions, initial_qpos=initial_qpos, cost_config=cost_config)
        super().__init__(task, render_mode, width, height)


DEFAULT_HOLE_POSITIONS = ((0.75, 0.25, -0.52), (0.75, -0.25, -0.52))
"""The hole bottoms of ``assets/peg_sort.xml`` (left, right)."""


def random_conditions(rng: np.random.Generator, max_shift: float = 0.05) -> dict:
    """A random peg condition set: each hole moved horizontally by up to
    ``max_shift`` m (a uniform point of the disc of that radius) from its
    default position; ``task_options`` for :class:`PegSortTask`."""
    holes = np.array(DEFAULT_HOLE_POSITIONS)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=len(holes))
    radius = max_shift * np.sqrt(rng.uniform(0.0, 1.0, size=len(holes)))
    holes[:, 0] += radius * np.cos(angle)
    holes[:, 1] += radius * np.sin(angle)
    return {"hole_positions": np.round(holes, 4).tolist()}


def register_envs() -> None:
    """Register ``memgps/PegSort-v0`` with Gymnasium (a no-op if already done)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="memgps.tasks.peg_sort:PegSortEnv")
