r"""The arm the MuJoCo tasks share: its model, its batched physics, its state.

Three layers, as in the dm_control suite; the tasks (``peg_sort``, ``cubby``)
add only their scene and their task logic (conditions, cost, metric):

The model (``assets/arm.xml`` and :func:`build_mjcf`)
    A 7-DOF arm with PR2-like kinematics driven by torque motors (see the XML's
    header for links, masses, damping and torque limits). :func:`build_mjcf`
    appends a task's *scene* -- an MJCF file or element tree with materials,
    fixtures, cameras and the held object -- to the arm, and *mounts* named
    scene bodies on named arm bodies (the held object on ``gripper_link``), so
    that every task runs the same arm without a copy of it.

The physics (:class:`ArmPhysics`)
    ``B`` copies on one :class:`mujoco.batch.Batch`, each running one of a few
    *variants* of the model (models compiled from one scene with different
    parameters, e.g. another held object; they must share MjData's layout).
    One call steps every copy; the read-outs are named: joint angles and
    velocities, the positions of named sites and their Jacobians with respect
    to the joint angles, computed exactly from the joints' world axes and
    anchors (``axis_j x (p - anchor_j)`` for each hinge ``j`` that moves the
    site). MuJoCo's divergence warnings are checked after every step, and any
    copy can be rendered offscreen from a named camera.

The state of the arm tasks (:class:`PointsArmSystem`)
    ``x = [q, qdot, p, v]``: the joint angles and velocities, the positions
    ``p`` of named sites (the "points" of the paper: two 3-D points on the held
    object) and their velocities ``v``, taken as finite differences
    ``(p_{t+1} - p_t) / dt`` (zero at ``t = 0``), as in the reference. The
    policy sees ``[x, cue]``, the cue being the condition's vector at ``t = 0``
    and zeros afterwards; the action chosen at ``t = 0`` has no physical
    effect (zero torque during step 0), so with zero velocity, zero gravity and
    no contact the arm holds its initial pose until the second time step and
    a policy has to remember the cue. Actions are clipped to the torque limits.

Rendering
    On Linux, importing this module sets ``MUJOCO_GL=egl`` when the variable is
    unset and libEGL and libOpenGL (or libGL) are installed (headless, no GPU
    needed, through Mesa); that only takes effect if :mod:`mujoco` has not
    been imported before, since mujoco picks its GL backend at import.

Nothing here is specific to the 7-DOF arm but :data:`PR2_GAINS`,
:data:`JOINT_NAMES` and ``assets/arm.xml``: :class:`ArmPhysics` and
:class:`PointsArmSystem` take any model whose joints are hinges or slides (a
chain or a tree; a slide's Jacobian column is its world axis) and any named
sites; :class:`PointsArmSystem` can keep a subset of the joints in the state
(Gymnasium's Reacher: its two arm hinges, not the target's slides), start from
non-zero velocities, show the policy a part of the state, show the cue at
every step, and apply the first action (see its arguments).
:mod:`memgps.tasks.mujoco_task` builds tasks from TOML files on these.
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

import copy  # noqa: E402
import xml.etree.ElementTree as ET  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from importlib import resources  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import ActionCost, Cost, CostSum, Penalty, PointCost, Ramp  # noqa: E402
from memgps.core.initialization import init_lqr  # noqa: E402
from memgps.core.lingauss import LinearGaussianController  # noqa: E402
from memgps.tasks.base import BatchedSystem, Task, check_settings  # noqa: E402
from memgps.tasks.env import TaskEnv  # noqa: E402
from memgps.threads import SIM_THREADS_ENV, usable_cpus  # noqa: E402

__all__ = [
    "ARM_XML",
    "ArmPhysics",
    "ArmTaskEnv",
    "JOINT_NAMES",
    "PR2_GAINS",
    "PointsArmSystem",
    "TwoPointArmTask",
    "asset_path",
    "build_mjcf",
    "check_arm_model",
    "default_nthread",
]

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

# mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC (contiguous ids): MuJoCo
# resets a copy that raises one of them.
_DIVERGENCE_WARNINGS = slice(mujoco.mjtWarning.mjWARN_BADQPOS.value, mujoco.mjtWarning.mjWARN_BADQACC.value + 1)

# Default threads per batch: one per 5 copies, at most the usable CPUs. Below
# ~8 copies a second thread costs more than it saves; at B = 10 two threads are
# ~1.3-1.6x faster on 2 free cores (see benchmarks/bench_peg_rollouts.py).
_COPIES_PER_THREAD = 5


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


# --------------------------------------------------------------------------- #
# Model
# --------------------------------------------------------------------------- #
def asset_path(name: str) -> str:
    """Path of ``memgps/tasks/assets/NAME``."""
    return str(resources.files("memgps.tasks").joinpath("assets", name))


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


def check_arm_model(model: mujoco.MjModel, joints: Sequence[str] = JOINT_NAMES) -> None:
    """Raise ``ValueError`` unless ``model``'s joints are exactly the hinges
    ``joints`` (in order), each with one actuator: the arm tasks' layout."""
    n = len(joints)
    if model.nq != n or model.nv != n or model.nu != n:
        raise ValueError(f"expected nq = nv = nu = {n}; got {model.nq}, {model.nv}, {model.nu}")
    names = tuple(model.joint(j).name for j in range(model.njnt))
    if names != tuple(joints):
        raise ValueError(f"expected joints {tuple(joints)}; got {names}")
    if not np.all(model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE):
        raise ValueError("every joint must be a hinge")


