"""The run configuration: one typed, documented, frozen dataclass.

A run's settings resolve in this order, later ones winning:

1. the dataclass defaults (:mod:`memgps.algorithms.config`, :class:`~memgps.policies.PolicyConfig`);
2. the task's defaults (the paper's settings for that task,
   :func:`memgps.tasks.registry.task_defaults`), and above them, for a run on
   drawn conditions (``train_conditions``), the task's settings for that
   (:func:`memgps.tasks.registry.generalization_defaults`);
3. the method's defaults (:mod:`memgps.algorithms.registry`);
4. the task's defaults that depend on its options (a task file's
   ``[training]`` table; nav2d's network for the paper's observation);
5. a TOML file (``memgps train --config FILE``);
6. command-line flags (``--seed``, ``--iterations``, ...).

Unknown keys are errors that name the key, where it was found, and the
closest valid key; values are checked by each dataclass. A run writes its
resolved configuration to ``config.toml`` in its folder, and
:func:`load_config` reads it back.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from memgps.algorithms.registry import METHODS
from memgps.algorithms.config import (
    MAX_KL_STEP,
    BADMMConfig,
    DynamicsConfig,
    MDGPSConfig,
    MemoryConfig,
    RWRConfig,
    SamplingConfig,
    TrajOptConfig,
)
from memgps.errors import ConfigError
from memgps.policies.config import PolicyConfig
from memgps.settings import check_choice, check_integer, close_match_hint, merge, plain, read_dataclass, read_toml, require
from memgps.tasks.registry import CONDITION_DRAWS, FILE_TASK, NOT_TRAINING_DEFAULTS

__all__ = ["RunConfig", "ConfigError", "resolve", "load_config", "save_config", "from_dict", "to_dict"]



MAX_SEED = 2**32 - 1
"""The largest run seed (a run derives its generators' seeds from it, and
some of them, e.g. torch's, take 64-bit integers)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run needs.

    Attributes:
        task: registered task name (``memgps tasks`` lists them).
        method: a registered method (:mod:`memgps.algorithms.registry`;
            ``memgps methods`` lists them); when none is given, the task's
            (:attr:`memgps.tasks.registry.TaskEntry.method`: ``"mdgps"`` for
            ``peg_region`` and task files, ``"memory"`` for the other registered tasks). ``"memory"`` (BADMM GPS with
            memory states, the paper's method), ``"feedforward"`` (the same
            without memory), ``"lstm"`` (the same BADMM loop training an LSTM
            policy on the physical system by backpropagation through time),
            ``"hybrid"`` (a ReLU and an LSTM branch side by side as the first
            layer, trained like ``"lstm"``), ``"rwr"`` (reward-weighted
            regression of a policy with memory states, no teachers; see
            ``rwr``), ``"trajopt"`` (linear-Gaussian teachers alone, no
            policy), or ``"mdgps"`` / ``"mdgps_feedforward"`` /
            ``"mdgps_lstm"`` (mirror-descent GPS instead of BADMM; see ``mdgps``).
        seed: seeds sampling, the GMMs and the network; the same seed gives
            the same numbers.
        iterations: outer iterations.
        task_options: the task's options (for nav2d e.g. ``starts`` and
            ``target``), read into its options dataclass.
        train_conditions: 0 trains on the conditions the task options
            define; ``K > 0`` on ``K`` conditions drawn, with the run's seed,
            from the task's distribution of conditions (replacing the
            options' own; the other options kept), the setting for policies
            that must work from conditions never trained on (``memgps
            evaluate``, docs/generalization.md).
        fresh_conditions: with ``train_conditions``: after every iteration
            this many of the conditions (in turn) are replaced by fresh draws
            from the distribution, their teachers started from the current
            policy, so that training meets many more conditions than it
            holds at a time (0: the same conditions throughout). Methods with
            teachers and a policy only; when ``train_conditions`` is set and
            this is not, :func:`resolve` makes it the task's share of
            ``train_conditions`` (``TaskEntry.fresh_share``: an eighth on
            nav2d, none elsewhere; docs/generalization.md).
        fresh_teacher_samples: the samples of the noisy policy a fresh
            condition's first teacher is fitted to (the policy's
            linearization there; 0: ``sampling.samples_per_condition``, what
            runs before this setting did). With 5, the linearization of a
            new start was sometimes far from the policy, and the policy's
            next fit broke on it (nav2d, docs/generalization.md).
        condition_draws: how the ``train_conditions`` (and fresh ones) are
            drawn. ``"independent"``: independent draws from the
            distribution. ``"spread"``: each in turn the one of 16
            independent draws farthest from the conditions held (the ones
            drawn before it, and with fresh draws the ones that stay), in
            coordinates where the distribution is uniform
            (:meth:`~memgps.tasks.base.ConditionDistribution.spread_coordinates`),
            so that the training set covers the distribution without wide
            gaps: a policy is least reliable far from every condition it was
            trained on (nav2d's on drawn starts, docs/generalization.md).
            The unseen conditions of ``memgps evaluate`` are always drawn
            independently.
        fresh_until: the fraction of the iterations during which fresh
            conditions are drawn; the rest train teachers and policy on the
            last set, so that the delivered policy is trained on teachers
            that had time to converge (docs/generalization.md).
        sampling, dynamics, trajopt, badmm, memory, policy, rwr: see their
            classes (``rwr`` is read by the ``"rwr"`` method only; ``policy``
            configures every network, ``lstm_size`` and the sequence settings
            the recurrent ones).
        mdgps: see its class; read by the ``"mdgps*"`` methods only.
        torch_threads: threads PyTorch may use (small networks run fastest on one).
        blas_threads: threads NumPy's BLAS may use during the run. The core's
            matrices are small, and thread hand-offs cost more than they save
            (7x slower EM with 2 threads on a busy 2-core machine), so 1.
    """

    task: str = "nav2d"
    method: str = "memory"
    seed: int = 0
    iterations: int = 20
    task_options: Mapping[str, Any] = field(default_factory=dict)
    train_conditions: int = 0
    fresh_conditions: int = 0
    fresh_teacher_samples: int = 20
    condition_draws: typing.Literal["independent", "spread"] = "independent"
    fresh_until: float = 0.67
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    trajopt: TrajOptConfig = field(default_factory=TrajOptConfig)
    badmm: BADMMConfig = field(default_factory=BADMMConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    rwr: RWRConfig = field(default_factory=RWRConfig)
    mdgps: MDGPSConfig = field(default_factory=MDGPSConfig)
    torch_threads: int = 1
    blas_threads: int = 1

    def __post_init__(self) -> None:
        require(self, "method", self.method in METHODS, f"one of {', '.join(map(repr, METHODS))}")
        check_integer(self, "seed", minimum=0, maximum=MAX_SEED)
        check_integer(self, "iterations", minimum=1)
        check_integer(self, "torch_threads", minimum=1)
        check_integer(self, "blas_threads", minimum=1)
        check_integer(self, "train_conditions", minimum=0)
        check_integer(self, "fresh_conditions", minimum=0)
        check_integer(self, "fresh_teacher_samples", minimum=0)
        require(self, "fresh_until", isinstance(self.fresh_until, (int, float)) and 0.0 < self.fresh_until <= 1.0,
                "a fraction of the iterations in (0, 1]")
        check_choice(self, "condition_draws", CONDITION_DRAWS)
        require(self, "condition_draws", self.condition_draws == "independent" or self.train_conditions > 0,
                "'independent' unless train_conditions > 0 (it says how drawn conditions are drawn)")
        require(self, "fresh_conditions", self.fresh_conditions <= self.train_conditions,
                f"at most train_conditions ({self.train_conditions}): fresh draws replace drawn conditions")
        object.__setattr__(self, "task_options", types.MappingProxyType(dict(self.task_options)))

    @property
    def memory_dim(self) -> int:
        """Memory states the method uses: ``memory.dim`` if its policy has memory
        (``"memory"``, ``"rwr"``), else 0."""
        return self.memory.dim if METHODS[self.method].memory else 0


# --------------------------------------------------------------------------- #
# dict <-> dataclass, strictly
# --------------------------------------------------------------------------- #
def from_dict(cls, data: Mapping[str, Any], where: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys and bad values raise
    :class:`ConfigError` naming the key (:func:`memgps.settings.read_dataclass`)."""
    return read_dataclass(cls, data, where)


def to_dict(obj) -> dict[str, Any]:
    """Plain data (tables, lists, scalars) of a config dataclass."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        out[f.name] = to_dict(value) if dataclasses.is_dataclass(value) else plain(value)
    return out


def resolve(overrides: Mapping[str, Any] | None = None, file: str | Path | None = None) -> RunConfig:
    """The resolved :class:`RunConfig` (see the module docstring for the order).

    Args:
        overrides: command-line values (nested dicts), highest priority.
        file: a TOML file.
    """
    from memgps.tasks.registry import default_method, generalization_defaults, task_defaults

    layers: list[Mapping[str, Any]] = []
    if file is not None:
        layers.append(read_toml(file, "config file"))
    if overrides:
        layers.append(overrides)
    user: dict[str, Any] = {}
    for layer in layers:
        user = merge(user, layer)
    task = user.get("task", RunConfig.task)
    if not isinstance(task, str):
        raise ConfigError(f"task must be a string (a registered task's name); got {task!r}")
    options = user.get("task_options")
    if options is not None and not isinstance(options, Mapping):
        raise ConfigError(f"task_options must be a table of the task's options; got {options!r}")
    if task == FILE_TASK and not (options and "file" in options):
        raise ConfigError(f"--task {FILE_TASK} needs task_options.file, a task file; use --task-file FILE")
    task_layer, options_layer = task_defaults(task, options)
    method = user.get("method", default_method(task))
    if not isinstance(method, str):
        raise ConfigError(f"method must be a string (a registered method's name); got {method!r}")
    if task == FILE_TASK and isinstance(options.get("file"), str):
        check_training_table(options_layer, f"task file {options['file']!r}")
    method_layer = METHODS[method].defaults if method in METHODS else {}  # else an error below
    K = next((layer["train_conditions"] for layer in (user, options_layer, method_layer, task_layer)
              if "train_conditions" in layer), 0)
    drawn = isinstance(K, int) and not isinstance(K, bool) and K > 0
    generalization_layer, fresh_share = generalization_defaults(task) if drawn else ({}, 0.0)
    data: dict[str, Any] = {}
    for layer in (task_layer, generalization_layer, method_layer, options_layer, user):
        data = merge(data, layer)
    data.setdefault("task", task)
    data.setdefault("method", method)
    if drawn and "fresh_conditions" not in data and method in METHODS and METHODS[method].replaces_conditions:
        data["fresh_conditions"] = int(K * fresh_share)
    config = from_dict(RunConfig, data)
    check_task_options(config)
    return config


def check_training_table(training: Mapping[str, Any], source: str) -> None:
    """Every key of a task file's ``[training]`` table (``source`` names the
    file) is a RunConfig setting, at any depth: an unknown key is an error
    naming ``training.KEY`` and the closest setting, rather than one that
    names neither the file nor the table (or is dropped by a merge)."""

    def walk(cls, table: Mapping[str, Any], where: str, excluded: tuple[str, ...] = ()) -> None:
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in excluded]
        for key, value in table.items():
            path = f"{where}.{key}"
            if key == "methods" and cls is RunConfig:
                raise ConfigError(f"{source}: {path} is not a known key: a [training] table has no per-method tables "
                                  f"(its settings apply to every method; --config or flags set one run's)")
            if key not in names:
                hint = close_match_hint(key, names) or f"; valid keys here: {', '.join(sorted(names))}"
                raise ConfigError(f"{source}: {path} is not a known key{hint}")
            if dataclasses.is_dataclass(hints[key]) and isinstance(value, Mapping):
                walk(hints[key], value, path)

    walk(RunConfig, training, "training", NOT_TRAINING_DEFAULTS)


def run_task_options(config: RunConfig) -> dict[str, Any]:
    """The options of the task the run trains on: ``task_options``, with
    ``train_conditions`` conditions drawn from the task's distribution with
    the run's seed when that is set."""
    if not config.train_conditions:
        return dict(config.task_options)
    from memgps.tasks.registry import draw_conditions

    return draw_conditions(config.task, config.train_conditions, config.seed, config.task_options,
                           design=config.condition_draws)


