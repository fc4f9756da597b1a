r"""A MuJoCo memory task is a spec: one frozen description, one runtime.

:class:`MujocoTaskSpec` says everything a MuJoCo task is -- the model (and,
per condition, its variant), the joints and sites of the state, the horizon
and control step, what the policy observes and when it sees the cue, the
initial states, the targets, the cost terms, the metric, the initial
teachers, the camera and the task's training defaults. Its fields mirror the
sections of a task file (``docs/tasks/mujoco_task.md``), which
:func:`memgps.tasks.task_file.load_task_file` reads into a spec with
:func:`memgps.settings.read_dataclass`; the Python tasks (``peg_sort``,
``cubby``) are short builders that return one.

:class:`MujocoTask` is the one runtime: from a spec it compiles the models,
checks every name against them (errors name the spec's field, which is the
task file's key: ``conditions[2].targets.tip.body names body 'tagret', which
the model does not have; did you mean 'target'?``), and provides the batched
system (:class:`~memgps.tasks.mujoco_physics.MujocoSystem`), the costs with
their derivatives, the teachers, the metric and, through
:class:`~memgps.tasks.env.TaskEnv`, the Gymnasium env.

State ``x = [q (n), qdot (n), p (3 S), v (3 S)]`` (named entries: ``qpos``,
``qvel``, ``qpos:J``, ``qvel:J``, ``pos:S``, ``vel:S``, ``sites``,
``site_velocities``); observation ``[x[observation.state], sensors, cue]``; the
metric is the largest distance of the metric sites to their targets at
``x_{T-1}``.
"""

from __future__ import annotations

from memgps.tasks import mujoco_physics  # first: it picks MUJOCO_GL before mujoco is imported

from collections.abc import Mapping  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Literal  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from memgps.core.costs import ActionCost, Cost, CostSum, Penalty, PointCost, Ramp, StateCost  # noqa: E402
from memgps.core.initialization import init_lqr, init_pd  # noqa: E402
from memgps.core.lingauss import LinearGaussianController  # noqa: E402
from memgps.errors import ConfigError  # noqa: E402
from memgps.settings import Table, check_integer, check_non_negative, check_positive, close_match_hint, require  # noqa: E402
from memgps.tasks.base import Task  # noqa: E402
from memgps.tasks.mujoco_physics import MujocoSystem, StateLayout, model_names, observation_dim  # noqa: E402

POINTS_KEY = "points"
ASSET_PREFIX = "memgps:"
"""A model path starting with this names a file of ``memgps/tasks/assets``."""

Vector = tuple[float, ...]
RampKind = Literal["constant", "linear", "quadratic", "final_only"]


# --------------------------------------------------------------------------- #
# The spec (the sections of a task file)
# --------------------------------------------------------------------------- #
@dataclass(frozen=True, kw_only=True)
class AddedSite:
    """A site added to the model before it compiles (``[[model.sites]]``).

    Attributes:
        name: the new site's name.
        body: the body it is attached to.
        pos: its position in that body's frame.
    """

    name: str
    body: str
    pos: Vector = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class ModelSpec:
    """The MuJoCo model (``[model]``): one source, then edits.

    Attributes:
        env: the model of a registered Gymnasium MuJoCo env (``"Reacher-v5"``).
        file: an MJCF file (a task file's relative path is resolved from its
            folder; ``memgps:NAME`` is a file of ``memgps/tasks/assets``).
        scene: a scene added to memgps's 7-DOF arm (:func:`memgps.tasks.arm.build_mjcf`).
        mounts: with ``scene``: ``{scene body: arm body}`` to weld.
        xml: MJCF text (what Python builders give).
        joints: the joints in the state, one actuator each, in actuator order
            (None: every joint).
        torque_limits: ``|u| <= limit`` per actuator, or one number (None: the
            actuators' ``ctrlrange``).
        timestep: the physics step (None: the model's).
        body_pos, site_pos: positions given to named bodies and sites.
        sites: sites to add before compiling.
    """

    env: str | None = None
    file: str | None = None
    scene: str | None = None
    mounts: Mapping[str, str] = field(default_factory=dict)
    xml: str | None = None
    joints: tuple[str, ...] | None = None
    torque_limits: float | Vector | None = None
    timestep: float | None = None
    body_pos: Mapping[str, Vector] = field(default_factory=dict)
    site_pos: Mapping[str, Vector] = field(default_factory=dict)
    sites: tuple[AddedSite, ...] = ()

    def __post_init__(self) -> None:
        sources = [k for k in ("env", "file", "scene", "xml") if getattr(self, k) is not None]
        if len(sources) != 1:
            raise ConfigError(f"must give exactly one of env, file or scene; got {sources or 'none'}")
        require(self, "mounts", not self.mounts or self.scene is not None,
                "empty unless model.scene is given (it welds scene bodies to memgps's arm)")
        if self.timestep is not None:
            check_positive(self, "timestep")


@dataclass(frozen=True, kw_only=True)
class TimeSpec:
    """``[time]``.

    Attributes:
        horizon: ``T`` control steps.
        substeps: physics steps per control step (actions held).
        first_action: ``"zero"``: no torque during step 0 (the cue cannot be
            kept in the motion), or ``"apply"``.
    """

    horizon: int
    substeps: int = 1
    first_action: Literal["zero", "apply"] = "zero"

    def __post_init__(self) -> None:
        check_integer(self, "horizon", minimum=2)
        check_integer(self, "substeps", minimum=1)


@dataclass(frozen=True, kw_only=True)
class StateSpec:
    """``[state]``: ``x = [q, qdot, site positions, site velocities]``.

    Attributes:
        sites: the sites whose positions (and velocities) are in the state.
    """

    sites: tuple[str, ...]

    def __post_init__(self) -> None:
        require(self, "sites", len(self.sites) > 0, "a list naming at least one site")


