r"""Peg sorting: a 7-DOF arm puts a peg into one of two holes (Zhang et al. 2016).

The model (``assets/peg_sort.xml``)
    A 7-DOF arm with PR2-like kinematics -- shoulder pan (z), shoulder lift
    (y), upper-arm roll (x), elbow flex (y), forearm roll (x), wrist flex (y),
    wrist roll (x); upper arm 0.4 m, forearm 0.321 m -- driven by torque motors
    (gear 1, torques in N m). The gripper rigidly holds a 0.30 m peg (a capsule
    of radius 0.025) whose tips carry the sites ``peg_bottom`` and ``peg_top``,
    at -0.15 / +0.15 along the peg axis. On a table stand two sockets, left
    (+y, condition 0) and right (-y, condition 1): square holes of half-width
    0.055 and depth 0.12 whose walls reach out to a half-width of 0.14. As in the
    reference peg model: **zero gravity**, RK4, a 0.01 s physics step, joint
    armature 0.04 and damping (10 for the shoulder pan and lift, 1 for the
    elbow, 0.1 for the rolls and the wrist flex). Only the peg collides, with the
    table and the sockets; the arm links never collide.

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

Speed
    All ``B`` copies step in one :class:`mujoco.batch.Batch` call per control
    step, bit-identical to one plain ``MjData`` per copy; see
    ``docs/tasks/peg_sort.md`` and ``benchmarks/bench_peg_rollouts.py``.

Rendering
    ``render_mode="rgb_array"`` uses MuJoCo's offscreen renderer and the fixed
    camera ``overview``. On Linux this module sets ``MUJOCO_GL=egl`` when the
    variable is unset and libEGL and libOpenGL are installed (headless, no GPU
    needed, through Mesa); that only takes effect if :mod:`mujoco` has not been
    imported before, since mujoco picks its GL backend at import.
"""

from __future__ import annotations

import ctypes.util
import os
import sys


def _default_gl_backend() -> str | None:
    """Set ``MUJOCO_GL=egl`` on Linux if it is unset and libEGL and libOpenGL
    (or libGL) are installed; return the value set, or None.

    Only then: with ``egl`` selected but no GL library, PyOpenGL fails in a way
    that breaks ``import mujoco`` itself, not just rendering.
    """
    if not sys.platform.startswith("linux") or "MUJOCO_GL" in os.environ:
        return None
    find = ctypes.util.find_library
    if find("EGL") and (find("OpenGL") or find("GL")):
        os.environ["MUJOCO_GL"] = "egl"
        return "egl"
    return None


_default_gl_backend()  # before mujoco is imported, which picks its backend then

from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from importlib import resources  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import ActionCost, Cost, CostSum, Penalty, PointCost, Ramp  # noqa: E402
from memgps.core.initialization import init_lqr  # noqa: E402
from memgps.core.lingauss import LinearGaussianController  # noqa: E402
from memgps.tasks.base import BatchedSystem, Task  # noqa: E402
from memgps.tasks.env import TaskEnv  # noqa: E402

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

PR2_GAINS = np.array([3.09, 1.08, 0.393, 0.674, 0.111, 0.152, 0.098])
"""Per-joint torque scale of the reference (PR2 controller gains)."""

JOINT_NAMES = (
    "shoulder_pan",
    "shoulder_lift",
    "upper_arm_roll",
    "elbow_flex",
    "forearm_roll",
    "wrist_flex",
    "wrist_roll",
)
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

SUBSTEPS = 5
HORIZON = 100
NUM_JOINTS = 7
STATE_DIM = 26
CUE_DIM = 3
OBS_DIM = STATE_DIM + CUE_DIM

# Layout of x.
Q = slice(0, 7)
QDOT = slice(7, 14)
POINTS = slice(14, 20)
POINT_VELOCITIES = slice(20, 26)
BOTTOM = slice(14, 17)
CUE = slice(26, 29)

# mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC (contiguous ids): MuJoCo
# resets a copy that raises one of them.
_DIVERGENCE_WARNINGS = slice(mujoco.mjtWarning.mjWARN_BADQPOS.value, mujoco.mjtWarning.mjWARN_BADQACC.value + 1)

# Default threads per batch: one per 5 copies, at most the usable CPUs. Below
# ~8 copies a second thread costs more than it saves; at B = 10 two threads are
# ~1.3-1.6x faster on 2 free cores (see benchmarks/bench_peg_rollouts.py).
_COPIES_PER_THREAD = 5