def build_run_task(config: RunConfig):
    """The task the run trains on (see :func:`run_task_options`)."""
    from memgps.tasks.registry import build_task

    return build_task(config.task, run_task_options(config))


def check_task_options(config: RunConfig) -> None:
    """Build the task once, so that bad ``task_options`` (a zero ``dt``, a
    horizon of 1, ...) are errors when the config is loaded, not in a run."""
    build_run_task(config)


def save_config(config: RunConfig, path: str | Path) -> None:
    from memgps.core.state import write_atomic

    write_atomic(path, tomli_w.dumps(to_dict(config)))


def load_config(path: str | Path) -> RunConfig:
    """Read a resolved ``config.toml`` (as written by a run) back; errors name the file.

    A run's config lists every setting, so a missing one means the file is
    damaged (empty, truncated) or was written by another version of memgps:
    both are errors rather than silent defaults, except for the settings
    added after run folders existed (:data:`ADDED_SETTINGS`).
    """
    data = upgrade_settings(read_toml(path, "run config"), f"run config {str(path)!r}")
    missing = _missing_settings(RunConfig, data)
    if missing:
        raise ConfigError(
            f"run config {str(path)!r} is incomplete: no {missing[0]!r}"
            f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}; "
            "it is damaged or was written by another version of memgps"
        )
    try:
        return from_dict(RunConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"run config {str(path)!r}: {exc}") from exc