@dataclass(frozen=True, kw_only=True)
class ObservationSpec:
    """``[observation]``.

    Attributes:
        state: the entries of ``x`` the policy sees, in order (None: all of it).
        cue: ``"first_step"`` (the cue at ``t = 0`` only) or ``"always"``.
        sensors: names of the model's sensors (e.g. ``touch``) the policy also
            sees, after the state and before the cue, each reading ``s`` as
            ``tanh(s / sensor_scale)`` (at ``t = 0``: a position sensor's
            reading at the start, a touch sensor's zero). They are not part of
            ``x``: the teachers and the dynamics fits see the motion a contact
            causes, the policy sees the contact too.
        sensor_scale: the reading (in the sensor's unit, N for touch) that
            maps to ``tanh(1)``.
    """

    state: tuple[str, ...] | None = None
    cue: Literal["first_step", "always"] = "first_step"
    sensors: tuple[str, ...] = ()
    sensor_scale: float = 1.0

    def __post_init__(self) -> None:
        check_positive(self, "sensor_scale")


@dataclass(frozen=True, kw_only=True)
class InitialSpec:
    """``[initial]``: the conditions' defaults.

    Attributes:
        qpos, qvel: every joint of the model (``nq``; None: the model's
            ``qpos0``, at rest).
    """

    qpos: Vector | None = None
    qvel: Vector | None = None


@dataclass(frozen=True, kw_only=True)
class TargetSpec:
    """A site's target given by the position of a body or a site of the model
    in this condition, at ``x_0``, plus ``offset``.

    Attributes:
        body, site: give exactly one.
        offset: added to it.
    """

    body: str | None = None
    site: str | None = None
    offset: Vector = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if (self.body is None) == (self.site is None):
            raise ConfigError("must give exactly one of body = NAME or site = NAME (or be [x, y, z])")


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    """``[[conditions.waypoints]]``: targets that hold before step ``until``.

    The cost's point terms pull each named site to its waypoint target at
    every step ``t < until`` (of this waypoint, and at or after the previous
    waypoint's ``until``), and to its condition's target after the last
    waypoint; sites not named keep their condition's target. The metric is
    the condition's target only.

    Attributes:
        until: the first step the waypoint no longer holds, in ``(0, T)``.
        targets: per state site its target: ``[x, y, z]`` or a
            :class:`TargetSpec` (``{site = "tip"}``: where the site starts).
        hold_start: entries of ``x`` (names as in ``[observation] state``,
            e.g. ``["qpos", "qvel"]``) also pulled to their values at ``x_0``
            during the waypoint, by ``0.5 * hold_weight * |x_t - x_0|^2`` on
            those entries: the whole arm back where it started and at rest,
            not only the sites (a redundant arm can otherwise keep a
            different posture, and with it what happened before).
        hold_weight: that penalty's weight.
    """

    until: int
    targets: Mapping[str, Vector | TargetSpec] = field(default_factory=dict)
    hold_start: tuple[str, ...] = ()
    hold_weight: float = 1.0

    def __post_init__(self) -> None:
        check_non_negative(self, "hold_weight")


@dataclass(frozen=True, kw_only=True)
class ConditionSpec:
    """``[[conditions]]``: one training condition.

    Attributes:
        name: its label (None: ``"condition M"``).
        cue: what the policy sees at ``t = 0`` (the same length in every
            condition; not all zeros, which is what later steps show).
        qpos, qvel: its initial state (None: ``[initial]``'s).
        body_pos, site_pos: edits of the model in this condition.
        targets: per state site its target: ``[x, y, z]`` or a
            :class:`TargetSpec`.
        model: this condition's own model (None: the task's), with the
            task's layout.
        waypoints: targets of the cost before given steps, in increasing
            ``until`` (:class:`Waypoint`; none: the targets at every step).
    """

    name: str | None = None
    cue: Vector = ()
    qpos: Vector | None = None
    qvel: Vector | None = None
    body_pos: Mapping[str, Vector] = field(default_factory=dict)
    site_pos: Mapping[str, Vector] = field(default_factory=dict)
    targets: Mapping[str, Vector | TargetSpec] = field(default_factory=dict)
    model: ModelSpec | None = None
    waypoints: tuple[Waypoint, ...] = ()


@dataclass(frozen=True, kw_only=True)
class PenaltySpec:
    """A penalty shape and its time profile (:class:`~memgps.core.costs.Penalty`,
    :class:`~memgps.core.costs.Ramp`), and the term's weight in the sum.

    Attributes:
        penalty: ``"l2"``, ``"l1l2"`` or ``"logl2"``.
        l2, l1, alpha: the penalty's weights (``l1`` None: 0 for ``l2``, else 1).
        hessian: ``"psd"`` or ``"exact"``.
        ramp: ``"constant"``, ``"linear"``, ``"quadratic"`` or ``"final_only"``.
        final_multiplier: extra factor at ``t = T-1``.
        weight: the term's weight in the cost.
    """

    penalty: Literal["l2", "l1l2", "logl2"] = "l2"
    l2: float = 1.0
    l1: float | None = None
    alpha: float = 1e-5
    hessian: Literal["psd", "exact"] = "psd"
    ramp: RampKind = "constant"
    final_multiplier: float = 1.0
    weight: float = 1.0

    def __post_init__(self) -> None:
        check_non_negative(self, "l2", "alpha", "final_multiplier", "weight")
        require(self, "alpha", self.penalty == "l2" or self.alpha > 0, f"> 0 for penalty {self.penalty!r}")
        if self.l1 is not None:
            check_non_negative(self, "l1")

    def core_penalty(self) -> Penalty:
        l1 = self.l1 if self.l1 is not None else (0.0 if self.penalty == "l2" else 1.0)
        return Penalty(kind=self.penalty, l2=self.l2, l1=l1, alpha=self.alpha, hessian=self.hessian)

    def core_ramp(self) -> Ramp:
        return Ramp(kind=self.ramp, final_multiplier=self.final_multiplier)


@dataclass(frozen=True, kw_only=True)
class PointTerm(PenaltySpec):
    """``[[cost.points]]``: a penalty on sites of the state minus their targets.

    Attributes:
        sites: sites of ``[state]``.
        weights: per coordinate (3 per site), or one number.
    """

    sites: tuple[str, ...]
    weights: float | Vector = 1.0
    penalty: Literal["l2", "l1l2", "logl2"] = "logl2"


