"""The run configuration: one typed, documented, frozen dataclass.

A run's settings resolve in this order, later ones winning:

1. the dataclass defaults (:mod:`memgps.algorithms.config`, :class:`~memgps.policies.PolicyConfig`);
2. the task's defaults for the method (the paper's settings for that task,
   :func:`memgps.tasks.registry.task_defaults`);
3. a TOML file (``memgps train --config FILE``);
4. command-line flags (``--seed``, ``--iterations``, ...).

Unknown keys are errors that name the key, where it was found, and the
closest valid key; values are checked by each dataclass. A run writes its
resolved configuration to ``config.toml`` in its folder, and
:func:`load_config` reads it back.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from memgps.algorithms.config import (
    BADMMConfig,
    DynamicsConfig,
    MemoryConfig,
    RWRConfig,
    SamplingConfig,
    TrajOptConfig,
)
from memgps.errors import ConfigError
from memgps.tomlfile import read_toml  # noqa: F401  (part of this module's API)
from memgps.policies.config import PolicyConfig
from memgps.tasks.registry import merge

__all__ = ["RunConfig", "ConfigError", "resolve", "load_config", "save_config", "from_dict", "to_dict"]

METHODS = ("memory", "feedforward", "lstm", "hybrid", "rwr", "trajopt")
"""Every training method; see :attr:`RunConfig.method`."""
BADMM_METHODS = ("memory", "feedforward", "lstm", "hybrid")
"""The methods trained by BADMM guided policy search (with teachers)."""
MEMORY_METHODS = ("memory", "rwr")
"""The methods whose policy reads and writes memory states."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run needs.

    Attributes:
        task: registered task name (``memgps tasks`` lists them).
        method: ``"memory"`` (BADMM GPS with memory states, the paper's
            method), ``"feedforward"`` (the same without memory), ``"lstm"``
            (the same BADMM loop training an LSTM policy on the physical
            system by backpropagation through time), ``"hybrid"`` (a ReLU
            and an LSTM branch side by side as the first layer, trained like
            ``"lstm"``), ``"rwr"`` (reward-weighted regression of a policy with
            memory states, no teachers; see ``rwr``) or ``"trajopt"``
            (linear-Gaussian teachers alone, no policy).
        seed: seeds sampling, the GMMs and the network; the same seed gives
            the same numbers.
        iterations: outer iterations.
        task_options: constructor arguments of the task (for nav2d e.g.
            ``starts`` and ``target``); checked by the task.
        sampling, dynamics, trajopt, badmm, memory, policy, rwr: see their
            classes (``rwr`` is read by the ``"rwr"`` method only; ``policy``
            configures every network, ``lstm_size`` and the sequence settings
            the recurrent ones).
        torch_threads: threads PyTorch may use (small networks run fastest on one).
        blas_threads: threads NumPy's BLAS may use during the run. The core's
            matrices are small, and thread hand-offs cost more than they save
            (7x slower EM with 2 threads on a busy 2-core machine), so 1.
    """

    task: str = "nav2d"
    method: Literal["memory", "feedforward", "lstm", "hybrid", "rwr", "trajopt"] = "memory"
    seed: int = 0
    iterations: int = 20
    task_options: Mapping[str, Any] = field(default_factory=dict)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    trajopt: TrajOptConfig = field(default_factory=TrajOptConfig)
    badmm: BADMMConfig = field(default_factory=BADMMConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    rwr: RWRConfig = field(default_factory=RWRConfig)
    torch_threads: int = 1
    blas_threads: int = 1

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}; got {self.method!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0; got {self.seed}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1; got {self.iterations}")
        if self.torch_threads < 1:
            raise ValueError(f"torch_threads must be >= 1; got {self.torch_threads}")
        if self.blas_threads < 1:
            raise ValueError(f"blas_threads must be >= 1; got {self.blas_threads}")
        object.__setattr__(self, "task_options", types.MappingProxyType(dict(self.task_options)))

    @property
    def memory_dim(self) -> int:
        """Memory states the method uses: ``memory.dim`` for ``"memory"`` and ``"rwr"``, else 0."""
        return self.memory.dim if self.method in MEMORY_METHODS else 0


# --------------------------------------------------------------------------- #
# dict <-> dataclass, strictly
# --------------------------------------------------------------------------- #
def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _convert(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a table of settings; got {value!r}")
        return from_dict(hint, value, where)
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{where} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list; got {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return tuple(_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (Mapping, dict) or hint in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a table; got {value!r}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false; got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer; got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number; got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number; got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string; got {value!r}")
        return value
    return value


def from_dict(cls, data: Mapping[str, Any], where: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys and bad values raise
    :class:`ConfigError` naming the key."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in names]
    if unknown:
        key = unknown[0]
        close = difflib.get_close_matches(key, names, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(names))}"
        raise ConfigError(f"unknown setting {_join(where, key)!r}{hint}")
    hints = _hints(cls)
    kwargs = {k: _convert(v, hints[k], _join(where, k)) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        prefix = f"in [{where}]: " if where else ""
        raise ConfigError(f"{prefix}{exc}") from exc


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def to_dict(obj) -> dict[str, Any]:
    """Plain data (tables, lists, scalars) of a config dataclass."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, Mapping):
            out[f.name] = _plain(dict(value))
        elif isinstance(value, tuple):
            out[f.name] = _plain(list(value))
        else:
            out[f.name] = value
    return out