ADDED_SETTINGS: dict[str, Any] = {
    "train_conditions": 0,
    "fresh_conditions": 0,
    "fresh_until": 1.0,
    "policy.lstm_size": 0,
    "policy.sequence_batch_size": 0,
    "policy.max_grad_norm": 0.0,
    "rwr": to_dict(RWRConfig()),
    "memory.noise_var": 1e-6,
    "policy.weight_clip": 2.0,
    "badmm.policy_averaging": 0.0,
    "badmm.policy_row_weights": "nu",
    "mdgps": to_dict(MDGPSConfig()),
    "policy.learning_rate_decay": 1.0,
    "badmm.step_measure": "cost_and_policy_kl",
    "mdgps.max_step_mult": MAX_KL_STEP,  # no ceiling beyond trajopt.max_step_mult (the default)
    "memory.initial_codes": 0.0,
    "memory.code_basis": "conditions",
    "condition_draws": "independent",
    "fresh_teacher_samples": 0,
}
"""Settings newer than some run folders, with the value that does what the
versions before them did (the MLP never reads the recurrent settings; only
RWR reads ``rwr``): a ``config.toml`` (or checkpoint) written before they
existed gets these, so older runs still load, plot and resume."""

REMOVED_SETTINGS: dict[str, Any] = {
    "policy.fast_gradient": False,
}
"""Settings that older run folders hold and this version no longer has, with
the value that does what this version does: at that value the key is dropped
when the run is read back; at any other, reading the run is an error (this
version cannot continue it)."""


