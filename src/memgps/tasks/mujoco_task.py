r"""A memory task on any MuJoCo model, declared in a TOML file.

A new MuJoCo task used to be 200-650 lines of Python (a batched system, a cost
with derivatives, initial teachers, a metric, an env). Most of that is the
same for any model, so here it is data: a TOML file names the model, the
conditions, the state, what the policy sees, the cost, the metric and the
teachers, and :class:`MujocoTask` builds the task on the shared batched
physics of :mod:`memgps.tasks.arm` (:class:`~memgps.tasks.arm.PointsArmSystem`:
one :class:`mujoco.batch.Batch` call per control step, named sites and their
Jacobians). ``memgps train --task-file my_task.toml --method memory`` trains
it; :class:`MujocoTaskEnv` (``memgps/MujocoTask-v0``, ``task_file=...``) is its
Gymnasium env. ``examples/reacher_cue.toml`` and ``examples/peg_sort.toml``
are worked examples; ``docs/tasks/mujoco_task.md`` is the reference.

The file (every key is checked; an unknown or missing key, a wrong type or
shape, a joint, body or site the model does not have are errors naming it)::

    name = "reacher_cue"           # for run folders and logs
    description = "..."            # optional

    [model]
    env = "Reacher-v5"             # the model of a registered Gymnasium MuJoCo env,
    # file = "robot.xml"           # or an MJCF file (relative to the task file),
    # scene = "memgps:peg_sort.xml"  # or a scene added to memgps's 7-DOF arm
    # mounts = { peg = "gripper_link" }  # (with scene) scene body -> arm body
    joints = ["joint0", "joint1"]  # the joints in the state (default: all);
                                   # one actuator each, in this order
    torque_limits = [1.0, 1.0]     # optional: |u| <= limit (else the actuators' ctrlrange)
    timestep = 0.01                # optional: the physics step
    body_pos = { target = [0.1, -0.1, 0.01] }   # optional edits, every condition
    site_pos = { }
    [[model.sites]]                # optional: sites to add (MjSpec)
    name = "tip"
    body = "fingertip"
    pos = [0.0, 0.0, 0.0]

    [time]
    horizon = 50                   # T control steps
    substeps = 2                   # physics steps per control step (actions held)
    first_action = "zero"          # "zero": no torque during step 0 (the cue
                                   # cannot be kept in the motion), or "apply"

    [state]
    sites = ["tip"]                # x = [q, qdot, site positions, site velocities]

    [observation]
    state = ["qpos", "qvel", "pos:tip", "vel:tip"]   # default: all of x
    cue = "first_step"             # or "always"

    [initial]                      # optional defaults of the conditions
    qpos = [0.0, 0.0, 0.1, -0.1]   # every joint of the model (nq)
    qvel = [0.0, 0.0, 0.0, 0.0]

    [[conditions]]                 # one table per condition
    name = "north"
    qpos = [...]                   # optional (else [initial])
    qvel = [...]                   # optional
    cue = [0.0, 0.2]               # what the policy sees (same length in all)
    body_pos = { target = [0.0, 0.2, 0.01] }     # optional per-condition edits
    site_pos = { }
    targets = { tip = { body = "target" } }       # per cost site: [x, y, z], or
                                   # { body = NAME } / { site = NAME } (its position
                                   # in this condition, at x_0) with optional offset

    [[cost.points]]                # any number; sites from [state], targets above
    sites = ["tip"]
    weights = [1.0, 1.0, 1.0]      # per coordinate (3 per site) or one number
    penalty = "logl2"              # "l2", "l1l2" or "logl2" (core Penalty)
    l2 = 1.0
    l1 = 0.1
    alpha = 1e-5
    hessian = "psd"                # or "exact"
    ramp = "constant"              # "constant", "linear", "quadratic", "final_only"
    final_multiplier = 1.0
    weight = 1.0

    [[cost.state]]                 # state targets (core StateCost), e.g. a joint
    entries = ["qpos:joint1"]      # names as in [observation] state
    target = [0.0]                 # per entry coordinate, or one number (default 0)
    weights = 1.0
    penalty = "l2"  ...            # and ramp, weight, as above

    [cost.action]
    weights = [1e-3, 1e-3]         # per actuator, or one number
    ramp = "constant"

    [metric]
    site = "tip"                   # distance of this site to its target at x_{T-1}
    threshold = 0.02               # success below it (metres)

    [teacher]                      # the initial linear-Gaussian teachers
    kind = "lqr"                   # init_lqr around x_0, or "pd" (init_pd)
    init_var = 1.0
    gains = [1.0, 1.0]             # lqr: guessed action-to-acceleration gains
    stiffness = 1.0                # lqr
    stiffness_vel = 0.5            # lqr
    final_weight = 50.0            # lqr
    # pos_gains = 10.0, vel_gains_mult = 0.01 (pd)

    [render]                       # optional
    camera = "overview"            # a camera of the model, or a free camera:
    # lookat = [0, 0, 0], distance = 1.0, azimuth = 90, elevation = -90
    width = 640
    height = 480

    [training]                     # optional RunConfig overrides for this task
    iterations = 15                # (below --config and the command line)
    memory = { dim = 2 }

Restrictions (those of :class:`~memgps.tasks.arm.ArmPhysics`): every joint is
a hinge or a slide; the state's joints are the actuated ones (``nu`` of them,
actuator ``i`` on joint ``i``). Other joints (a target on slides) still move.
"""