def _plain(value):
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def resolve(overrides: Mapping[str, Any] | None = None, file: str | Path | None = None) -> RunConfig:
    """The resolved :class:`RunConfig` (see the module docstring for the order).

    Args:
        overrides: command-line values (nested dicts), highest priority.
        file: a TOML file.
    """
    from memgps.tasks.registry import task_defaults

    layers: list[Mapping[str, Any]] = []
    if file is not None:
        layers.append(read_toml(file, "config file"))
    if overrides:
        layers.append(overrides)
    user: dict[str, Any] = {}
    for layer in layers:
        user = merge(user, layer)
    task = user.get("task", RunConfig.task)
    method = user.get("method", RunConfig.method)
    data = merge(task_defaults(task, method, user.get("task_options")), user)
    data.setdefault("task", task)
    data.setdefault("method", method)
    config = from_dict(RunConfig, data)
    check_task_options(config)
    return config


def check_task_options(config: RunConfig) -> None:
    """Build the task once, so that bad ``task_options`` (a zero ``dt``, a
    horizon of 1, ...) are errors when the config is loaded, not in a run."""
    from memgps.tasks.registry import build_task

    build_task(config.task, config.task_options)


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
    data = with_added_settings(read_toml(path, "run config"))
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
    "policy.lstm_size": 0,
    "policy.sequence_batch_size": 0,
    "policy.max_grad_norm": 0.0,
    "rwr": to_dict(RWRConfig()),
    "memory.noise_var": 1e-6,
    "policy.weight_clip": 2.0,
    "badmm.policy_averaging": 0.0,
    "badmm.policy_row_weights": "nu",
    "policy.fast_gradient": False,
}
"""Settings newer than some run folders, with the value that does what the
versions before them did (the MLP never reads the recurrent settings; only
RWR reads ``rwr``): a ``config.toml`` (or checkpoint) written before they
existed gets these, so older runs still load, plot and resume."""


def with_added_settings(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` (a run's plain config) with the :data:`ADDED_SETTINGS` it lacks."""
    out = _plain(dict(data))
    for key, value in ADDED_SETTINGS.items():
        *tables, name = key.split(".")
        node = out
        for table in tables:
            node = node.get(table)
            if not isinstance(node, dict):
                break
        else:
            node.setdefault(name, _plain(value))
    return out


def _missing_settings(cls, data: Mapping[str, Any], where: str = "") -> list[str]:
    hints = _hints(cls)
    missing = []
    for f in dataclasses.fields(cls):
        key = _join(where, f.name)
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
            hint = _hints(cls)[f.name]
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