# The sizes that make MjData's layout; variants of a model must agree on them.
_LAYOUT_SIZES = (
    "nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "ncam", "nlight", "nmocap",
    "neq", "ntendon", "nsensor", "nsensordata", "nuserdata", "nflex", "nmesh",
)  # fmt: skip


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


# --------------------------------------------------------------------------- #
# Physics
# --------------------------------------------------------------------------- #
class ArmPhysics:
    """``B`` copies of a hinge-jointed MuJoCo model on one :class:`mujoco.batch.Batch`.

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


def _joint_id(model: mujoco.MjModel, name: str) -> int:
    try:
        return int(model.joint(name).id)
    except KeyError:
        names = [model.joint(j).name for j in range(model.njnt)]
        raise ValueError(f"joints: the model has no joint {name!r}; its joints: {names}") from None


# --------------------------------------------------------------------------- #
# The state of the arm tasks
# --------------------------------------------------------------------------- #
class PointsArmSystem(BatchedSystem):
    """The arm tasks' system: joints, named points on the held object, a cue.

    State ``x`` (``dX = 2 n + 6 S`` for ``n`` joints and ``S`` sites):
    ``[q (n), qdot (n), p (3 S), v (3 S)]``, the site positions ``p`` in world
    coordinates and their finite-difference velocities ``v``. Observation
    ``[x, cue]``: the copy's condition's cue at ``t == 0``, zeros afterwards.
    Extras: ``{points_key}`` ``(B, 3 S)`` (= ``p``) and
    ``{points_key}_jacobian`` ``(B, 3 S, dX)``, ``d p / d x``: the site
    Jacobians w.r.t. ``q`` in columns ``0..n-1``, zero elsewhere.

    Args:
        models: one model for every condition, or one per condition (``M``
            variants with one layout; see :class:`ArmPhysics`).
        batch_size: ``B``.
        sites: the ``S`` point sites.
        initial_qpos: joint angles at reset (at rest): ``(n,)`` for every
            condition, or ``(M, n)``.
        cues: ``(M, C)``, what the policy sees at ``t == 0`` in each condition
            (give every condition a non-zero cue: zeros are what ``t >= 1`` shows).
        points_key: name of the points in the extras (``"peg_points"``, ...).
        camera: the camera :meth:`render` uses (a name, or a
            :class:`mujoco.MjvCamera`).
        substeps: physics steps per control step (actions held);
            ``dt = substeps * timestep``.
        nthread: batch threads (None: :func:`default_nthread`).
        joints: the joints in the state, by name (None: every joint, ``n``
            is then ``njnt``); the others still move (e.g. a target on slides).
        initial_qvel: joint velocities at reset, ``(njnt,)`` or ``(M, njnt)``
            (None: at rest).
        observed: indices of ``x`` the policy sees, in order (None: all of it);
            the observation is ``[x[observed], cue]``.
        cue_always: show the cue at every step, not only at ``t == 0``.
        freeze_first_step: apply zero torque during step 0 (the arm tasks'
            choice, so that the cue cannot be kept in the arm's motion);
            False applies the action chosen at ``t = 0`` like any other.
    """

    def __init__(
        self,
        models: mujoco.MjModel | Sequence[mujoco.MjModel],
        batch_size: int,
        *,
        sites: Sequence[str],
        initial_qpos: np.ndarray,
        cues: np.ndarray,
        points_key: str,
        camera: str,
        substeps: int,
        nthread: int | None = None,
        joints: Sequence[str] | None = None,
        initial_qvel: np.ndarray | None = None,
        observed: Sequence[int] | None = None,
        cue_always: bool = False,
        freeze_first_step: bool = True,
    ):
        super().__init__(batch_size)
        cues = np.array(cues, dtype=float)
        if cues.ndim != 2 or len(cues) < 1 or not np.all(np.isfinite(cues)):
            raise ValueError(f"cues must be finite, shape (M, C) with M >= 1; got shape {cues.shape}")
        M = len(cues)
        per_condition = not isinstance(models, mujoco.MjModel)
        if per_condition and len(models) != M:
            raise ValueError(f"models must be one MjModel or one per condition ({M}); got {len(models)}")
        self.physics = ArmPhysics(models, batch_size, sites, nthread=nthread)
        model = self.physics.model
        J = model.njnt
        q0 = np.array(initial_qpos, dtype=float)
        if q0.shape not in ((J,), (M, J)) or not np.all(np.isfinite(q0)):
            raise ValueError(f"initial_qpos must be finite, shape ({J},) or ({M}, {J}); got shape {q0.shape}")
        v0 = None if initial_qvel is None else np.array(initial_qvel, dtype=float)
        if v0 is not None and (v0.shape not in ((J,), (M, J)) or not np.all(np.isfinite(v0))):
            raise ValueError(f"initial_qvel must be finite, shape ({J},) or ({M}, {J}); got shape {v0.shape}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1; got {substeps}")
        self._joints = np.arange(J) if joints is None else np.array([_joint_id(model, j) for j in joints], dtype=int)
        n = len(self._joints)
        self.model = model
        self.num_joints = n
        self.num_points = len(sites)
        self.state_dim = 2 * n + 6 * self.num_points
        self._observed = None if observed is None else np.array(observed, dtype=int)
        if self._observed is not None and (
            self._observed.ndim != 1 or np.any((self._observed < 0) | (self._observed >= self.state_dim))
        ):
            raise ValueError(f"observed must be indices in [0, {self.state_dim}); got {list(observed)}")
        self.cue_dim = cues.shape[1]
        seen = self.state_dim if self._observed is None else len(self._observed)
        self.obs_dim = seen + self.cue_dim
        self.cues = cues
        self.cue_always = bool(cue_always)
        self.freeze_first_step = bool(freeze_first_step)
        self.initial_qvel = v0
        self.initial_qpos = q0
        self.substeps = int(substeps)
        self.dt = self.substeps * float(model.opt.timestep)
        self.action_low = self.physics.action_low
        self.action_high = self.physics.action_high
        self.nthread = self.physics.nthread
        self.camera = camera
        self.render_size = (480, 640)
        self.points_key = points_key
        self._per_condition = per_condition
        P = 3 * self.num_points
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
        q0 = self.initial_qpos if self.initial_qpos.ndim == 1 else self.initial_qpos[conditions]
        v0 = self.initial_qvel
        if v0 is not None and v0.ndim == 2:
            v0 = v0[conditions]
        self.physics.reset(q0, conditions if self._per_condition else None, qvel=v0)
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
        """``(B, dO)``: the state (``x[observed]``) and, at ``t == 0`` only
        (or always, ``cue_always``), the condition's cue."""
        self._require_reset()
        o = np.zeros((self.batch_size, self.obs_dim))
        seen = self.obs_dim - self.cue_dim
        o[:, :seen] = self._x if self._observed is None else self._x[:, self._observed]
        if t == 0 or self.cue_always:
            o[:, seen:] = self.cues[self._conditions]
        return o

    def step(self, t: int, actions: np.ndarray) -> None:
        """Hold the torques ``actions`` (``(B, nu)``, clipped to the limits) for
        ``substeps`` physics steps; at ``t == 0`` apply zero torque instead
        (unless not ``freeze_first_step``)."""
        self._require_reset()
        u = np.asarray(actions, dtype=float)
        nu = self.model.nu
        if u.shape != (self.batch_size, nu):
            raise ValueError(f"actions must have shape ({self.batch_size}, {nu}); got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("actions must be finite")
        physics = self.physics
        if t == 0 and self.freeze_first_step:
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
        self._jac[:, :, self._q] = jq.reshape(B, 3 * self.num_points, self.num_joints)


@dataclass(frozen=True)
class PointsCostConfig:
    """Weights of the arm tasks' cost (peg_sort, cubby; the reference peg
    example's form), each task's config a subclass with its own defaults.

    Attributes:
        point_weights: ``wp`` on ``[p_bottom, p_top]`` (6,).
        l2, l1, alpha: the running ``logl2`` point penalty (constant ramp).
        final_l2, final_l1, final_alpha: the final-only ``logl2`` point penalty.
        final_multiplier: its weight at ``t = T-1``.
        action_weights: ``(7,)`` torque weights, ``1e-3 / PR2_GAINS``.
        hessian: ``"psd"`` or ``"exact"`` log-penalty Hessian (see costs.py).
    """

    point_weights: tuple[float, ...] = (2.0,) * 6
    l2: float = 10.0
    l1: float = 0.1
    alpha: float = 1e-5
    final_l2: float = 0.0
    final_l1: float = 1.0
    final_alpha: float = 1e-5
    final_multiplier: float = 10.0
    action_weights: tuple[float, ...] = tuple(float(w) for w in 1e-3 / PR2_GAINS)
    hessian: str = "psd"


def points_task_cost(config: PointsCostConfig, target: np.ndarray, points_key: str, jacobian_key: str) -> CostSum:
    """The arm tasks' cost (peg_sort, cubby): a running and a final-only
    ``logl2`` cost of two tracked points to ``target`` (2, 3), plus an
    action cost, weighted by ``config``."""
    c = config
    keys = dict(points_key=points_key, jacobian_key=jacobian_key)
    weights = np.asarray(c.point_weights, dtype=float)
    running = PointCost(
        target=target,
        weights=weights,
        penalty=Penalty(kind="logl2", l2=c.l2, l1=c.l1, alpha=c.alpha, hessian=c.hessian),
        ramp=Ramp("constant"),
        **keys,
    )
    final = PointCost(
        target=target,
        weights=weights,
        penalty=Penalty(kind="logl2", l2=c.final_l2, l1=c.final_l1, alpha=c.final_alpha, hessian=c.hessian),
        ramp=Ramp("final_only", final_multiplier=c.final_multiplier),
        **keys,
    )
    action = ActionCost(weights=np.asarray(c.action_weights, dtype=float))
    return CostSum(terms=(running, final, action))


def initial_teacher(x0: np.ndarray, action_dim: int, horizon: int, dt: float, init_var: float):
    """The arm tasks' initial teacher (the reference peg example's):
    ``init_lqr`` holding ``x0`` on a double-integrator guess with gains
    ``1 / PR2_GAINS`` (stiffness 1, velocity stiffness 0.5, final weight 50),
    exploration variance at most ``init_var``."""
    return init_lqr(x0, action_dim, horizon, dt, init_var=init_var, stiffness=1.0, stiffness_vel=0.5,
                    final_weight=50.0, init_gains=1.0 / PR2_GAINS)


# --------------------------------------------------------------------------- #
# Tasks that track two points on the arm (peg_sort, cubby)
# --------------------------------------------------------------------------- #
NUM_JOINTS = 7
SUBSTEPS = 5
"""Physics steps per control step."""
HORIZON = 100

# Layout of x: [q, qdot, p_bottom, p_top, v_bottom, v_top].
Q = slice(0, 7)
QDOT = slice(7, 14)
POINTS = slice(14, 20)
POINT_VELOCITIES = slice(20, 26)
BOTTOM = slice(14, 17)
TOP = slice(17, 20)
STATE_DIM = 26


class TwoPointArmTask(Task):
    """What the tasks tracking two points on the arm share: the state layout
    above, the joint-angle start, the torque bounds, the initial teachers.

    A subclass calls :meth:`_set_arm` in its constructor and sets ``_x0``
    (the start, every condition) and ``_costs`` (one per condition).
    """

    horizon = HORIZON
    state_dim = STATE_DIM
    action_dim = NUM_JOINTS

    def _set_arm(self, model: mujoco.MjModel, initial_qpos, default_qpos: np.ndarray, nthread: int | None,
                 initial_action_var: float) -> None:
        """``model``'s control step and torque bounds; the start ``initial_qpos``
        (None: ``default_qpos``) and the initial teachers' variance bound, checked."""
        self.initial_action_var = initial_action_var
        check_settings(self, positive=("initial_action_var",))
        self.initial_action_var = float(initial_action_var)
        self.model = model
        self.dt = SUBSTEPS * float(model.opt.timestep)
        q0 = default_qpos if initial_qpos is None else np.asarray(initial_qpos, dtype=float)
        if q0.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"initial_qpos must be 7 finite joint angles; got {initial_qpos!r}")
        self.initial_qpos = q0.copy()
        self.initial_qpos.flags.writeable = False
        self.nthread = nthread
        self.action_low = model.actuator_ctrlrange[:, 0].copy()
        self.action_high = model.actuator_ctrlrange[:, 1].copy()

    def initial_state(self, condition: int) -> np.ndarray:
        self._check_condition(condition)
        return self._x0.copy()

    def cost(self, condition: int) -> Cost:
        self._check_condition(condition)
        return self._costs[condition]

    def initial_controller(self, condition: int) -> LinearGaussianController:
        """The arm tasks' initial teacher (:func:`initial_teacher`), exploration
        variance at most :attr:`initial_action_var`."""
        return initial_teacher(self.initial_state(condition), self.action_dim, self.horizon, self.dt,
                               self.initial_action_var)


class ArmTaskEnv(TaskEnv):
    """Gymnasium view of an arm task (``B = 1``), rendering ``width x height``
    images (at most the model's offscreen buffer, 640 x 480)."""

    def __init__(self, task: TwoPointArmTask, render_mode: str | None, width: int, height: int):
        vis = task.model.vis.global_
        if not (0 < width <= vis.offwidth and 0 < height <= vis.offheight):
            raise ValueError(
                f"width x height must be within the model's offscreen buffer, "
                f"{vis.offwidth} x {vis.offheight}; got {width} x {height}"
            )
        super().__init__(task, render_mode=render_mode)
        self._system.render_size = (int(height), int(width))