def _parent(out: dict, key: str) -> tuple[dict | None, str]:
    *tables, name = key.split(".")
    node: Any = out
    for table in tables:
        node = node.get(table) if isinstance(node, dict) else None
    return (node if isinstance(node, dict) else None), name


def upgrade_settings(data: Mapping[str, Any], source: str = "run config") -> dict[str, Any]:
    """``data`` (a run's plain config) with the :data:`ADDED_SETTINGS` it
    lacks and without the :data:`REMOVED_SETTINGS` it has."""
    out = plain(dict(data))
    for key, value in ADDED_SETTINGS.items():
        node, name = _parent(out, key)
        if node is not None:
            node.setdefault(name, plain(value))
    for key, value in REMOVED_SETTINGS.items():
        node, name = _parent(out, key)
        if node is not None and name in node:
            if node[name] != value:
                raise ConfigError(
                    f"{source} sets {key} = {node[name]!r}, a setting this version of memgps no longer has "
                    f"(only {value!r} is what it does); that run cannot be continued or reproduced here"
                )
            del node[name]
    return out


def _missing_settings(cls, data: Mapping[str, Any], where: str = "") -> list[str]:
    hints = typing.get_type_hints(cls)
    missing = []
    for f in dataclasses.fields(cls):
        key = f"{where}.{f.name}" if where else f.name
        if f.name not in data:
            missing.append(key)
        elif dataclasses.is_dataclass(hints[f.name]) and isinstance(data[f.name], Mapping):
            missing += _missing_settings(hints[f.name], data[f.name], key)
    return missing


# --------------------------------------------------------------------------- #
# Documentation of every setting, from the dataclasses themselves
# --------------------------------------------------------------------------- #
def _attribute_docs(cls) -> dict[str, str]:
    """``name -> description`` from the ``Attributes:`` section of a docstring."""
    import inspect
    import re

    doc = inspect.getdoc(cls) or ""
    if "Attributes:" not in doc:
        return {}
    lines = doc.split("Attributes:", 1)[1].splitlines()
    docs: dict[str, str] = {}
    current: list[str] = []
    for line in lines:
        m = re.match(r"^    ([a-z_][a-z0-9_, ]*):\s*(.*)$", line)
        if m:
            current = [n.strip() for n in m.group(1).split(",")]
            for n in current:
                docs[n] = m.group(2).strip()
        elif line.startswith("        ") and current:
            for n in current:
                docs[n] += " " + line.strip()
        elif line.strip() and not line.startswith(" "):
            break
    return docs


def describe_settings() -> str:
    """Markdown reference of every setting: table, key, default, meaning."""
    out = ["| key | default | meaning |", "|---|---|---|"]

    def walk(cls, prefix: str) -> None:
        docs = _attribute_docs(cls)
        defaults = to_dict(cls())
        for f in dataclasses.fields(cls):
            hint = typing.get_type_hints(cls)[f.name]
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(hint):
                walk(hint, key + ".")
                continue
            default = defaults[f.name]
            shown = "{}" if default == {} else repr(default)
            text = docs.get(f.name, "").replace("|", "\\|")
            out.append(f"| `{key}` | `{shown}` | {text} |")

    walk(RunConfig, "")
    return "\n".join(out)


def config_toml(config: RunConfig) -> str:
    """The configuration as TOML (what ``config.toml`` holds)."""
    return tomli_w.dumps(to_dict(config))