@dataclass(frozen=True, kw_only=True)
class StateTerm(PenaltySpec):
    """``[[cost.state]]``: a penalty on named entries of ``x`` minus a target.

    Attributes:
        entries: names as in ``[observation] state`` (``qpos:joint1``, ``qvel``).
        target: per entry coordinate, or one number.
        weights: per entry coordinate, or one number.
    """

    entries: tuple[str, ...]
    target: float | Vector = 0.0
    weights: float | Vector = 1.0


@dataclass(frozen=True, kw_only=True)
class ActionTerm:
    """``[cost.action]``: ``0.5 sum_j w_j u_j^2``.

    Attributes:
        weights: per actuator, or one number.
        ramp, final_multiplier: time profile.
    """

    weights: float | Vector = 0.0
    ramp: RampKind = "constant"
    final_multiplier: float = 1.0


@dataclass(frozen=True, kw_only=True)
class CostSpec:
    """``[cost]``: the sum of its terms (at least one point or state term)."""

    points: tuple[PointTerm, ...] = ()
    state: tuple[StateTerm, ...] = ()
    action: ActionTerm | None = None

    def __post_init__(self) -> None:
        if not self.points and not self.state:
            raise ConfigError("needs at least one [[cost.points]] or [[cost.state]] term")


@dataclass(frozen=True, kw_only=True)
class MetricSpec:
    """``[metric]``.

    Attributes:
        site: the site (or sites) of ``[state]`` whose distance to its target
            at ``x_{T-1}`` is the metric (with several, the largest).
        threshold: success below it.
    """

    site: str | tuple[str, ...]
    threshold: float

    def __post_init__(self) -> None:
        check_positive(self, "threshold")

    @property
    def sites(self) -> tuple[str, ...]:
        return (self.site,) if isinstance(self.site, str) else tuple(self.site)


@dataclass(frozen=True, kw_only=True)
class TeacherSpec:
    """``[teacher]``: the initial linear-Gaussian teachers.

    Attributes:
        kind: ``"lqr"`` (:func:`~memgps.core.initialization.init_lqr` holding
            ``x_0``) or ``"pd"`` (:func:`~memgps.core.initialization.init_pd`).
        init_var: their exploration variance (at most).
        gains: lqr: the action-to-acceleration gains the initial teachers
            assume, per actuator or one number; ``"model"`` (the default)
            measures them from the model at each condition's ``x_0``:
            actuator ``i``'s gear over the joint-space inertia ``M_ii``
            (damping and coupling ignored). A guessed number is often off by
            orders of magnitude (Reacher's 200 is about 10 times too large
            for Pusher's wrist and 200 times for its shoulder), and then the
            first teachers either barely move or overshoot.
        stiffness, stiffness_vel, final_weight: lqr's cost weights.
        pos_gains, vel_gains_mult: pd's gains.
    """

    kind: Literal["lqr", "pd"] = "lqr"
    init_var: float = 1.0
    gains: float | Vector | Literal["model"] = "model"
    stiffness: float = 1.0
    stiffness_vel: float = 0.5
    final_weight: float = 1.0
    pos_gains: float = 10.0
    vel_gains_mult: float = 0.01

    def __post_init__(self) -> None:
        check_positive(self, "init_var")
        check_non_negative(self, "stiffness", "stiffness_vel", "final_weight", "pos_gains", "vel_gains_mult")


@dataclass(frozen=True, kw_only=True)
class RenderSpec:
    """``[render]``: a camera of the model, or a free camera.

    Attributes:
        camera: a camera's name (None: a free camera).
        lookat, distance, azimuth, elevation: the free camera (defaults: MuJoCo's).
        width, height: image size, within the model's offscreen buffer
            (None: at most 640 x 480).
    """

    camera: str | None = None
    lookat: Vector | None = None
    distance: float | None = None
    azimuth: float | None = None
    elevation: float | None = None
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        free = [k for k in ("lookat", "distance", "azimuth", "elevation") if getattr(self, k) is not None]
        if self.camera is not None and free:
            raise ConfigError("gives a camera name and a free camera (lookat/distance/azimuth/elevation); give one")
        for name in ("width", "height"):
            if getattr(self, name) is not None:
                check_integer(self, name, minimum=1)


@dataclass(frozen=True, kw_only=True)
class AnnulusSpec:
    """Points ``(x, y)`` around ``center`` at uniform random angles and
    uniform random distances in ``radius = [min, max]``."""

    center: tuple[float, float]
    radius: tuple[float, float]

    def __post_init__(self) -> None:
        require(self, "radius", 0 <= self.radius[0] <= self.radius[1], "[min, max] with 0 <= min <= max")


@dataclass(frozen=True, kw_only=True)
class BoxSpec:
    """Points uniform in the box ``low``-``high`` (the same length; equal
    bounds hold a coordinate fixed)."""

    low: Vector
    high: Vector

    def __post_init__(self) -> None:
        require(self, "high", len(self.high) == len(self.low) and all(a <= b for a, b in zip(self.low, self.high)),
                f"as long as low ({len(self.low)}) and >= it")


@dataclass(frozen=True, kw_only=True)
class DrawSpec:
    """``[[distribution.draw]]``: one quantity a drawn condition sets.

    Attributes:
        set: what it sets: ``qpos[i:j]`` or ``qvel[i:j]`` (entries of the
            condition's initial state), ``body_pos.NAME`` or
            ``site_pos.NAME`` (a position edit, 3 values), or
            ``targets.SITE`` (a site's target, 3 values).
        annulus, box: where the values come from (give one; an annulus
            draws 2 values).
    """

    set: str
    annulus: AnnulusSpec | None = None
    box: BoxSpec | None = None

    def __post_init__(self) -> None:
        if (self.annulus is None) == (self.box is None):
            raise ConfigError("must give exactly one of annulus = {...} or box = {...}")
        require(self, "set", _draw_target(self.set) is not None,
                "qpos[i:j], qvel[i:j], body_pos.NAME, site_pos.NAME or targets.SITE")

    @property
    def size(self) -> int:
        return 2 if self.annulus is not None else len(self.box.low)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        if self.annulus is not None:
            from memgps.tasks.base import points_in_annulus

            return points_in_annulus(rng, 1, self.annulus.center, *self.annulus.radius)[0]
        return np.round(rng.uniform(self.box.low, self.box.high), 4)