def default_nthread(batch_size: int) -> int:
    """Threads for a batch of ``batch_size`` copies: ``B // 5``, within [1, CPUs]."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, batch_size // _COPIES_PER_THREAD))


# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
def _model_path() -> str:
    return str(resources.files("memgps.tasks").joinpath("assets", "peg_sort.xml"))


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
    model = mujoco.MjModel.from_xml_path(_model_path())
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
    """The layout this module relies on: 7 hinges in a chain carrying the peg."""
    if model.nq != NUM_JOINTS or model.nv != NUM_JOINTS or model.nu != NUM_JOINTS:
        raise ValueError(f"expected nq = nv = nu = 7; got {model.nq}, {model.nv}, {model.nu}")
    names = tuple(model.joint(j).name for j in range(model.njnt))
    if names != JOINT_NAMES:
        raise ValueError(f"expected joints {JOINT_NAMES}; got {names}")
    if not np.all(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE):
        raise ValueError("every joint must be a hinge")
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
class PegSortSystem(BatchedSystem):
    """``B`` copies of the peg-sort arm on one :class:`mujoco.batch.Batch`.

    Each control step holds the actions for ``substeps`` physics steps in one
    batch call, then reads the peg sites and the joint axes and anchors (whose
    cross products give the site Jacobians exactly, all joints being hinges that
    move the peg), with no per-copy Python work.

    Args:
        model: the model (from :func:`load_model`); the batch copies it.
        batch_size: ``B``.
        initial_qpos: ``(7,)`` joint angles at reset (zero velocity).
        hole_positions: ``(M, 3)`` hole bottoms, the cue of each condition.
        substeps: physics steps per control step; ``dt = substeps * timestep``.
        nthread: batch threads (None: :func:`default_nthread`).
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
        super().__init__(batch_size)
        _check_model(model)
        if nthread is None:
            nthread = default_nthread(batch_size)
        self.model = model
        self.substeps = int(substeps)
        self.dt = self.substeps * float(model.opt.timestep)
        self.initial_qpos = np.array(initial_qpos, dtype=float)
        self.hole_positions = np.array(hole_positions, dtype=float)
        self.action_low = model.actuator_ctrlrange[:, 0].copy()
        self.action_high = model.actuator_ctrlrange[:, 1].copy()
        self.render_size = (480, 640)

        B = batch_size
        self._batch = mujoco.batch.Batch(model, B, nthread=nthread)
        self.nthread = self._batch.nthread
        self._qpos = self._batch.bind("qpos")
        self._qvel = self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        self._site_xpos = self._batch.bind("site_xpos")
        self._xanchor = self._batch.bind("xanchor")
        self._xaxis = self._batch.bind("xaxis")
        self._sites = np.array([model.site(s).id for s in PEG_SITES])

        self._conditions = np.zeros(B, dtype=int)
        self._x = np.zeros((B, STATE_DIM))
        self._jac = np.zeros((B, 6, STATE_DIM))
        self._renderer: mujoco.Renderer | None = None
        self._render_data: mujoco.MjData | None = None
        self._ready = False

    # ---------------------------------------------------------------- API
    def reset(self, conditions: np.ndarray) -> None:
        conditions = np.asarray(conditions, dtype=int)
        if conditions.shape != (self.batch_size,):
            raise ValueError(f"conditions must have shape ({self.batch_size},); got {conditions.shape}")
        M = len(self.hole_positions)
        if np.any((conditions < 0) | (conditions >= M)):
            raise ValueError(f"conditions must be in [0, {M}); got {conditions.tolist()}")
        self._conditions = conditions.copy()
        batch = self._batch
        batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[:] = self.initial_qpos
        self._qvel[:] = 0.0
        self._ctrl[:] = 0.0
        batch.forward(stage=mujoco.mjtStage.mjSTAGE_POS)
        self._x[:] = 0.0
        self._x[:, Q] = self._qpos
        self._read_points()
        self._ready = True

    def state(self) -> np.ndarray:
        self._require_reset()
        return self._x.copy()

    def observation(self, t: int) -> np.ndarray:
        """``(B, 29)``: the state and, at ``t == 0`` only, the chosen hole's bottom."""
        self._require_reset()
        o = np.zeros((self.batch_size, OBS_DIM))
        o[:, :STATE_DIM] = self._x
        if t == 0:
            o[:, CUE] = self.hole_positions[self._conditions]
        return o

    def step(self, t: int, actions: np.ndarray) -> None:
        """Hold the torques ``actions`` (``(B, 7)``, clipped to the limits) for
        ``substeps`` physics steps; at ``t == 0`` apply zero torque instead."""
        self._require_reset()
        u = np.asarray(actions, dtype=float)
        if u.shape != (self.batch_size, NUM_JOINTS):
            raise ValueError(f"actions must have shape ({self.batch_size}, 7); got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("actions must be finite")
        if t == 0:
            self._ctrl[:] = 0.0
        else:
            np.clip(u, self.action_low, self.action_high, out=self._ctrl)
        points_before = self._x[:, POINTS].copy()
        self._batch.step(nstep=self.substeps, stage=mujoco.mjtStage.mjSTAGE_POS)
        self._check_divergence()
        self._x[:, Q] = self._qpos
        self._x[:, QDOT] = self._qvel
        self._read_points()
        self._x[:, POINT_VELOCITIES] = (self._x[:, POINTS] - points_before) / self.dt

    def extras(self) -> dict[str, np.ndarray]:
        """``peg_points`` ``(B, 6)`` and ``peg_points_jacobian`` ``(B, 6, 26)``."""
        self._require_reset()
        return {
            "peg_points": self._x[:, POINTS].copy(),
            "peg_points_jacobian": self._jac.copy(),
        }

    # ---------------------------------------------------------- rendering
    def render(self, b: int = 0) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 image of copy ``b`` from the ``overview`` camera."""
        self._require_reset()
        if self._renderer is None:
            height, width = self.render_size
            try:
                self._renderer = mujoco.Renderer(self.model, height=height, width=width)
            except Exception as err:  # the GL backend is missing or broken
                raise RuntimeError(
                    f"cannot create a MuJoCo renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                    f"{err}. Headless Linux needs MUJOCO_GL=egl (libegl1 + libegl-mesa0) "
                    "or MUJOCO_GL=osmesa, set before mujoco is first imported."
                ) from err
        self._render_data = self._batch.get_data(b, self._render_data)
        mujoco.mj_forward(self.model, self._render_data)
        self._renderer.update_scene(self._render_data, camera=CAMERA)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------ helpers
    def _require_reset(self) -> None:
        if not self._ready:
            raise RuntimeError("call reset(conditions) first")

    def _read_points(self) -> None:
        """Peg points into ``x`` and their Jacobians (w.r.t. ``q``) into ``_jac``."""
        B = self.batch_size
        p = self._site_xpos[:, self._sites]  # (B, 2, 3)
        self._x[:, POINTS] = p.reshape(B, 6)
        # dp/dq_j = axis_j x (p - anchor_j) for hinge j, written out by component
        # (np.cross costs more than the rest of a step's bookkeeping).
        r = p[:, :, None, :] - self._xanchor[:, None, :, :]  # (B, 2, 7, 3)
        a = self._xaxis[:, None, :, :]  # (B, 1, 7, 3)
        jq = np.empty((B, 2, 3, NUM_JOINTS))
        jq[:, :, 0] = a[..., 1] * r[..., 2] - a[..., 2] * r[..., 1]
        jq[:, :, 1] = a[..., 2] * r[..., 0] - a[..., 0] * r[..., 2]
        jq[:, :, 2] = a[..., 0] * r[..., 1] - a[..., 1] * r[..., 0]
        self._jac[:, :, Q] = jq.reshape(B, 6, NUM_JOINTS)

    def _check_divergence(self) -> None:
        counts = self._batch.warning[:, _DIVERGENCE_WARNINGS, 1]
        if counts.any():
            bad = np.flatnonzero(counts.any(axis=1))
            raise RuntimeError(
                f"the simulation diverged in copies {bad.tolist()} (MuJoCo reset them to qpos0), "
                "most likely from torques too large for the step size; reset() to go on"
            )


# --------------------------------------------------------------------------- #
# Task logic
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class PegSortCostConfig:
    """Weights of the peg-sort cost; the defaults are the reference peg example's.

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,).
        l2, l1, alpha: the running ``logl2`` point penalty (constant ramp).
        final_l2, final_l1, final_alpha: the final-only ``logl2`` point penalty.
        final_multiplier: its weight at ``t = T-1``.
        action_weights: ``(7,)`` torque weights, ``1e-3 / PR2_GAINS``.
        top_height: the peg-top target's height above the hole bottom.
        hessian: ``"psd"`` or ``"exact"`` log-penalty Hessian (see costs.py).
    """

    point_weights: tuple[float, ...] = (2.0, 2.0, 1.0, 2.0, 2.0, 1.0)
    l2: float = 10.0
    l1: float = 0.1
    alpha: float = 1e-5
    final_l2: float = 0.0
    final_l1: float = 1.0
    final_alpha: float = 1e-5
    final_multiplier: float = 10.0
    action_weights: tuple[float, ...] = tuple(float(w) for w in 1e-3 / PR2_GAINS)
    top_height: float = PEG_LENGTH
    hessian: str = "psd"


class PegSortTask(Task):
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
    horizon = HORIZON
    state_dim = STATE_DIM
    action_dim = NUM_JOINTS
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
        if not initial_action_var > 0:
            raise ValueError(f"initial_action_var must be > 0; got {initial_action_var}")
        self.initial_action_var = float(initial_action_var)
        self.model = load_model(hole_positions)
        _check_model(self.model)
        self.dt = SUBSTEPS * float(self.model.opt.timestep)
        self.hole_positions = np.array([self.model.body(n).pos for n in HOLE_BODIES])
        self.hole_positions.flags.writeable = False
        q0 = DEFAULT_INITIAL_QPOS if initial_qpos is None else np.asarray(initial_qpos, dtype=float)
        if q0.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"initial_qpos must be 7 finite joint angles; got {q0!r}")
        self.initial_qpos = q0.copy()
        self.initial_qpos.flags.writeable = False
        self.cost_config = cost_config or PegSortCostConfig()
        self.nthread = nthread
        self.action_low = self.model.actuator_ctrlrange[:, 0].copy()
        self.action_high = self.model.actuator_ctrlrange[:, 1].copy()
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

    def initial_state(self, condition: int) -> np.ndarray:
        self._check_condition(condition)
        return self._x0.copy()

    def point_target(self, condition: int) -> np.ndarray:
        """``(6,)``: peg bottom at the hole bottom, peg top ``top_height`` above."""
        self._check_condition(condition)
        h = self.hole_positions[condition]
        return np.concatenate([h, h + np.array([0.0, 0.0, self.cost_config.top_height])])

    def cost(self, condition: int) -> Cost:
        self._check_condition(condition)
        return self._costs[condition]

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

    def initial_controller(self, condition: int) -> LinearGaussianController:
        """The reference peg example's initial teacher: ``init_lqr`` holding
        ``x0`` on a double-integrator guess with gains ``1 / PR2_GAINS``
        (stiffness 1, velocity stiffness 0.5, final weight 50), exploration
        variance at most :attr:`initial_action_var`."""
        return init_lqr(
            self.initial_state(condition),
            self.action_dim,
            self.horizon,
            self.dt,
            init_var=self.initial_action_var,
            stiffness=1.0,
            stiffness_vel=0.5,
            final_weight=50.0,
            init_gains=1.0 / PR2_GAINS,
        )

    # ------------------------------------------------------------ helpers
    def _check_condition(self, condition: int) -> None:
        if not 0 <= int(condition) < self.num_conditions:
            raise ValueError(f"condition must be in [0, {self.num_conditions}); got {condition}")

    def _initial_state(self) -> np.ndarray:
        system = self.make_system(1)
        system.reset(np.zeros(1, dtype=int))
        return system.state()[0]

    def _make_cost(self, condition: int) -> Cost:
        c = self.cost_config
        target = self.point_target(condition)
        keys = dict(points_key="peg_points", jacobian_key="peg_points_jacobian")
        running = PointCost(
            target=target,
            weights=np.asarray(c.point_weights, dtype=float),
            penalty=Penalty(kind="logl2", l2=c.l2, l1=c.l1, alpha=c.alpha, hessian=c.hessian),
            ramp=Ramp("constant"),
            **keys,
        )
        final = PointCost(
            target=target,
            weights=np.asarray(c.point_weights, dtype=float),
            penalty=Penalty(kind="logl2", l2=c.final_l2, l1=c.final_l1, alpha=c.final_alpha, hessian=c.hessian),
            ramp=Ramp("final_only", final_multiplier=c.final_multiplier),
            **keys,
        )
        action = ActionCost(weights=np.asarray(c.action_weights, dtype=float))
        return CostSum(terms=(running, final, action))


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #
class PegSortEnv(TaskEnv):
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
        vis = task.model.vis.global_
        if not (0 < width <= vis.offwidth and 0 < height <= vis.offheight):
            raise ValueError(
                f"width x height must be within the model's offscreen buffer, "
                f"{vis.offwidth} x {vis.offheight}; got {width} x {height}"
            )
        super().__init__(task, render_mode=render_mode)
        self._system.render_size = (int(height), int(width))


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
