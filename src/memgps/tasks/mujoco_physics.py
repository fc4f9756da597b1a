r"""Batched MuJoCo physics: ``B`` copies of a model stepped in one call, with named read-outs.

Every MuJoCo task of memgps runs on this module (:mod:`memgps.tasks.mujoco_task`):

:class:`BatchedMujoco`
    ``B`` copies on one :class:`mujoco.batch.Batch`, each running one of a few
    *variants* of the model (models compiled from one MJCF with other
    parameters, e.g. another held object; they must share MjData's layout).
    One call steps every copy; the read-outs are the joint angles and
    velocities, the positions of named sites and their Jacobians with respect
    to the joint angles, computed exactly from the joints' world axes and
    anchors (``axis_j x (p - anchor_j)`` for each hinge ``j`` that moves the
    site, ``axis_j`` for a slide). MuJoCo's divergence warnings are checked
    after every step, and any copy renders offscreen from a camera.

:class:`MujocoSystem`
    A task's state, observation and stepping on top of it: ``x = [q (n),
    qdot (n), p (3 S), v (3 S)]`` for ``n`` joints and ``S`` sites, the site
    positions in world coordinates and their velocities as finite differences
    ``(p_{t+1} - p_t) / dt`` (zero at ``t = 0``), as in the reference. The
    policy sees ``[x[observed], sensors, cue]``: named sensor readings
    (e.g. touch), squashed, and the condition's cue at ``t = 0`` (or at every
    step) and zeros afterwards. With ``first_action_zero`` the action
    chosen at ``t = 0`` has no physical effect (zero torque during step 0), so
    that a policy cannot keep the cue in the motion. Actions are clipped to
    the actuators' control range. :class:`StateLayout` names the entries of ``x``.

Restriction: every joint is a hinge or a slide (one ``qpos`` and one dof each).

Rendering: on Linux, importing this module sets ``MUJOCO_GL=egl`` when the
variable is unset and libEGL and libOpenGL (or libGL) are installed (headless,
no GPU needed, through Mesa); that only takes effect if :mod:`mujoco` has not
been imported before, since mujoco picks its GL backend at import. So the
MuJoCo task modules import this module first.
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
from functools import cached_property  # noqa: E402

import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402

from memgps.tasks.base import BatchedSystem  # noqa: E402
from memgps.threads import SIM_THREADS_ENV, usable_cpus  # noqa: E402

# mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC (contiguous ids): MuJoCo
# resets a copy that raises one of them.
_DIVERGENCE_WARNINGS = slice(mujoco.mjtWarning.mjWARN_BADQPOS.value, mujoco.mjtWarning.mjWARN_BADQACC.value + 1)

# Default threads per batch: one per 5 copies, at most the usable CPUs (below
# about 8 copies a second thread costs more than it saves; see
# benchmarks/bench_peg_rollouts.py and docs/benchmarks.md).
_COPIES_PER_THREAD = 5

# The sizes that make MjData's layout; variants of a model must agree on them.
_LAYOUT_SIZES = (
    "nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "ncam", "nlight", "nmocap",
    "neq", "ntendon", "nsensor", "nsensordata", "nuserdata", "nflex", "nmesh",
)  # fmt: skip


def default_nthread(batch_size: int) -> int:
    """Threads for a batch of ``batch_size`` copies: ``B // 5``, within [1, CPUs]
    (or within [1, ``$MEMGPS_SIM_THREADS``] when that is set)."""
    cpus = usable_cpus()
    cap = os.environ.get(SIM_THREADS_ENV)
    if cap:
        try:
            cpus = int(cap)
        except ValueError:
            raise ValueError(f"${SIM_THREADS_ENV} must be a whole number of threads; got {cap!r}") from None
        if cpus < 1:
            raise ValueError(f"${SIM_THREADS_ENV} must be >= 1; got {cap!r}")
    return max(1, min(cpus, batch_size // _COPIES_PER_THREAD))


def model_names(model: mujoco.MjModel, kind: str) -> list[str]:
    """The names of a model's elements of ``kind`` (``"joint"``, ``"body"``,
    ``"site"``, ``"camera"``), in id order."""
    count = {"joint": model.njnt, "body": model.nbody, "site": model.nsite, "camera": model.ncam}[kind]
    return [getattr(model, kind)(i).name for i in range(count)]


def _ancestor_mask(model: mujoco.MjModel, site_ids: np.ndarray) -> np.ndarray:
    """``(S, njnt)``: 1.0 where joint ``j`` moves site ``s`` (its body is an
    ancestor of, or is, the site's body), else 0.0."""
    mask = np.zeros((len(site_ids), model.njnt))
    for s, site in enumerate(site_ids):
        chain = set()
        body = int(model.site_bodyid[site])
        while body > 0:
            chain.add(body)
            body = int(model.body_parentid[body])
        mask[s] = [float(int(b) in chain) for b in model.jnt_bodyid]
    return mask


@dataclass(frozen=True)
class StateLayout:
    """The entries of ``x = [q (n), qdot (n), p (3 S), v (3 S)]``, by name.

    Attributes:
        joints: the ``n`` joints in the state, in order.
        sites: the ``S`` sites, in order.
    """

    joints: tuple[str, ...]
    sites: tuple[str, ...]

    @property
    def state_dim(self) -> int:
        return 2 * len(self.joints) + 6 * len(self.sites)

    @cached_property
    def entries(self) -> dict[str, np.ndarray]:
        """``name -> indices of x``: ``qpos``, ``qvel``, ``sites``,
        ``site_velocities``, and per joint ``qpos:J`` / ``qvel:J``, per site
        ``pos:S`` / ``vel:S``."""
        n, S = len(self.joints), len(self.sites)
        out = {"qpos": np.arange(n), "qvel": np.arange(n, 2 * n),
               "sites": np.arange(2 * n, 2 * n + 3 * S), "site_velocities": np.arange(2 * n + 3 * S, 2 * n + 6 * S)}
        for j, name in enumerate(self.joints):
            out[f"qpos:{name}"] = np.array([j])
            out[f"qvel:{name}"] = np.array([n + j])
        for s, name in enumerate(self.sites):
            out[f"pos:{name}"] = 2 * n + 3 * s + np.arange(3)
            out[f"vel:{name}"] = 2 * n + 3 * S + 3 * s + np.arange(3)
        return out

    def indices(self, names: Sequence[str]) -> np.ndarray:
        """The indices of the entries ``names``, concatenated."""
        return np.concatenate([self.entries[name] for name in names]) if names else np.zeros(0, dtype=int)


# --------------------------------------------------------------------------- #
# Physics
# --------------------------------------------------------------------------- #
class BatchedMujoco:
    """``B`` copies of a MuJoCo model (hinges and slides) on one :class:`mujoco.batch.Batch`.

    Args:
        models: one :class:`mujoco.MjModel` for every copy, or a sequence of
            *variants* with the same layout (compiled from one MJCF with other
            parameters: other masses, geom sizes or types, body poses); copy
            ``b`` runs the variant :meth:`reset` gives it. The batch reads the
            models; do not edit them afterwards.
        batch_size: ``B``.
        sites: names of the sites to read (positions and Jacobians), in order.
        nthread: batch threads (None: :func:`default_nthread`).

    The live arrays :attr:`qpos`, :attr:`qvel` and :attr:`ctrl` are bound to
    the batch (``(B, nq)``, ``(B, nv)``, ``(B, nu)``); :meth:`site_positions`
    and :meth:`site_jacobians` are computed from the last call's kinematics.
    """

    def __init__(
        self,
        models: mujoco.MjModel | Sequence[mujoco.MjModel],
        batch_size: int,
        sites: Sequence[str],
        nthread: int | None = None,
    ):
        variants = [models] if isinstance(models, mujoco.MjModel) else list(models)
        if not variants or not all(isinstance(m, mujoco.MjModel) for m in variants):
            raise ValueError("models must be an MjModel or a non-empty sequence of MjModels")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1; got {batch_size}")
        base = variants[0]
        for k, m in enumerate(variants[1:], start=1):
            for size in _LAYOUT_SIZES:
                if getattr(m, size) != getattr(base, size):
                    raise ValueError(
                        f"models[{k}] has {size} = {getattr(m, size)}, models[0] {getattr(base, size)}: "
                        "variants must share the layout (compile them from one MJCF with other parameters)"
                    )
            for tree in ("body_parentid", "jnt_bodyid", "site_bodyid"):
                if not np.array_equal(getattr(m, tree), getattr(base, tree)):
                    raise ValueError(f"models[{k}] has another kinematic tree ({tree}) than models[0]")
        one_dof = np.isin(base.jnt_type, (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE))
        if base.nq != base.njnt or base.nv != base.njnt or not np.all(one_dof):
            bad = [base.joint(j).name for j in range(base.njnt) if not one_dof[j]]
            raise ValueError(f"every joint must be a hinge or a slide (one qpos and one dof each); not: {bad}")
        site_ids = []
        for name in sites:
            try:
                site_ids.append(base.site(name).id)
            except KeyError:
                raise ValueError(f"sites: the model has no site {name!r}") from None
        if not site_ids:
            raise ValueError("sites must name at least one site")
        if nthread is None:
            nthread = default_nthread(batch_size)
        self.models = tuple(variants)
        self.model = base
        self.batch_size = int(batch_size)
        self.site_names = tuple(sites)
        self.action_low = base.actuator_ctrlrange[:, 0].copy()
        self.action_high = base.actuator_ctrlrange[:, 1].copy()
        self._batch = mujoco.batch.Batch(base, self.batch_size, nthread=nthread)
        self.nthread = self._batch.nthread
        self.qpos = self._batch.bind("qpos")
        self.qvel = self._batch.bind("qvel")
        self.ctrl = self._batch.bind("ctrl")
        self._site_xpos = self._batch.bind("site_xpos")
        self._sensordata = self._batch.bind("sensordata") if base.nsensordata else None
        self._xanchor = self._batch.bind("xanchor")
        self._xaxis = self._batch.bind("xaxis")
        self._sites = np.array(site_ids)
        self._mask = _ancestor_mask(base, self._sites)
        self._all_move = bool(np.all(self._mask == 1.0))
        self._slides = np.flatnonzero(base.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE)
        self.variants = np.zeros(self.batch_size, dtype=int)
        self._models_set = False  # the batch runs on its own model until the first reset
        self._renderers: dict[tuple[int, int, int], mujoco.Renderer] = {}
        self._render_data: mujoco.MjData | None = None

    # ---------------------------------------------------------------- stepping
    def reset(self, qpos: np.ndarray, variants: np.ndarray | None = None, qvel: np.ndarray | None = None) -> None:
        """Every copy at joint angles ``qpos`` (``(nq,)`` or ``(B, nq)``), at
        rest (or at velocities ``qvel``, ``(nv,)`` or ``(B, nv)``), zero
        controls; copy ``b`` on variant ``variants[b]`` (None: 0)."""
        B = self.batch_size
        v = np.zeros(B, dtype=int) if variants is None else np.asarray(variants, dtype=int)
        if v.shape != (B,) or np.any((v < 0) | (v >= len(self.models))):
            raise ValueError(f"variants must be {B} integers in [0, {len(self.models)}); got {np.asarray(variants).tolist()}")
        if len(self.models) > 1 and not (self._models_set and np.array_equal(v, self.variants)):
            self._batch.set_models([self.models[i] for i in v])
            self._models_set = True
        self.variants = v.copy()
        self._batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        self.qpos[:] = qpos
        self.qvel[:] = 0.0 if qvel is None else qvel
        self.ctrl[:] = 0.0
        self._batch.forward(stage=mujoco.mjtStage.mjSTAGE_POS)

    def step(self, nstep: int) -> None:
        """``nstep`` physics steps of every copy with the controls in :attr:`ctrl`
        held, then the positions refreshed; raises ``RuntimeError`` if a copy
        diverged."""
        self._batch.step(nstep=nstep, stage=mujoco.mjtStage.mjSTAGE_POS)
        self._check_divergence()

    # ---------------------------------------------------------------- read-outs
    def site_positions(self) -> np.ndarray:
        """``(B, S, 3)`` world positions of the sites (a view; copy to keep)."""
        return self._site_xpos[:, self._sites]

    def sensor_data(self) -> np.ndarray:
        """``(B, nsensordata)``: every sensor's reading, as computed during the
        last physics step (so a touch sensor reports the contacts of that
        step; after :meth:`reset`, position sensors read the start and the
        others zero); a view, copy to keep."""
        if self._sensordata is None:
            return np.zeros((self.batch_size, 0))
        return self._sensordata

    def site_jacobians(self, points: np.ndarray | None = None) -> np.ndarray:
        """``(B, S, 3, njnt)``: ``d p_s / d q``, exact: column ``j`` is
        ``axis_j x (p_s - anchor_j)`` for a hinge, ``axis_j`` for a slide, where
        joint ``j`` moves site ``s``, else 0.

        Args:
            points: the site positions if already read, ``(B, S, 3)``.
        """
        p = self.site_positions() if points is None else points
        B, S = p.shape[:2]
        r = p[:, :, None, :] - self._xanchor[:, None, :, :]  # (B, S, J, 3)
        a = self._xaxis[:, None, :, :]  # (B, 1, J, 3)
        # Written out by component: np.cross costs more than the rest of a
        # step's bookkeeping.
        jq = np.empty((B, S, 3, self.model.njnt))
        jq[:, :, 0] = a[..., 1] * r[..., 2] - a[..., 2] * r[..., 1]
        jq[:, :, 1] = a[..., 2] * r[..., 0] - a[..., 0] * r[..., 2]
        jq[:, :, 2] = a[..., 0] * r[..., 1] - a[..., 1] * r[..., 0]
        if len(self._slides):
            jq[..., self._slides] = np.swapaxes(self._xaxis[:, None, self._slides, :], -1, -2)
        if not self._all_move:
            jq *= self._mask[None, :, None, :]
        return jq

    # ---------------------------------------------------------------- rendering
    def render(self, b: int, camera: str, size: tuple[int, int]) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 image of copy ``b`` from the fixed ``camera``;
        ``size`` is ``(H, W)``, within the model's offscreen buffer."""
        variant = int(self.variants[b])
        key = (variant, int(size[0]), int(size[1]))
        renderer = self._renderers.get(key)
        if renderer is None:
            try:
                renderer = mujoco.Renderer(self.models[variant], height=key[1], width=key[2])
            except Exception as err:  # the GL backend is missing or broken
                raise RuntimeError(
                    f"cannot create a MuJoCo renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                    f"{err}. Headless Linux needs MUJOCO_GL=egl (libegl1 + libegl-mesa0) "
                    "or MUJOCO_GL=osmesa, set before mujoco is first imported."
                ) from err
            self._renderers[key] = renderer
        self._render_data = self._batch.get_data(b, self._render_data)
        mujoco.mj_forward(self.models[variant], self._render_data)
        renderer.update_scene(self._render_data, camera=camera)
        return renderer.render()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    def _check_divergence(self) -> None:
        counts = self._batch.warning[:, _DIVERGENCE_WARNINGS, 1]
        if counts.any():
            bad = np.flatnonzero(counts.any(axis=1))
            raise RuntimeError(
                f"the simulation diverged in copies {bad.tolist()} (MuJoCo reset them to qpos0), "
                "most likely from torques too large for the step size; reset() to go on"
            )


def joint_id(model: mujoco.MjModel, name: str) -> int:
    try:
        return int(model.joint(name).id)
    except KeyError:
        names = [model.joint(j).name for j in range(model.njnt)]
        raise ValueError(f"joints: the model has no joint {name!r}; its joints: {names}") from None


# --------------------------------------------------------------------------- #
# The tasks' system
# --------------------------------------------------------------------------- #
def observation_dim(state_dim: int, observed, sensor_dim: int, cue_dim: int) -> int:
    """``dO`` of ``[x[observed], sensors, cue]`` (``observed`` None: all of ``x``)."""
    return (state_dim if observed is None else len(observed)) + sensor_dim + cue_dim


class MujocoSystem(BatchedSystem):
    """``B`` copies of a task's MuJoCo system: joints, named points, a cue.

    State ``x`` (``dX = 2 n + 6 S``): see :class:`StateLayout`. Observation
    ``[x[observed], tanh(s / sensor_scale), cue]``: the readings ``s`` of the
    observed sensors (none by default) during the last physics step, then the
    copy's condition's cue at ``t == 0`` (always, with ``cue_always``), zeros
    afterwards. Sensors are observed, not part of ``x``: what a contact does
    shows in ``x`` a step later, and the teachers' dynamics are fitted on
    ``x`` alone. Extras: ``{points_key}`` ``(B, 3 S)``
    (= ``p``) and ``{points_key}_jacobian`` ``(B, 3 S, dX)``, ``d p / d x``:
    the site Jacobians w.r.t. ``q`` in columns ``0..n-1``, zero elsewhere.

    Args:
        models: one model for every condition, or one per condition (``M``
            variants with one layout; see :class:`BatchedMujoco`).
        batch_size: ``B``.
        layout: the state's joints (actuated, actuator ``i`` on joint ``i``;
            the model's other joints still move, e.g. a target on slides) and
            sites.
        initial_qpos: ``(M, nq)`` joint angles at reset.
        initial_qvel: ``(M, nv)`` joint velocities at reset (None: at rest).
        cues: ``(M, C)``, what the policy sees in each condition (``C`` may be 0).
        substeps: physics steps per control step (actions held);
            ``dt = substeps * timestep``.
        observed: indices of ``x`` the policy sees, in order (None: all of it).
        cue_always: show the cue at every step, not only at ``t == 0``.
        first_action_zero: apply zero torque during step 0 (so that the cue
            cannot be kept in the motion); False applies the action chosen at
            ``t = 0`` like any other.
        camera: the camera :meth:`render` uses (a name, or a :class:`mujoco.MjvCamera`).
        render_size: ``(H, W)`` of rendered images.
        points_key: name of the points in the extras.
        nthread: batch threads (None: :func:`default_nthread`).
        sensors: indices into the model's ``sensordata`` the policy sees, in
            order (None: none).
        sensor_scale: the readings are observed as ``tanh(s / sensor_scale)``,
            so a touch and a hard push differ but neither swamps the rest.
    """

    def __init__(
        self,
        models: mujoco.MjModel | Sequence[mujoco.MjModel],
        batch_size: int,
        *,
        layout: StateLayout,
        initial_qpos: np.ndarray,
        cues: np.ndarray,
        substeps: int,
        initial_qvel: np.ndarray | None = None,
        observed: np.ndarray | None = None,
        cue_always: bool = False,
        first_action_zero: bool = True,
        camera: str | mujoco.MjvCamera | None = None,
        render_size: tuple[int, int] = (480, 640),
        points_key: str = "points",
        nthread: int | None = None,
        sensors: np.ndarray | None = None,
        sensor_scale: float = 1.0,
    ):
        super().__init__(batch_size)
        self.physics = BatchedMujoco(models, batch_size, layout.sites, nthread=nthread)
        model = self.physics.model
        self.model = model
        self.layout = layout
        self._per_condition = not isinstance(models, mujoco.MjModel)
        self._joints = np.array([joint_id(model, j) for j in layout.joints], dtype=int)
        n, S = len(layout.joints), len(layout.sites)
        self.state_dim = layout.state_dim
        self.cues = np.asarray(cues, dtype=float)
        self.cue_dim = self.cues.shape[1]
        self.cue_always = bool(cue_always)
        self._observed = observed
        self._sensors = np.zeros(0, dtype=int) if sensors is None else np.asarray(sensors, dtype=int)
        if self._sensors.size and (self._sensors.min() < 0 or self._sensors.max() >= model.nsensordata):
            raise ValueError(f"sensors must index the model's {model.nsensordata} sensordata entries; "
                             f"got {self._sensors.tolist()}")
        if not sensor_scale > 0.0:
            raise ValueError(f"sensor_scale must be > 0; got {sensor_scale!r}")
        self.sensor_scale = float(sensor_scale)
        self.sensor_dim = len(self._sensors)
        self.obs_dim = observation_dim(self.state_dim, observed, self.sensor_dim, self.cue_dim)
        self.initial_qpos = np.asarray(initial_qpos, dtype=float)
        self.initial_qvel = initial_qvel
        self.first_action_zero = bool(first_action_zero)
        self.substeps = int(substeps)
        self.dt = self.substeps * float(model.opt.timestep)
        self.action_low = self.physics.action_low
        self.action_high = self.physics.action_high
        self.camera = camera
        self.render_size = render_size
        self.points_key = points_key
        P = 3 * S
        self._q = slice(0, n)
        self._qdot = slice(n, 2 * n)
        self._points = slice(2 * n, 2 * n + P)
        self._velocities = slice(2 * n + P, 2 * n + 2 * P)
        self._conditions = np.zeros(batch_size, dtype=int)
        self._x = np.zeros((batch_size, self.state_dim))
        self._jac = np.zeros((batch_size, P, self.state_dim))
        self._ready = False

    @property
    def num_conditions(self) -> int:
        return len(self.cues)

    # ---------------------------------------------------------------- API
    def reset(self, conditions: np.ndarray) -> None:
        conditions = np.asarray(conditions, dtype=int)
        if conditions.shape != (self.batch_size,):
            raise ValueError(f"conditions must have shape ({self.batch_size},); got {conditions.shape}")
        M = self.num_conditions
        if np.any((conditions < 0) | (conditions >= M)):
            raise ValueError(f"conditions must be in [0, {M}); got {conditions.tolist()}")
        self._conditions = conditions.copy()
        v0 = None if self.initial_qvel is None else self.initial_qvel[conditions]
        self.physics.reset(self.initial_qpos[conditions], conditions if self._per_condition else None, qvel=v0)
        self._x[:] = 0.0
        self._x[:, self._q] = self.physics.qpos[:, self._joints]
        if v0 is not None:
            self._x[:, self._qdot] = self.physics.qvel[:, self._joints]
        self._read_points()
        self._ready = True

    def state(self) -> np.ndarray:
        self._require_reset()
        return self._x.copy()

    def observation(self, t: int) -> np.ndarray:
        """``(B, dO)``: the state (``x[observed]``), the squashed sensor
        readings (as MuJoCo last computed them: at ``t == 0`` a position
        sensor reads the start, a touch or velocity sensor zero) and, at
        ``t == 0`` only (or always, ``cue_always``), the condition's cue."""
        self._require_reset()
        o = np.zeros((self.batch_size, self.obs_dim))
        seen = self.obs_dim - self.cue_dim - self.sensor_dim
        o[:, :seen] = self._x if self._observed is None else self._x[:, self._observed]
        if self.sensor_dim:
            o[:, seen:seen + self.sensor_dim] = np.tanh(self.physics.sensor_data()[:, self._sensors] / self.sensor_scale)
        if t == 0 or self.cue_always:
            o[:, seen + self.sensor_dim:] = self.cues[self._conditions]
        return o

    def step(self, t: int, actions: np.ndarray) -> None:
        """Hold the torques ``actions`` (``(B, nu)``, clipped to the limits) for
        ``substeps`` physics steps; at ``t == 0`` apply zero torque instead
        (with ``first_action_zero``)."""
        self._require_reset()
        u = np.asarray(actions, dtype=float)
        nu = self.model.nu
        if u.shape != (self.batch_size, nu):
            raise ValueError(f"actions must have shape ({self.batch_size}, {nu}); got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("actions must be finite")
        physics = self.physics
        if t == 0 and self.first_action_zero:
            physics.ctrl[:] = 0.0
        else:
            np.clip(u, self.action_low, self.action_high, out=physics.ctrl)
        points_before = self._x[:, self._points].copy()
        physics.step(self.substeps)
        self._x[:, self._q] = physics.qpos[:, self._joints]
        self._x[:, self._qdot] = physics.qvel[:, self._joints]
        self._read_points()
        self._x[:, self._velocities] = (self._x[:, self._points] - points_before) / self.dt

    def extras(self) -> dict[str, np.ndarray]:
        """``{points_key}`` ``(B, 3 S)`` and ``{points_key}_jacobian`` ``(B, 3 S, dX)``."""
        self._require_reset()
        return {
            self.points_key: self._x[:, self._points].copy(),
            f"{self.points_key}_jacobian": self._jac.copy(),
        }

    # ---------------------------------------------------------- rendering
    def render(self, b: int = 0) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 image of copy ``b`` from :attr:`camera`
        (``render_size`` is ``(H, W)``)."""
        self._require_reset()
        return self.physics.render(b, self.camera, self.render_size)

    def close(self) -> None:
        self.physics.close()

    # ------------------------------------------------------------ helpers
    def _require_reset(self) -> None:
        if not self._ready:
            raise RuntimeError("call reset(conditions) first")

    def _read_points(self) -> None:
        """Points into ``x`` and their Jacobians (w.r.t. ``q``) into ``_jac``."""
        B = self.batch_size
        p = self.physics.site_positions()  # (B, S, 3)
        self._x[:, self._points] = p.reshape(B, -1)
        jq = self.physics.site_jacobians(p)[..., self._joints]  # (B, S, 3, n)
        self._jac[:, :, self._q] = jq.reshape(B, -1, len(self._joints))