def _draw_target(text: str) -> tuple[str, Any] | None:
    """``("qpos", slice)``, ``("body_pos", name)``, ... of a ``DrawSpec.set``, or None."""
    import re

    m = re.fullmatch(r"(qpos|qvel)\[(\d+):(\d+)\]", text)
    if m:
        return m.group(1), slice(int(m.group(2)), int(m.group(3)))
    m = re.fullmatch(r"(body_pos|site_pos|targets)\.(\S+)", text)
    return (m.group(1), m.group(2)) if m else None


@dataclass(frozen=True, kw_only=True)
class DistributionSpec:
    """``[distribution]``: where the task's conditions come from, for
    ``--train-conditions`` and ``memgps evaluate``. A drawn condition is
    ``conditions[template]`` with the values of each ``[[distribution.draw]]``
    set, its cue their concatenation (``cue = "drawn"``) or the template's.

    Attributes:
        template: the condition the drawn ones start from.
        cue: ``"drawn"`` or ``"template"``.
        draw: the quantities drawn, in order.
    """

    template: int = 0
    cue: Literal["drawn", "template"] = "drawn"
    draw: tuple[DrawSpec, ...]

    def __post_init__(self) -> None:
        require(self, "draw", len(self.draw) > 0, "at least one [[distribution.draw]] table")

    def conditions(self, spec: MujocoTaskSpec, rng: np.random.Generator, count: int) -> list[ConditionSpec]:
        """``count`` conditions drawn from this distribution of ``spec``."""
        import dataclasses

        if not 0 <= self.template < len(spec.conditions):
            raise ConfigError(f"distribution.template must be in [0, {len(spec.conditions)}); got {self.template}")
        base = spec.conditions[self.template]
        out = []
        for k in range(count):
            fields: dict[str, Any] = {"name": f"drawn {k}", "body_pos": dict(base.body_pos), "site_pos": dict(base.site_pos),
                                      "targets": dict(base.targets)}
            drawn = []
            for i, d in enumerate(self.draw):
                values = d.sample(rng)
                kind, where = _draw_target(d.set)
                if kind in ("qpos", "qvel"):
                    state = getattr(base, kind) or getattr(spec.initial, kind)
                    if state is None:
                        raise ConfigError(f"distribution.draw[{i}] sets {kind} but neither conditions[{self.template}]."
                                          f"{kind} nor initial.{kind} gives the rest of it")
                    vector = np.array(fields.get(kind, state), dtype=float)
                    if where.stop > len(vector) or where.stop - where.start != len(values):
                        raise ConfigError(f"distribution.draw[{i}].set {d.set!r} does not fit {len(values)} drawn "
                                          f"values into {kind} of {len(vector)} entries")
                    vector[where] = values
                    fields[kind] = tuple(vector.tolist())
                else:
                    if len(values) != 3:
                        raise ConfigError(f"distribution.draw[{i}] sets {d.set!r}, a 3-D position; it draws {len(values)} values")
                    fields[kind][where] = tuple(values.tolist())
                drawn.extend(values.tolist())
            fields["cue"] = tuple(drawn) if self.cue == "drawn" else base.cue
            out.append(dataclasses.replace(base, **fields))
        return out


@dataclass(frozen=True, kw_only=True)
class MujocoTaskSpec:
    """A MuJoCo memory task (the module docstring; each field a section of a task file).

    Attributes:
        name: for run folders and logs.
        description: one line.
        model, time, state, observation, initial, conditions, cost, metric,
            teacher, render: see their classes.
        training: RunConfig overrides for this task (below ``--config`` and
            the command line).
        landmarks: named points ``(n, 3)`` marked in trajectory plots (None:
            each condition's metric target, and the start).
        distribution: where its conditions come from (None: only its own).
    """

    name: str
    description: str = ""
    model: ModelSpec
    time: TimeSpec
    state: StateSpec
    observation: ObservationSpec = ObservationSpec()
    initial: InitialSpec = InitialSpec()
    conditions: tuple[ConditionSpec, ...]
    cost: CostSpec
    metric: MetricSpec
    teacher: TeacherSpec = TeacherSpec()
    render: RenderSpec = RenderSpec()
    training: Mapping[str, Any] = field(default_factory=dict)
    landmarks: Mapping[str, tuple[Vector, ...]] | None = None
    distribution: DistributionSpec | None = None

    def __post_init__(self) -> None:
        require(self, "conditions", len(self.conditions) > 0, "at least one [[conditions]] table")


# --------------------------------------------------------------------------- #
# Compiling the models
# --------------------------------------------------------------------------- #
def asset_path(name: str) -> str:
    """Path of ``memgps/tasks/assets/NAME``."""
    from importlib import resources

    return str(resources.files("memgps.tasks").joinpath("assets", name))


def _env_model_path(env_id: str) -> str:
    """The MJCF file of a registered Gymnasium MuJoCo env (its ``fullpath``)."""
    if env_id not in gym.registry:
        raise _NameError(f"is {env_id!r}, not a registered Gymnasium env{close_match_hint(env_id, list(gym.registry))}")
    spec = gym.registry[env_id]
    entry = spec.entry_point if isinstance(spec.entry_point, str) else ""
    if not entry.startswith("gymnasium.envs.mujoco"):
        raise _NameError(f"is {env_id!r}, which is not a Gymnasium MuJoCo env (its entry point is {entry or spec.entry_point!r})")
    env = gym.make(env_id)
    try:
        path = getattr(env.unwrapped, "fullpath", None)
    finally:
        env.close()
    if path is None or not Path(path).is_file():
        raise _NameError(f"is {env_id!r}, which is not a MuJoCo env with a model file (no 'fullpath')")
    return str(path)


class _NameError(ValueError):
    """A model source that cannot be found (the caller adds the key's path)."""