from __future__ import annotations

from memgps.tasks import arm  # first: it picks MUJOCO_GL before mujoco is imported

import difflib  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import ActionCost, Cost, CostSum, Penalty, PointCost, Ramp, StateCost  # noqa: E402
from memgps.core.initialization import init_lqr, init_pd  # noqa: E402
from memgps.core.lingauss import LinearGaussianController  # noqa: E402
from memgps.errors import ConfigError  # noqa: E402
from memgps.settings import read_toml  # noqa: E402
from memgps.tasks.base import Task  # noqa: E402
from memgps.tasks.env import TaskEnv  # noqa: E402

__all__ = ["ENV_ID", "MujocoTask", "MujocoTaskEnv", "TaskFileError", "load_task_file", "training_defaults"]

ENV_ID = "memgps/MujocoTask-v0"
POINTS_KEY = "points"
ASSET_PREFIX = "memgps:"
"""A path starting with this names a file of ``memgps/tasks/assets``."""


class TaskFileError(ConfigError):
    """A task file is malformed; the message names the file and the key."""


# --------------------------------------------------------------------------- #
# Strict reading of TOML tables
# --------------------------------------------------------------------------- #
class _Table:
    """A TOML table read key by key; :meth:`done` rejects the keys not read.

    Every error names the key's full path (``conditions[2].qpos``) and what
    was expected.
    """

    def __init__(self, data: Any, where: str, source: str):
        self.where = where
        self.source = source
        if not isinstance(data, Mapping):
            self.fail(where or "the file", f"must be a table; got {data!r}")
        self.data = dict(data)
        self.read: set[str] = set()

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key_path: str, message: str):
        raise TaskFileError(f"task file {self.source}: {key_path} {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default: Any = None, *, required: bool = False) -> Any:
        self.read.add(key)
        if key not in self.data:
            if required:
                typo = difflib.get_close_matches(key, [k for k in self.data if k not in self.read], n=1)
                if typo:
                    self.fail(self.path(typo[0]), f"is not a known key; did you mean {key!r}? ({self.path(key)} is missing)")
                self.fail(self.path(key), "is missing")
            return default
        return self.data[key]

    def table(self, key: str, *, required: bool = False) -> _Table:
        value = self.get(key, {}, required=required)
        return _Table(value, self.path(key), self.source)

    def tables(self, key: str, *, required: bool = False) -> list[_Table]:
        value = self.get(key, [], required=required)
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            self.fail(self.path(key), f"must be an array of tables ([[{self.path(key)}]]); got {value!r}")
        if required and not value:
            self.fail(self.path(key), "must have at least one entry")
        return [_Table(v, f"{self.path(key)}[{i}]", self.source) for i, v in enumerate(value)]

    def string(self, key: str, default: str | None = None, *, required: bool = False, choices: Sequence[str] = ()) -> str | None:
        value = self.get(key, default, required=required)
        if value is None:
            return None
        if not isinstance(value, str):
            self.fail(self.path(key), f"must be a string; got {value!r}")
        if choices and value not in choices:
            self.fail(self.path(key), f"must be one of {', '.join(map(repr, choices))}; got {value!r}")
        return value

    def strings(self, key: str, default: Sequence[str] | None = None, *, required: bool = False) -> list[str] | None:
        value = self.get(key, default, required=required)
        if value is None:
            return None
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            self.fail(self.path(key), f"must be a list of strings; got {value!r}")
        return list(value)

    def number(self, key: str, default: float | None = None, *, required: bool = False, minimum: float | None = None,
               strict: bool = False) -> float | None:
        value = self.get(key, default, required=required)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(self.path(key), f"must be a finite number; got {value!r}")
        if minimum is not None and (value < minimum or (strict and value == minimum)):
            self.fail(self.path(key), f"must be {'>' if strict else '>='} {minimum}; got {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None = None, *, required: bool = False, minimum: int | None = None) -> int | None:
        value = self.get(key, default, required=required)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(self.path(key), f"must be an integer; got {value!r}")
        if minimum is not None and value < minimum:
            self.fail(self.path(key), f"must be >= {minimum}; got {value!r}")
        return int(value)

    def vector(self, key: str, length: int | None = None, default: Any = None, *, required: bool = False,
               scalar_ok: bool = False) -> np.ndarray | None:
        """A list of finite numbers (of ``length``, if given; a single number
        is broadcast if ``scalar_ok``)."""
        value = self.get(key, default, required=required)
        if value is None:
            return None
        return self.as_vector(value, self.path(key), length, scalar_ok)

    def as_vector(self, value: Any, key_path: str, length: int | None = None, scalar_ok: bool = False) -> np.ndarray:
        shape = f"{length} numbers" if length is not None else "a list of numbers"
        if scalar_ok and isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                self.fail(key_path, f"must be finite; got {value!r}")
            return np.full(length, float(value)) if length is not None else np.array([float(value)])
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        )
        if not ok or not all(math.isfinite(v) for v in value):
            self.fail(key_path, f"must be {shape}{' or one number' if scalar_ok else ''}; got {value!r}")
        if length is not None and len(value) != length:
            self.fail(key_path, f"must have {length} entries; got {len(value)}")
        return np.array(value, dtype=float)

    def done(self) -> None:
        unknown = [k for k in self.data if k not in self.read]
        if unknown:
            key = unknown[0]
            close = difflib.get_close_matches(key, sorted(self.read), n=1)
            hint = f"did you mean {close[0]!r}?" if close else f"valid keys here: {', '.join(sorted(self.read))}"
            self.fail(self.path(key), f"is not a known key; {hint}")


def _check_name(table: _Table, key_path: str, name: str, names: Sequence[str], what: str) -> None:
    if name not in names:
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        plural = f"{what[:-1]}ies" if what.endswith("y") else f"{what}s"
        table.fail(key_path, f"names {what} {name!r}, which the model does not have{hint}; its {plural}: {list(names)}")


def _names(model: mujoco.MjModel, kind: str) -> list[str]:
    count = {"joint": model.njnt, "body": model.nbody, "site": model.nsite, "camera": model.ncam}[kind]
    return [getattr(model, kind)(i).name for i in range(count)]


# --------------------------------------------------------------------------- #
# The model
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class _ModelSource:
    """How to compile the model (before the edits)."""

    kind: str  # "env", "file" or "scene"
    path: str  # the MJCF file (for "scene": the scene file)
    mounts: Mapping[str, str]
    added_sites: tuple[tuple[str, str, tuple[float, float, float]], ...]
    timestep: float | None
    torque_limits: np.ndarray | None

    def compile(self) -> mujoco.MjModel:
        if self.kind == "scene":
            xml = arm.build_mjcf(self.path, mounts=self.mounts)
            if not self.added_sites:
                model = mujoco.MjModel.from_xml_string(xml)
            else:
                spec = mujoco.MjSpec.from_string(xml)
                model = self._add_sites(spec).compile()
        elif not self.added_sites:
            model = mujoco.MjModel.from_xml_path(self.path)
        else:
            model = self._add_sites(mujoco.MjSpec.from_file(self.path)).compile()
        if self.timestep is not None:
            model.opt.timestep = self.timestep
        if self.torque_limits is not None:
            model.actuator_ctrlrange[:, 0] = -self.torque_limits
            model.actuator_ctrlrange[:, 1] = self.torque_limits
            model.actuator_ctrllimited[:] = 1
        return model

    def _add_sites(self, spec: mujoco.MjSpec) -> mujoco.MjSpec:
        for name, body, pos in self.added_sites:
            spec.body(body).add_site(name=name, pos=list(pos))
        return spec


def _resolve_path(text: str, base: Path) -> str:
    if text.startswith(ASSET_PREFIX):
        return arm.asset_path(text[len(ASSET_PREFIX):])
    path = Path(os.path.expanduser(text))
    return str(path if path.is_absolute() else (base / path))


def _env_model_path(table: _Table, env_id: str) -> str:
    """The MJCF file of a registered Gymnasium MuJoCo env (its ``fullpath``)."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        table.fail(table.path("env"), f"is {env_id!r}, not a registered Gymnasium env{hint}")
    env = gym.make(env_id)
    try:
        path = getattr(env.unwrapped, "fullpath", None)
    finally:
        env.close()
    if path is None or not Path(path).is_file():
        table.fail(table.path("env"), f"is {env_id!r}, which is not a MuJoCo env with a model file (no 'fullpath')")
    return str(path)


def _edits(table: _Table, key: str, model: mujoco.MjModel, kind: str) -> dict[str, np.ndarray]:
    """``{name: (3,)}`` position edits of bodies or sites."""
    raw = table.get(key, {})
    if not isinstance(raw, Mapping):
        table.fail(table.path(key), f"must be a table {{ name = [x, y, z] }}; got {raw!r}")
    names = _names(model, kind)
    out = {}
    for name, value in raw.items():
        _check_name(table, f"{table.path(key)}.{name}", name, names, kind)
        out[name] = table.as_vector(value, f"{table.path(key)}.{name}", 3)
    return out


def _apply_edits(model: mujoco.MjModel, body_pos: Mapping[str, np.ndarray], site_pos: Mapping[str, np.ndarray]) -> None:
    for name, pos in body_pos.items():
        model.body(name).pos[:] = pos
    for name, pos in site_pos.items():
        model.site(name).pos[:] = pos


# --------------------------------------------------------------------------- #
# Costs and penalties from tables
# --------------------------------------------------------------------------- #
_PENALTY_KEYS = ("penalty", "l2", "l1", "alpha", "hessian")
_RAMPS = ("constant", "linear", "quadratic", "final_only")


def _penalty(t: _Table, default_kind: str) -> Penalty:
    kind = t.string("penalty", default_kind, choices=("l2", "l1l2", "logl2"))
    try:
        return Penalty(
            kind=kind,
            l2=t.number("l2", 1.0, minimum=0.0),
            l1=t.number("l1", 0.0 if kind == "l2" else 1.0, minimum=0.0),
            alpha=t.number("alpha", 1e-5, minimum=0.0),
            hessian=t.string("hessian", "psd", choices=("psd", "exact")),
        )
    except ValueError as exc:
        t.fail(t.where, f"has a bad penalty: {exc}")


def _ramp(t: _Table) -> Ramp:
    kind = t.string("ramp", "constant", choices=_RAMPS)
    return Ramp(kind=kind, final_multiplier=t.number("final_multiplier", 1.0, minimum=0.0))


# --------------------------------------------------------------------------- #
# The task
# --------------------------------------------------------------------------- #
class MujocoTask(Task):
    """A memory task declared in a TOML file (see the module docstring).

    Args:
        file: the task file.
        nthread: threads per batch (None: :func:`~memgps.tasks.arm.default_nthread`).

    Raises:
        TaskFileError: the file is malformed; the message names the key.
    """

    def __init__(self, file: str | os.PathLike, nthread: int | None = None):
        path = Path(file).expanduser().resolve()
        self.file = str(path)
        source = repr(str(file))
        try:
            data = read_toml(path, "task file")
        except ConfigError as exc:
            raise TaskFileError(str(exc)) from None
        self.nthread = nthread
        self._parse(_Table(data, "", source), path.parent)

    # -------------------------------------------------------------- parsing
    def _parse(self, top: _Table, base: Path) -> None:
        self.name = top.string("name", Path(self.file).stem)
        self.description = top.string("description", f"MuJoCo task from {self.file}")
        self._training = top.get("training", {})
        if not isinstance(self._training, Mapping):
            top.fail("training", f"must be a table of run settings; got {self._training!r}")

        # ---- model
        mt = top.table("model", required=True)
        sources = [k for k in ("env", "file", "scene") if mt.has(k)]
        if len(sources) != 1:
            mt.fail("model", f"must give exactly one of env, file or scene; got {sources or 'none'}")
        kind = sources[0]
        text = mt.string(kind, required=True)
        if kind == "env":
            model_path = _env_model_path(mt, text)
        else:
            model_path = _resolve_path(text, base)
            if not Path(model_path).is_file():
                mt.fail(mt.path(kind), f"is {text!r}; no such file ({model_path})")
        mounts = mt.get("mounts", {})
        if not isinstance(mounts, Mapping) or not all(isinstance(v, str) for v in mounts.values()):
            mt.fail(mt.path("mounts"), f"must be a table {{ scene_body = \"arm_body\" }}; got {mounts!r}")
        if mounts and kind != "scene":
            mt.fail(mt.path("mounts"), "applies to model.scene only (a scene added to memgps's arm)")
        added = []
        for st in mt.tables("sites"):
            added.append((st.string("name", required=True), st.string("body", required=True),
                          tuple(st.vector("pos", 3, default=[0.0, 0.0, 0.0]))))
            st.done()
        timestep = mt.number("timestep", None, minimum=0.0, strict=True)
        limits_raw = mt.get("torque_limits")
        self._source = _ModelSource(kind, model_path, dict(mounts), tuple(added), timestep, None)
        try:
            probe = self._bare_model()
        except (ValueError, KeyError) as exc:
            mt.fail("model", f"does not compile: {exc}")
        body_names = _names(probe, "body")
        for i, (name, body, _) in enumerate(added):
            _check_name(mt, f"model.sites[{i}].body", body, body_names, "body")
        try:
            probe = self._source.compile()
        except Exception as exc:  # noqa: BLE001  (MuJoCo's compile errors are ValueErrors or others)
            mt.fail("model", f"does not compile: {exc}")
        joint_names = _names(probe, "joint")
        joints = mt.strings("joints", joint_names)
        for j, name in enumerate(joints):
            _check_name(mt, f"model.joints[{j}]", name, joint_names, "joint")
        if probe.nu != len(joints):
            mt.fail("model.joints", f"must list one joint per actuator ({probe.nu}); got {len(joints)}: {joints}")
        for i, name in enumerate(joints):
            trn = int(probe.actuator_trnid[i, 0])
            if probe.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT or probe.joint(trn).name != name:
                mt.fail("model.joints", f"must list the actuated joints in actuator order; actuator {i} drives "
                        f"{probe.joint(trn).name!r}, not {name!r}")
        if limits_raw is not None:
            limits = mt.as_vector(limits_raw, "model.torque_limits", probe.nu, scalar_ok=True)
            if np.any(limits <= 0):
                mt.fail("model.torque_limits", f"must be > 0; got {limits.tolist()}")
            self._source = _ModelSource(kind, model_path, dict(mounts), tuple(added), timestep, limits)
            probe = self._source.compile()
        self.body_pos = _edits(mt, "body_pos", probe, "body")
        self.site_pos = _edits(mt, "site_pos", probe, "site")
        mt.done()
        self.joints = tuple(joints)
        nq = probe.nq

        # ---- time
        tt = top.table("time", required=True)
        self.horizon = tt.integer("horizon", required=True, minimum=2)
        self.substeps = tt.integer("substeps", 1, minimum=1)
        self.freeze_first_step = tt.string("first_action", "zero", choices=("zero", "apply")) == "zero"
        tt.done()

        # ---- state
        stt = top.table("state", required=True)
        self.sites = tuple(stt.strings("sites", required=True))
        if not self.sites:
            stt.fail("state.sites", "must name at least one site")
        site_names = _names(probe, "site")
        for s, name in enumerate(self.sites):
            _check_name(stt, f"state.sites[{s}]", name, site_names, "site")
        stt.done()
        n, S = len(self.joints), len(self.sites)
        self.num_joints = n
        self.state_dim = 2 * n + 6 * S
        self.state_layout = self._layout()

        # ---- observation
        ot = top.table("observation")
        groups = ot.strings("state")
        self.observed = None if groups is None else self._observed_indices(ot, groups)
        self.cue_always = ot.string("cue", "first_step", choices=("first_step", "always")) == "always"
        ot.done()

        # ---- conditions
        it = top.table("initial")
        q_default = it.vector("qpos", nq, default=None)
        v_default = it.vector("qvel", nq, default=None)
        it.done()
        conditions = top.tables("conditions", required=True)
        self.num_conditions = len(conditions)
        names, qpos, qvel, cues, edits, raw_targets = [], [], [], [], [], []
        for m, ct in enumerate(conditions):
            names.append(ct.string("name", f"condition {m}"))
            q = ct.vector("qpos", nq, default=None)
            if q is None:
                q = q_default if q_default is not None else probe.qpos0.copy()
            v = ct.vector("qvel", nq, default=None)
            v = v if v is not None else (v_default if v_default is not None else np.zeros(nq))
            qpos.append(q)
            qvel.append(v)
            cues.append(ct.vector("cue", required=True))
            edits.append((_edits(ct, "body_pos", probe, "body"), _edits(ct, "site_pos", probe, "site")))
            tg = ct.get("targets", {})
            if not isinstance(tg, Mapping):
                ct.fail(ct.path("targets"), f"must be a table {{ site = [x, y, z] or {{ body = NAME }} }}; got {tg!r}")
            for site in tg:
                if site not in self.sites:
                    ct.fail(f"{ct.path('targets')}.{site}", f"names no site of state.sites {list(self.sites)}")
            raw_targets.append((ct, dict(tg)))
            ct.done()
        if len({len(c) for c in cues}) != 1 or len(cues[0]) < 1:
            top.fail("conditions[*].cue", f"must have the same length (>= 1) in every condition; got lengths {[len(c) for c in cues]}")
        for m, c in enumerate(cues):
            if not np.any(c):
                top.fail(f"conditions[{m}].cue", "must not be all zeros (zeros are what the policy sees after step 0)")
        self._condition_names = names
        self.cues = np.array(cues)
        self.cue_dim = self.cues.shape[1]
        self.obs_dim = (self.state_dim if self.observed is None else len(self.observed)) + self.cue_dim
        self.initial_qpos = np.array(qpos)
        self.initial_qvel = np.array(qvel)
        self._per_condition_edits = any(e[0] or e[1] for e in edits)
        self.models = [self._condition_model(e) for e in edits] if self._per_condition_edits else [self._condition_model(({}, {}))]
        self.model = self.models[0]
        # ---- render
        rt = top.table("render")
        camera = rt.string("camera")
        free = {k: rt.get(k) for k in ("lookat", "distance", "azimuth", "elevation") if rt.has(k)}
        if camera is not None and free:
            rt.fail("render", "gives a camera name and a free camera (lookat/distance/azimuth/elevation); give one")
        if camera is not None:
            _check_name(rt, "render.camera", camera, _names(self.model, "camera"), "camera")
            self.camera: str | mujoco.MjvCamera = camera
        else:
            cam = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(self.model, cam)
            if "lookat" in free:
                cam.lookat[:] = rt.vector("lookat", 3)
            for k in ("distance", "azimuth", "elevation"):
                if k in free:
                    setattr(cam, k, rt.number(k))
            self.camera = cam
        vis = self.model.vis.global_
        self.render_size = (rt.integer("height", min(480, vis.offheight), minimum=1),
                            rt.integer("width", min(640, vis.offwidth), minimum=1))
        if self.render_size[0] > vis.offheight or self.render_size[1] > vis.offwidth:
            rt.fail("render", f"width x height must be within the model's offscreen buffer {vis.offwidth} x {vis.offheight}")
        rt.done()
        self.dt = self.substeps * float(self.model.opt.timestep)
        self.action_low = self.model.actuator_ctrlrange[:, 0].copy()
        self.action_high = self.model.actuator_ctrlrange[:, 1].copy()
        self.action_dim = int(self.model.nu)
        self._x0 = self._initial_states()
        self.targets = np.array([self._targets(m, *raw_targets[m]) for m in range(self.num_conditions)])  # (M, 3S)

        # ---- cost
        cost_t = top.table("cost", required=True)
        point_tables = cost_t.tables("points")
        state_tables = cost_t.tables("state")
        action_t = cost_t.table("action")
        cost_t.done()
        self._point_specs = [self._point_spec(pt) for pt in point_tables]
        self._state_specs = [self._state_spec(st) for st in state_tables]
        self._action_cost = ActionCost(
            weights=action_t.vector("weights", self.action_dim, default=0.0, scalar_ok=True), ramp=_ramp(action_t)
        ) if action_t.data else None
        action_t.done()
        if not self._point_specs and not self._state_specs:
            cost_t.fail("cost", "needs at least one [[cost.points]] or [[cost.state]] term")
        for i, (sites, *_rest) in enumerate(self._point_specs):
            for m, (ct, tg) in enumerate(raw_targets):
                missing = [s for s in sites if s not in tg]
                if missing:
                    ct.fail(ct.path("targets"), f"has no target for site {missing[0]!r}, which cost.points[{i}] uses")

        # ---- metric
        met = top.table("metric", required=True)
        self.metric_site = met.string("site", required=True)
        if self.metric_site not in self.sites:
            met.fail("metric.site", f"is {self.metric_site!r}, not one of state.sites {list(self.sites)}")
        for m, (ct, tg) in enumerate(raw_targets):
            if self.metric_site not in tg:
                ct.fail(ct.path("targets"), f"has no target for site {self.metric_site!r}, which [metric] uses")
        self._threshold = met.number("threshold", required=True, minimum=0.0, strict=True)
        met.done()

        # ---- teacher
        te = top.table("teacher")
        self.teacher_kind = te.string("kind", "lqr", choices=("lqr", "pd"))
        self.initial_action_var = te.number("init_var", 1.0, minimum=0.0, strict=True)
        if self.teacher_kind == "lqr":
            self._teacher = dict(
                stiffness=te.number("stiffness", 1.0, minimum=0.0),
                stiffness_vel=te.number("stiffness_vel", 0.5, minimum=0.0),
                final_weight=te.number("final_weight", 1.0, minimum=0.0),
                init_gains=te.vector("gains", self.action_dim, default=1.0, scalar_ok=True),
            )
        else:
            self._teacher = dict(
                pos_gains=te.number("pos_gains", 10.0, minimum=0.0),
                vel_gains_mult=te.number("vel_gains_mult", 0.01, minimum=0.0),
            )
        te.done()

        top.done()
        self._costs = [self._make_cost(m) for m in range(self.num_conditions)]

    def _bare_model(self) -> mujoco.MjModel:
        """The model without added sites (to check the sites' bodies)."""
        s = self._source
        return _ModelSource(s.kind, s.path, s.mounts, (), None, None).compile()

    def _condition_model(self, edits) -> mujoco.MjModel:
        model = self._source.compile()
        _apply_edits(model, self.body_pos, self.site_pos)
        _apply_edits(model, *edits)
        return model

    def _layout(self) -> dict[str, np.ndarray]:
        """Named entries of ``x``: ``qpos``, ``qvel``, ``qpos:J``, ``qvel:J``,
        ``pos:S``, ``vel:S``, ``sites``, ``site_velocities``."""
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

    def _observed_indices(self, t: _Table, groups: Sequence[str]) -> np.ndarray:
        idx = []
        for g, name in enumerate(groups):
            if name not in self.state_layout:
                _check_name(t, f"observation.state[{g}]", name, list(self.state_layout), "state entry")
            idx.extend(self.state_layout[name].tolist())
        if len(set(idx)) != len(idx):
            t.fail("observation.state", f"lists an entry twice: {list(groups)}")
        return np.array(idx, dtype=int)

    def _initial_states(self) -> np.ndarray:
        system = self.make_system(self.num_conditions)
        system.reset(np.arange(self.num_conditions))
        x0 = system.state()
        system.close()
        return x0

    def _targets(self, m: int, ct: _Table, raw: Mapping[str, Any]) -> np.ndarray:
        """``(3 S,)``: the condition's target of every state site (zeros where none)."""
        out = np.zeros(3 * len(self.sites))
        model = self.models[m if self._per_condition_edits else 0]
        data = None
        for site, value in raw.items():
            key_path = f"{ct.path('targets')}.{site}"
            s = self.sites.index(site)
            if isinstance(value, Mapping):
                spec = _Table(value, key_path, ct.source)
                body, ref_site = spec.string("body"), spec.string("site")
                offset = spec.vector("offset", 3, default=[0.0, 0.0, 0.0])
                spec.done()
                if (body is None) == (ref_site is None):
                    ct.fail(key_path, "must give exactly one of body = NAME or site = NAME (or be [x, y, z])")
                if data is None:
                    data = mujoco.MjData(model)
                    data.qpos[:] = self.initial_qpos[m]
                    mujoco.mj_kinematics(model, data)
                if body is not None:
                    _check_name(ct, f"{key_path}.body", body, _names(model, "body"), "body")
                    point = data.body(body).xpos
                else:
                    _check_name(ct, f"{key_path}.site", ref_site, _names(model, "site"), "site")
                    point = data.site(ref_site).xpos
                out[3 * s: 3 * s + 3] = point + offset
            else:
                out[3 * s: 3 * s + 3] = ct.as_vector(value, key_path, 3)
        return out

    def _point_spec(self, pt: _Table):
        sites = pt.strings("sites", required=True)
        for s, name in enumerate(sites):
            if name not in self.sites:
                pt.fail(pt.path(f"sites[{s}]"), f"is {name!r}, not one of state.sites {list(self.sites)}")
        w = pt.vector("weights", 3 * len(sites), default=1.0, scalar_ok=True)
        weights = np.zeros(3 * len(self.sites))
        for k, name in enumerate(sites):
            s = self.sites.index(name)
            weights[3 * s: 3 * s + 3] = w[3 * k: 3 * k + 3]
        spec = (tuple(sites), weights, _penalty(pt, "logl2"), _ramp(pt), pt.number("weight", 1.0, minimum=0.0))
        pt.done()
        return spec

    def _state_spec(self, st: _Table):
        """A StateCost on named entries of ``x`` (``qpos:joint1``, ``qvel``, ...)."""
        entries = st.strings("entries", required=True)
        if not entries:
            st.fail(st.path("entries"), "must name at least one entry of the state")
        idx: list[int] = []
        for e, name in enumerate(entries):
            if name not in self.state_layout:
                _check_name(st, st.path(f"entries[{e}]"), name, list(self.state_layout), "state entry")
            idx.extend(self.state_layout[name].tolist())
        cost = StateCost(
            indices=idx,
            target=st.vector("target", len(idx), default=0.0, scalar_ok=True),
            weights=st.vector("weights", len(idx), default=1.0, scalar_ok=True),
            penalty=_penalty(st, "l2"),
            ramp=_ramp(st),
        )
        spec = (cost, st.number("weight", 1.0, minimum=0.0))
        st.done()
        return spec

    def _make_cost(self, m: int) -> Cost:
        terms: list[Cost] = []
        weights: list[float] = []
        for _sites, w, penalty, ramp, weight in self._point_specs:
            terms.append(PointCost(target=self.targets[m], weights=w, penalty=penalty, ramp=ramp,
                                   points_key=POINTS_KEY, jacobian_key=f"{POINTS_KEY}_jacobian"))
            weights.append(weight)
        for cost, weight in self._state_specs:
            terms.append(cost)
            weights.append(weight)
        if self._action_cost is not None:
            terms.append(self._action_cost)
            weights.append(1.0)
        return CostSum(terms=tuple(terms), weights=None if all(w == 1.0 for w in weights) else tuple(weights))

    # ------------------------------------------------------------ Task API
    def make_system(self, batch_size: int) -> arm.PointsArmSystem:
        system = arm.PointsArmSystem(
            self.models if self._per_condition_edits else self.model,
            batch_size,
            sites=self.sites,
            initial_qpos=self.initial_qpos,
            cues=self.cues,
            points_key=POINTS_KEY,
            camera=self.camera,
            substeps=self.substeps,
            nthread=self.nthread,
            joints=self.joints,
            initial_qvel=self.initial_qvel if np.any(self.initial_qvel) else None,
            observed=None if self.observed is None else self.observed.tolist(),
            cue_always=self.cue_always,
            freeze_first_step=self.freeze_first_step,
        )
        system.render_size = self.render_size
        return system

    def initial_state(self, condition: int) -> np.ndarray:
        self._check_condition(condition)
        return self._x0[condition].copy()

    def cost(self, condition: int) -> Cost:
        self._check_condition(condition)
        return self._costs[condition]

    def distance(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B,)``: the metric site at ``x_{T-1}`` to its target."""
        idx = self.state_layout[f"pos:{self.metric_site}"]
        s = self.sites.index(self.metric_site)
        goal = self.targets[np.asarray(conditions, dtype=int)][:, 3 * s: 3 * s + 3]
        return np.linalg.norm(np.asarray(states)[:, -1, idx] - goal, axis=-1)

    @property
    def success_threshold(self) -> float:
        return self._threshold

    def initial_controller(self, condition: int) -> LinearGaussianController:
        """``init_lqr`` (or ``init_pd``) holding ``x_0`` ([teacher] of the file)."""
        x0 = self.initial_state(condition)
        if self.teacher_kind == "lqr":
            return init_lqr(x0, self.action_dim, self.horizon, self.dt, init_var=self.initial_action_var, **self._teacher)
        return init_pd(x0, self.action_dim, self.horizon, init_var=self.initial_action_var, **self._teacher)

    def condition_names(self) -> list[str]:
        return list(self._condition_names)

    def trace_points(self, states: np.ndarray) -> np.ndarray:
        """``(B, T, 3)``: the metric site's trajectories."""
        return np.asarray(states)[..., self.state_layout[f"pos:{self.metric_site}"]]

    def landmarks(self) -> dict[str, np.ndarray]:
        """The metric site's target in each condition, and its start."""
        s = self.sites.index(self.metric_site)
        out = {name: self.targets[m: m + 1, 3 * s: 3 * s + 3].copy() for m, name in enumerate(self._condition_names)}
        out["start"] = self._x0[:1, self.state_layout[f"pos:{self.metric_site}"]].copy()
        return out

    def training_defaults(self) -> dict[str, Any]:
        """The file's ``[training]`` table (RunConfig overrides)."""
        return dict(self._training)


def load_task_file(file: str | os.PathLike) -> MujocoTask:
    """The task of a task file (errors name the file and the key)."""
    return MujocoTask(file)


def training_defaults(task_options: Mapping[str, Any]) -> dict[str, Any]:
    """RunConfig overrides of a task file (its ``[training]`` table)."""
    file = task_options.get("file")
    return {} if file is None else dict(MujocoTask(file).training_defaults())


# --------------------------------------------------------------------------- #
# Gymnasium
# --------------------------------------------------------------------------- #
class MujocoTaskEnv(TaskEnv):
    """Gymnasium view of a task file (``B = 1``); see :mod:`memgps.tasks.env`.

    Args:
        task_file: the TOML file.
        render_mode: None or ``"rgb_array"`` (the file's [render] camera and size).
    """

    def __init__(self, task_file: str | os.PathLike, render_mode: str | None = None):
        super().__init__(MujocoTask(task_file), render_mode=render_mode)