def _compile(model: ModelSpec, with_sites: bool = True) -> mujoco.MjModel:
    """The model of ``model``'s source (with its added sites), its timestep
    and torque limits; the position edits are applied by the caller."""
    added = model.sites if with_sites else ()
    if model.scene is not None or model.xml is not None:
        if model.scene is not None:
            from memgps.tasks.arm import build_mjcf

            xml = build_mjcf(model.scene, mounts=dict(model.mounts))
        else:
            xml = model.xml
        compiled = (mujoco.MjModel.from_xml_string(xml) if not added
                    else _add_sites(mujoco.MjSpec.from_string(xml), added).compile())
    else:
        path = _env_model_path(model.env) if model.env is not None else model.file
        compiled = (mujoco.MjModel.from_xml_path(path) if not added
                    else _add_sites(mujoco.MjSpec.from_file(path), added).compile())
    if model.timestep is not None:
        compiled.opt.timestep = model.timestep
    if model.torque_limits is not None:
        limits = np.broadcast_to(np.asarray(model.torque_limits, dtype=float), (compiled.nu,))
        compiled.actuator_ctrlrange[:, 0] = -limits
        compiled.actuator_ctrlrange[:, 1] = limits
        compiled.actuator_ctrllimited[:] = 1
    return compiled


def _add_sites(spec: mujoco.MjSpec, sites: tuple[AddedSite, ...]) -> mujoco.MjSpec:
    for site in sites:
        spec.body(site.body).add_site(name=site.name, pos=list(site.pos))
    return spec


def _apply_edits(model: mujoco.MjModel, body_pos: Mapping[str, Vector], site_pos: Mapping[str, Vector]) -> None:
    for name, pos in body_pos.items():
        model.body(name).pos[:] = pos
    for name, pos in site_pos.items():
        model.site(name).pos[:] = pos


# --------------------------------------------------------------------------- #
# The runtime
# --------------------------------------------------------------------------- #
class MujocoTask(Task):
    """The task of a :class:`MujocoTaskSpec` (see the module docstring).

    Args:
        spec: the task.
        nthread: threads per batch (None: :func:`~memgps.tasks.mujoco_physics.default_nthread`).
        source: what the spec came from, to start error messages with
            (``"task file 'my.toml'"``; default ``"task 'NAME'"``).

    Raises:
        ConfigError: a name the model does not have, a length that does not
            fit it; the message names the spec's field (the task file's key).
    """

    def __init__(self, spec: MujocoTaskSpec, nthread: int | None = None, source: str | None = None):
        self.spec = spec
        self.name = spec.name
        self.description = spec.description
        self.nthread = nthread
        self.source = source or f"task {spec.name!r}"
        self._errors = Table({}, source=self.source)  # fail(path, message) and name checks, with the source
        self.fail, self._check_name = self._errors.fail, self._errors.name
        self._build_models()
        self._build_layout()
        self._build_conditions()
        self._build_render()
        system = self.make_system(self.num_conditions)
        system.reset(np.arange(self.num_conditions))
        self._x0 = system.state()
        system.close()
        self._start_data: dict[int, mujoco.MjData] = {}  # the targets' kinematics at x_0 (_start_kinematics)
        self.targets = np.array([self._targets(m) for m in range(self.num_conditions)])  # (M, 3 S)
        self._waypoints = [self._waypoint_windows(m) for m in range(self.num_conditions)]  # checked once
        self.target_paths = np.array([self._target_path(m) for m in range(self.num_conditions)])  # (M, T, 3 S)
        del self._start_data
        self._build_cost()
        self._build_metric()
        self.initial_action_var = spec.teacher.init_var
        if spec.teacher.kind == "lqr" and spec.teacher.gains != "model":
            self._check_length("teacher.gains", spec.teacher.gains, self.action_dim)

    # ------------------------------------------------------------ checks
    def _check_length(self, path: str, value, length: int) -> np.ndarray:
        """``value`` (a number or a vector) as ``(length,)``."""
        if isinstance(value, (int, float)):
            return np.full(length, float(value))
        if len(value) != length:
            self.fail(path, f"must have {length} entries; got {len(value)}")
        return np.array(value, dtype=float)

    # ------------------------------------------------------------ models
    def _compiled(self, model: ModelSpec, where: str) -> mujoco.MjModel:
        """``model`` compiled, every name it refers to checked."""
        kind = next(k for k in ("env", "file", "scene", "xml") if getattr(model, k) is not None)
        if kind in ("file", "scene") and not Path(getattr(model, kind)).is_file():
            self.fail(f"{where}.{kind}", f"is {getattr(model, kind)!r}; no such file")
        try:
            if model.sites:  # their bodies first: MjSpec's own message would not name the key
                bodies = model_names(_compile(model, with_sites=False), "body")
                for i, site in enumerate(model.sites):
                    self._check_name(f"{where}.sites[{i}].body", site.body, bodies, "body")
            compiled = _compile(model)
        except _NameError as exc:
            self.fail(f"{where}.env", str(exc))
        except ConfigError:
            raise
        except Exception as exc:  # noqa: BLE001  (MuJoCo's compile errors are ValueErrors or others)
            self.fail(where, f"does not compile: {exc}")
        self._check_joints(compiled, model, where)
        for key, kind in (("body_pos", "body"), ("site_pos", "site")):
            self._check_edits(f"{where}.{key}", getattr(model, key), compiled, kind)
        _apply_edits(compiled, model.body_pos, model.site_pos)
        return compiled

    def _check_joints(self, compiled: mujoco.MjModel, model: ModelSpec, where: str) -> None:
        names = model_names(compiled, "joint")
        one_dof = np.isin(compiled.jnt_type, (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE))
        if not np.all(one_dof):
            kinds = {int(mujoco.mjtJoint.mjJNT_FREE): "free", int(mujoco.mjtJoint.mjJNT_BALL): "ball"}
            bad = [f"{kinds.get(int(compiled.jnt_type[j]), 'unsupported')} joint {repr(names[j]) if names[j] else f'number {j} (unnamed)'}"
                   for j in range(compiled.njnt) if not one_dof[j]]
            self.fail(where, f"has a {bad[0]}{f' (and {len(bad) - 1} more)' if len(bad) > 1 else ''}: free and ball "
                      "joints are not supported; memgps's MuJoCo tasks take hinge and slide joints only "
                      "(one qpos and one dof each)")
        joints = list(model.joints) if model.joints is not None else names
        for j, name in enumerate(joints):
            self._check_name(f"{where}.joints[{j}]", name, names, "joint")
        if compiled.nu != len(joints):
            self.fail(f"{where}.joints", f"must list one joint per actuator ({compiled.nu}); got {len(joints)}: {joints}")
        for i, name in enumerate(joints):
            driven = compiled.joint(int(compiled.actuator_trnid[i, 0])).name
            if compiled.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT or driven != name:
                self.fail(f"{where}.joints", f"must list the actuated joints in actuator order; actuator {i} drives "
                          f"{driven!r}, not {name!r}")
        if model.torque_limits is not None:
            limits = self._check_length(f"{where}.torque_limits", model.torque_limits, compiled.nu)
            if np.any(limits <= 0):
                self.fail(f"{where}.torque_limits", f"must be > 0; got {limits.tolist()}")
        self.joints = tuple(joints)

    def _check_edits(self, path: str, edits: Mapping[str, Vector], compiled: mujoco.MjModel, kind: str) -> None:
        names = model_names(compiled, kind)
        for name, pos in edits.items():
            self._check_name(f"{path}.{name}", name, names, kind)
            self._check_length(f"{path}.{name}", pos, 3)

    def _build_models(self) -> None:
        """One model, or one per condition when a condition has its own
        model or edits (``M`` variants of one layout)."""
        spec = self.spec
        self.model = self._compiled(spec.model, "model")
        per_condition = any(c.model is not None or c.body_pos or c.site_pos for c in spec.conditions)
        if not per_condition:
            self.models = [self.model]
        else:
            self.models = []
            for m, c in enumerate(spec.conditions):
                where = f"conditions[{m}]"
                model = self._compiled(c.model, f"{where}.model") if c.model is not None else self._compiled(spec.model, "model")
                for key, kind in (("body_pos", "body"), ("site_pos", "site")):
                    self._check_edits(f"{where}.{key}", getattr(c, key), model, kind)
                _apply_edits(model, c.body_pos, c.site_pos)
                self.models.append(model)
            self.model = self.models[0]
        self._per_condition = per_condition
        self.dt = spec.time.substeps * float(self.model.opt.timestep)
        self.action_low = self.model.actuator_ctrlrange[:, 0].copy()
        self.action_high = self.model.actuator_ctrlrange[:, 1].copy()
        self.action_dim = int(self.model.nu)

    # ------------------------------------------------------------ layout
    def _build_layout(self) -> None:
        spec = self.spec
        sites = model_names(self.model, "site")
        for s, name in enumerate(spec.state.sites):
            self._check_name(f"state.sites[{s}]", name, sites, "site")
        self.sites = tuple(spec.state.sites)
        self.layout = StateLayout(self.joints, self.sites)
        self.state_layout = self.layout.entries
        self.state_dim = self.layout.state_dim
        self.horizon = spec.time.horizon
        self.observed = None
        if spec.observation.state is not None:
            self.observed = self._entries("observation.state", spec.observation.state)
            if len(set(self.observed.tolist())) != len(self.observed):
                self.fail("observation.state", f"lists an entry twice: {list(spec.observation.state)}")
        sensors = [self.model.sensor(i).name for i in range(self.model.nsensor)]
        self.sensor_indices = np.zeros(0, dtype=int)
        for i, name in enumerate(spec.observation.sensors):
            self._check_name(f"observation.sensors[{i}]", name, sensors, "sensor")
            sensor = self.model.sensor(name)
            self.sensor_indices = np.concatenate(
                [self.sensor_indices, int(sensor.adr[0]) + np.arange(int(sensor.dim[0]))])
        if len(set(spec.observation.sensors)) != len(spec.observation.sensors):
            self.fail("observation.sensors", f"lists a sensor twice: {list(spec.observation.sensors)}")
        self.sensor_dim = len(self.sensor_indices)

    def _entries(self, path: str, names) -> np.ndarray:
        for g, name in enumerate(names):
            if name not in self.state_layout:
                self._check_name(f"{path}[{g}]", name, list(self.state_layout), "state entry")
        return self.layout.indices(list(names))

    # -------------------------------------------------------- conditions
    def _build_conditions(self) -> None:
        spec, nq = self.spec, self.model.nq
        q_default = self._vector("initial.qpos", spec.initial.qpos, nq)
        v_default = self._vector("initial.qvel", spec.initial.qvel, nq)
        qpos, qvel, cues, names = [], [], [], []
        for m, c in enumerate(spec.conditions):
            q = self._vector(f"conditions[{m}].qpos", c.qpos, nq)
            v = self._vector(f"conditions[{m}].qvel", c.qvel, nq)
            qpos.append(q if q is not None else (q_default if q_default is not None else self.model.qpos0.copy()))
            qvel.append(v if v is not None else (v_default if v_default is not None else np.zeros(nq)))
            cues.append(np.array(c.cue, dtype=float))
            names.append(c.name if c.name is not None else f"condition {m}")
            for site in c.targets:
                if site not in self.sites:
                    self.fail(f"conditions[{m}].targets.{site}", f"names no site of state.sites {list(self.sites)}")
        lengths = [len(c) for c in cues]
        if len(set(lengths)) != 1:
            self.fail("conditions[*].cue", f"must have the same length in every condition; got lengths {lengths}")
        for m, c in enumerate(cues):
            if len(c) and not np.any(c):
                self.fail(f"conditions[{m}].cue", "must not be all zeros (zeros are what the policy sees after step 0)")
        self.num_conditions = len(spec.conditions)
        self._condition_names = names
        self.cues = np.array(cues).reshape(self.num_conditions, lengths[0])
        self.cue_dim = lengths[0]
        self.obs_dim = observation_dim(self.state_dim, self.observed, self.sensor_dim, self.cue_dim)
        self.initial_qpos = np.array(qpos)
        self.initial_qvel = np.array(qvel)

    def _vector(self, path: str, value, length: int) -> np.ndarray | None:
        return None if value is None else self._check_length(path, value, length)

    def condition_model(self, m: int) -> mujoco.MjModel:
        """The compiled model condition ``m`` runs on (one for all conditions
        unless a condition edits the model)."""
        return self.models[m if self._per_condition else 0]

    def _targets(self, m: int) -> np.ndarray:
        """``(3 S,)``: condition ``m``'s target of every state site (zeros where none)."""
        out = np.zeros(3 * len(self.sites))
        for site, target in self.spec.conditions[m].targets.items():
            s = self.sites.index(site)
            out[3 * s: 3 * s + 3] = self._target_point(m, f"conditions[{m}].targets.{site}", target)
        return out

    def _target_point(self, m: int, path: str, target) -> np.ndarray:
        """``(3,)``: a target of condition ``m``, ``[x, y, z]`` or a
        :class:`TargetSpec` (a body's or a site's position at ``x_0``)."""
        if not isinstance(target, TargetSpec):
            return self._check_length(path, target, 3)
        model, data = self.condition_model(m), self._start_kinematics(m)
        if target.body is not None:
            self._check_name(f"{path}.body", target.body, model_names(model, "body"), "body")
            point = data.body(target.body).xpos
        else:
            self._check_name(f"{path}.site", target.site, model_names(model, "site"), "site")
            point = data.site(target.site).xpos
        return point + self._check_length(f"{path}.offset", target.offset, 3)

    def _start_kinematics(self, m: int) -> mujoco.MjData:
        """Condition ``m``'s model at its initial joint angles (kinematics
        only), computed once per condition."""
        cache = self._start_data
        if m not in cache:
            model = self.condition_model(m)
            data = mujoco.MjData(model)
            data.qpos[:] = self.initial_qpos[m]
            mujoco.mj_kinematics(model, data)
            cache[m] = data
        return cache[m]

    def _waypoint_windows(self, m: int) -> list[tuple[str, int, Waypoint]]:
        """Condition ``m``'s waypoints, checked, each with its key path and
        the first step it holds (it holds until its ``until``)."""
        T, start, out = self.horizon, 0, []
        for k, waypoint in enumerate(self.spec.conditions[m].waypoints):
            where = f"conditions[{m}].waypoints[{k}]"
            if not isinstance(waypoint.until, int) or not start < waypoint.until < T:
                self.fail(f"{where}.until", f"must be a step in ({start}, {T}) (after the previous waypoint's); "
                          f"got {waypoint.until!r}")
            if not waypoint.targets and not waypoint.hold_start:
                self.fail(f"{where}.targets", "must name at least one site (or the waypoint hold_start entries)")
            for site in waypoint.targets:
                if site not in self.sites:
                    self.fail(f"{where}.targets.{site}", f"names no site of state.sites {list(self.sites)}")
            out.append((where, start, waypoint))
            start = waypoint.until
        return out

    def _target_path(self, m: int) -> np.ndarray:
        """``(T, 3 S)``: condition ``m``'s target of every state site at every
        step (its waypoints' before their ``until``, its targets after)."""
        path = np.broadcast_to(self.targets[m], (self.horizon, 3 * len(self.sites))).copy()
        for where, start, waypoint in self._waypoints[m]:
            for site, target in waypoint.targets.items():
                s = self.sites.index(site)
                path[start:waypoint.until, 3 * s: 3 * s + 3] = self._target_point(m, f"{where}.targets.{site}", target)
        return path

    def _build_render(self) -> None:
        r = self.spec.render
        if r.camera is not None:
            self._check_name("render.camera", r.camera, model_names(self.model, "camera"), "camera")
            self.camera: str | mujoco.MjvCamera = r.camera
        else:
            cam = mujoco.MjvCamera()
            mujoco.mjv_defaultFreeCamera(self.model, cam)
            if r.lookat is not None:
                cam.lookat[:] = self._check_length("render.lookat", r.lookat, 3)
            for k in ("distance", "azimuth", "elevation"):
                if getattr(r, k) is not None:
                    setattr(cam, k, getattr(r, k))
            self.camera = cam
        vis = self.model.vis.global_
        self.render_size = (r.height or min(480, vis.offheight), r.width or min(640, vis.offwidth))
        if self.render_size[0] > vis.offheight or self.render_size[1] > vis.offwidth:
            self.fail("render", f"width x height must be within the model's offscreen buffer {vis.offwidth} x {vis.offheight}")

    # -------------------------------------------------------------- cost
    def _build_cost(self) -> None:
        spec = self.spec
        S = len(self.sites)
        self._point_terms = []
        for i, term in enumerate(spec.cost.points):
            path = f"cost.points[{i}]"
            for s, name in enumerate(term.sites):
                if name not in self.sites:
                    self.fail(f"{path}.sites[{s}]", f"is {name!r}, not one of state.sites {list(self.sites)}")
            w = self._check_length(f"{path}.weights", term.weights, 3 * len(term.sites))
            weights = np.zeros(3 * S)
            for k, name in enumerate(term.sites):
                s = self.sites.index(name)
                weights[3 * s: 3 * s + 3] = w[3 * k: 3 * k + 3]
            self._point_terms.append((weights, term))
            self._require_targets(term.sites, path)
        self._state_terms = []
        for i, term in enumerate(spec.cost.state):
            path = f"cost.state[{i}]"
            if not term.entries:
                self.fail(f"{path}.entries", "must name at least one entry of the state")
            idx = self._entries(f"{path}.entries", term.entries).tolist()
            cost = StateCost(indices=idx, target=self._check_length(f"{path}.target", term.target, len(idx)),
                             weights=self._check_length(f"{path}.weights", term.weights, len(idx)),
                             penalty=term.core_penalty(), ramp=term.core_ramp())
            self._state_terms.append((cost, term.weight))
        a = spec.cost.action
        self._action_cost = None if a is None else ActionCost(
            weights=self._check_length("cost.action.weights", a.weights, self.action_dim),
            ramp=Ramp(kind=a.ramp, final_multiplier=a.final_multiplier),
        )
        self._costs = [self._make_cost(m) for m in range(self.num_conditions)]

    def _require_targets(self, sites, user: str) -> None:
        for m, c in enumerate(self.spec.conditions):
            missing = [s for s in sites if s not in c.targets]
            if missing:
                self.fail(f"conditions[{m}].targets", f"has no target for site {missing[0]!r}, which {user} uses")

    def _make_cost(self, m: int) -> Cost:
        terms: list[Cost] = []
        weights: list[float] = []
        for w, term in self._point_terms:
            target = self.target_paths[m] if self.spec.conditions[m].waypoints else self.targets[m]
            terms.append(PointCost(target=target, weights=w, penalty=term.core_penalty(),
                                   ramp=term.core_ramp(), points_key=POINTS_KEY, jacobian_key=f"{POINTS_KEY}_jacobian"))
            weights.append(term.weight)
        for cost, weight in self._state_terms:
            terms.append(cost)
            weights.append(weight)
        for where, start, waypoint in self._waypoints[m]:
            if waypoint.hold_start:
                idx = self._entries(f"{where}.hold_start", waypoint.hold_start)
                terms.append(StateCost(indices=idx.tolist(), target=self._x0[m, idx], weights=waypoint.hold_weight,
                                       penalty=Penalty(kind="l2"), ramp=Ramp(start=start, stop=waypoint.until)))
                weights.append(1.0)
        if self._action_cost is not None:
            terms.append(self._action_cost)
            weights.append(1.0)
        return CostSum(terms=tuple(terms), weights=None if all(w == 1.0 for w in weights) else tuple(weights))

    # ------------------------------------------------------------ metric
    def _build_metric(self) -> None:
        self.metric_sites = self.spec.metric.sites
        for name in self.metric_sites:
            if name not in self.sites:
                self.fail("metric.site", f"is {name!r}, not one of state.sites {list(self.sites)}")
        self._require_targets(self.metric_sites, "[metric]")
        self._metric_idx = self.layout.indices([f"pos:{s}" for s in self.metric_sites])
        target_idx = np.concatenate([3 * self.sites.index(s) + np.arange(3) for s in self.metric_sites])
        self._metric_targets = self.targets[:, target_idx]  # (M, 3 K)

    # ------------------------------------------------------------ Task API
    def make_system(self, batch_size: int) -> MujocoSystem:
        return MujocoSystem(
            self.models if self._per_condition else self.model,
            batch_size,
            layout=self.layout,
            initial_qpos=self.initial_qpos,
            initial_qvel=self.initial_qvel if np.any(self.initial_qvel) else None,
            cues=self.cues,
            substeps=self.spec.time.substeps,
            observed=self.observed,
            cue_always=self.spec.observation.cue == "always",
            first_action_zero=self.spec.time.first_action == "zero",
            camera=self.camera,
            render_size=self.render_size,
            points_key=POINTS_KEY,
            nthread=self.nthread,
            sensors=self.sensor_indices,
            sensor_scale=self.spec.observation.sensor_scale,
        )

    def initial_state(self, condition: int) -> np.ndarray:
        self._check_condition(condition)
        return self._x0[condition].copy()

    def cost(self, condition: int) -> Cost:
        self._check_condition(condition)
        return self._costs[condition]

    def metric_distances(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B, K)``: each metric site's distance to its target at ``x_{T-1}``."""
        conditions = np.asarray(conditions, dtype=int)
        d = np.asarray(states)[:, -1, self._metric_idx] - self._metric_targets[conditions]
        return np.linalg.norm(d.reshape(len(d), -1, 3), axis=-1)

    def distance(self, states: np.ndarray, conditions: np.ndarray) -> np.ndarray:
        """``(B,)``: the largest metric site distance at ``x_{T-1}``."""
        return self.metric_distances(states, conditions).max(axis=1)

    @property
    def success_threshold(self) -> float:
        return self.spec.metric.threshold

    def initial_controller(self, condition: int) -> LinearGaussianController:
        """``init_lqr`` (or ``init_pd``) holding ``x_0`` (:class:`TeacherSpec`)."""
        x0, te = self.initial_state(condition), self.spec.teacher
        if te.kind == "lqr":
            return init_lqr(x0, self.action_dim, self.horizon, self.dt, init_var=te.init_var, stiffness=te.stiffness,
                            stiffness_vel=te.stiffness_vel, final_weight=te.final_weight,
                            init_gains=self.teacher_gains(condition))
        return init_pd(x0, self.action_dim, self.horizon, init_var=te.init_var, pos_gains=te.pos_gains,
                       vel_gains_mult=te.vel_gains_mult)

    def teacher_gains(self, condition: int) -> np.ndarray:
        """``(dU,)``: the action-to-acceleration gains the initial teachers assume
        (``teacher.gains``; ``"model"``: gear over ``M_ii`` at ``x_0``)."""
        gains = self.spec.teacher.gains
        if gains != "model":
            return self._check_length("teacher.gains", gains, self.action_dim)
        return self.model_gains(condition)

    def model_gains(self, condition: int) -> np.ndarray:
        """``(dU,)``: each actuator's gear over its joint's inertia ``M_ii`` at
        condition ``condition``'s start: the joint's acceleration per unit of
        action, damping and coupling to the other joints ignored."""
        self._check_condition(condition)
        model = self.condition_model(condition)
        data = mujoco.MjData(model)
        data.qpos[:] = self.initial_qpos[condition]
        mujoco.mj_forward(model, data)
        inertia = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, inertia)
        dof = model.jnt_dofadr[model.actuator_trnid[:, 0]]
        return model.actuator_gear[:, 0] / inertia[dof, dof]

    def condition_names(self) -> list[str]:
        return list(self._condition_names)

    def trace_points(self, states: np.ndarray) -> np.ndarray:
        """``(B, T, 3)``: the metric sites' mean position."""
        states = np.asarray(states)
        return states[..., self._metric_idx].reshape(states.shape[:-1] + (-1, 3)).mean(axis=-2)

    def metric_target_centres(self) -> np.ndarray:
        """``(M, 3)``: the mean of each condition's metric-site targets."""
        return self._metric_targets.reshape(self.num_conditions, -1, 3).mean(axis=1)

    def landmarks(self) -> dict[str, np.ndarray]:
        """The spec's landmarks, or each condition's metric target; and the start."""
        if self.spec.landmarks is not None:
            out = {k: np.array(v, dtype=float).reshape(-1, 3) for k, v in self.spec.landmarks.items()}
        else:
            targets = self.metric_target_centres()
            out = {name: targets[m: m + 1].copy() for m, name in enumerate(self._condition_names)}
        out["start"] = self.trace_points(self._x0[:1, None])[:, 0]
        return out

    def training_defaults(self) -> dict[str, Any]:
        """The spec's ``training`` table (RunConfig overrides)."""
        return dict(self.spec.training)
