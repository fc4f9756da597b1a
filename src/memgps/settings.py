"""Reading settings strictly: TOML files, tables key by key, frozen dataclasses.

Every way a setting reaches memgps goes through here: run configs
(``--config``, ``config.toml``), task files, and task options. So one set of
rules holds everywhere:

* an unknown key is an error naming its full path (``time.horizn``) and the
  closest known key;
* a value of the wrong type, shape or range is an error naming the path and
  what was expected (``conditions[2].qpos must have 4 entries; got 3``);
* numbers must be finite (NaN passes every comparison and would only fail
  deep in a run).

The pieces:

* :func:`read_toml` parses a file (errors name it);
* :class:`Table` reads a table key by key, names every failure's key path,
  and :meth:`Table.done` rejects the keys nobody read;
* :func:`read_dataclass` builds a frozen dataclass from a table, converting
  each value by the field's type (nested dataclasses, ``Literal``, tuples,
  numbers, strings, booleans);
* the validators a dataclass calls in ``__post_init__`` (:func:`check_finite`,
  :func:`check_positive`, :func:`check_non_negative`, :func:`check_at_most`,
  :func:`check_integer`, :func:`check_choice`, :func:`require`) raise :class:`SettingError`, which
  names the field; :func:`read_dataclass` rewrites it with the field's path;
* :func:`merge` layers tables of settings (defaults, a file, flags).

At the bottom of the package: every layer may use it.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from memgps.errors import ConfigError

__all__ = [
    "SettingError",
    "Table",
    "check_at_most",
    "check_choice",
    "check_finite",
    "check_integer",
    "check_non_negative",
    "check_positive",
    "close_match_hint",
    "merge",
    "plain",
    "read_dataclass",
    "read_toml",
    "require",
]


# --------------------------------------------------------------------------- #
# Files and layers
# --------------------------------------------------------------------------- #
def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file; every failure is a :class:`ConfigError` naming it
    (``what`` says what the file is: "config file", "task file", ...)."""
    path = Path(path)
    if not path.is_file():
        if path.is_dir():
            reason = "is a folder, not a file"
        elif path.exists():
            reason = "is not a regular file (a pipe, socket or device?); give a TOML file"
        else:
            reason = "does not exist"
        raise ConfigError(f"{what} {str(path)!r} {reason}")
    try:
        # A byte-order mark (what some Windows editors write first) is not TOML; it is dropped.
        return tomllib.loads(path.read_bytes().decode("utf-8").removeprefix("\ufeff"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start}); TOML files must be UTF-8") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {str(path)!r} is not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{what} {str(path)!r} cannot be read: {exc.strerror or exc}") from exc


def merge(
    base: Mapping[str, Any], override: Mapping[str, Any], whole: Collection[str] = ("task_options",)
) -> dict[str, Any]:
    """Recursive merge of settings tables: tables merge, other values replace,
    and so do the tables named in ``whole`` (by default ``task_options``,
    which a task checks as a whole, so that one layer's options never mix
    with another's; pass ``whole=()`` to merge pieces of one layer)."""
    out = dict(base)
    for key, value in override.items():
        if key in out and isinstance(out[key], Mapping) and isinstance(value, Mapping) and key not in whole:
            out[key] = merge(out[key], value, whole)
        else:
            out[key] = value
    return out


def plain(value: Any) -> Any:
    """Plain data (dicts, lists, scalars) of nested mappings, tuples and arrays."""
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def close_match_hint(name: str, names: Collection[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``names``, or ``""``."""
    close = difflib.get_close_matches(name, list(names), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


# --------------------------------------------------------------------------- #
# Validators (for __post_init__)
# --------------------------------------------------------------------------- #
class SettingError(ConfigError):
    """A field of a settings dataclass has a bad value.

    Attributes:
        owner: the dataclass's name (``"MemoryConfig"``).
        name: the field (``"action_cost"``).
        reason: what is wrong (``"must be >= 0; got -1.0"``).
    """

    def __init__(self, owner: str, name: str, reason: str):
        super().__init__(f"{owner}.{name} {reason}")
        self.owner, self.name, self.reason = owner, name, reason


def _owner(obj) -> str:
    return type(obj).__name__


def require(obj, name: str, ok: bool, expected: str) -> None:
    """:class:`SettingError` ``"{Class}.{name} must be {expected}; got {value}"`` unless ``ok``."""
    if not ok:
        raise SettingError(_owner(obj), name, f"must be {expected}; got {getattr(obj, name)!r}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_finite(obj) -> None:
    """Every float field (and every float in a tuple field) of ``obj`` is finite."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        items = value if isinstance(value, tuple) else (value,)
        if any(isinstance(v, (float, np.floating)) and not math.isfinite(v) for v in items):
            raise SettingError(_owner(obj), f.name, f"must be a finite number; got {value!r}")


def check_positive(obj, *names: str) -> None:
    """The fields ``names`` are finite numbers ``> 0``."""
    for name in names:
        value = getattr(obj, name)
        require(obj, name, _is_number(value) and math.isfinite(value) and value > 0, "a finite number > 0")


def check_non_negative(obj, *names: str) -> None:
    """The fields ``names`` are finite numbers ``>= 0``."""
    for name in names:
        value = getattr(obj, name)
        require(obj, name, _is_number(value) and math.isfinite(value) and value >= 0, "a finite number >= 0")


def _number_text(value: float) -> str:
    """``1e6`` for 1000000.0, ``0.5`` for 0.5: a bound as a reader writes it."""
    return f"{value:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def check_at_most(obj, name: str, maximum: float, why: str = "") -> None:
    """The field ``name`` is at most ``maximum`` (``why`` says, in a few words,
    what the bound protects: ``"larger steps overflow"``)."""
    value = getattr(obj, name)
    reason = f" ({why})" if why else ""
    require(obj, name, _is_number(value) and value <= maximum, f"at most {_number_text(maximum)}{reason}")


def check_integer(obj, name: str, minimum: int | None = None, maximum: int | None = None) -> None:
    """The field ``name`` is an integer (not a bool), at least ``minimum`` and at most ``maximum``."""
    value = getattr(obj, name)
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    ok = ok and (minimum is None or value >= minimum) and (maximum is None or value <= maximum)
    bounds = [f">= {minimum}"] if minimum is not None else []
    bounds += [f"<= {maximum}"] if maximum is not None else []
    require(obj, name, ok, "an integer" + (" " + " and ".join(bounds) if bounds else ""))


def check_choice(obj, name: str, choices: Sequence[Any]) -> None:
    """The field ``name`` is one of ``choices``."""
    require(obj, name, getattr(obj, name) in tuple(choices), f"one of {', '.join(map(repr, choices))}")


# --------------------------------------------------------------------------- #
# Tables, key by key
# --------------------------------------------------------------------------- #
def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


class Table:
    """A table of settings read key by key (:func:`read_dataclass` reads every
    table through one); :meth:`done` rejects the keys not read.

    Args:
        data: the table (a mapping; anything else is an error).
        where: its path (``""`` at the top, ``"conditions[2]"`` below).
        source: what the table comes from, to start every message with
            (``"task file 'my.toml'"``; ``""`` for none).

    Every error is a :class:`ConfigError` naming the key's full path and what
    was expected.
    """

    def __init__(self, data: Any, where: str = "", source: str = ""):
        self.where = where
        self.source = source
        if not isinstance(data, Mapping):
            self.fail(where or "the file", f"must be a table; got {data!r}")
        self.data = dict(data)
        self.read: set[str] = set()

    def path(self, key: str) -> str:
        return _join(self.where, key)

    def fail(self, key_path: str, message: str) -> typing.NoReturn:
        prefix = f"{self.source}: " if self.source else ""
        raise ConfigError(f"{prefix}{key_path} {message}")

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

    def name(self, key_path: str, name: str, names: Sequence[str], what: str) -> None:
        """Fail unless ``name`` is one of ``names`` (the ``what``s of a model: joints, sites, ...)."""
        if name not in names:
            plural = f"{what[:-1]}ies" if what.endswith("y") else f"{what}s"
            self.fail(key_path, f"names {what} {name!r}, which the model does not have"
                      f"{close_match_hint(name, names)}; its {plural}: {list(names)}")

    def done(self, known: Collection[str] = ()) -> None:
        """Fail on the first key that was never read, naming the closest of
        the keys read and ``known`` (the keys this table may have)."""
        unknown = [k for k in self.data if k not in self.read]
        if unknown:
            key = unknown[0]
            valid = sorted(self.read | set(known))
            hint = close_match_hint(key, valid) or f"; valid keys here: {', '.join(valid)}"
            self.fail(self.path(key), f"is not a known key{hint}")


# --------------------------------------------------------------------------- #
# Dataclasses from tables
# --------------------------------------------------------------------------- #
def read_dataclass(cls, data: Any, where: str = "", source: str = ""):
    """A ``cls`` (a frozen dataclass) from the table ``data``: unknown keys,
    missing required keys, values of the wrong type and values its
    validators reject are :class:`ConfigError` naming the key's path under
    ``where``. Fields not in ``data`` keep their defaults."""
    table = Table(data, where, source)
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if table.has(f.name) or required:
            kwargs[f.name] = _convert(table, table.get(f.name, required=required), hints[f.name], table.path(f.name))
    table.done(known=[f.name for f in dataclasses.fields(cls) if f.init])
    try:
        return cls(**kwargs)
    except SettingError as exc:
        table.fail(table.path(exc.name), exc.reason)
    except ConfigError as exc:  # a check of the whole table
        if where:
            table.fail(where, str(exc))
        raise
    except (TypeError, ValueError) as exc:  # a check written without the validators above
        if where:
            table.fail(where, f"is not valid: {exc}")
        raise ConfigError(f"{table.source}: {exc}" if table.source else str(exc)) from exc


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` (plain TOML data) is of the kind ``hint`` converts."""
    origin = typing.get_origin(hint)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if dataclasses.is_dataclass(hint):
        return isinstance(value, (Mapping, hint))
    if origin in (Mapping, dict) or hint in (dict, Mapping):
        return isinstance(value, Mapping)
    if origin is tuple or hint is tuple:
        return isinstance(value, (list, tuple))
    if origin is Literal or hint is str:
        return isinstance(value, str)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return _is_number(value)
    return hint is Any


_KIND = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _kind(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) or origin in (Mapping, dict):
        return "a table"
    if origin is tuple:
        return "a list"
    return _KIND.get(hint, "a string" if origin is Literal else str(hint))


def _convert(table: Table, value: Any, hint: Any, where: str) -> Any:
    """``value`` as the type ``hint`` names (see :func:`read_dataclass`); NumPy
    arrays and scalars count as the lists and numbers they hold, and an
    instance of a dataclass hint is taken as it is (options given in Python)."""
    if isinstance(value, (np.ndarray, np.generic)):
        value = value.tolist()
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return value if isinstance(value, hint) else read_dataclass(hint, value, where, table.source)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        for arg in args:
            if _fits(value, arg):
                return _convert(table, value, arg, where)
        table.fail(where, f"must be {' or '.join(_kind(a) for a in args)}; got {value!r}")
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            table.fail(where, f"must be one of {', '.join(map(repr, allowed))}; got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            table.fail(where, f"must be a list; got {value!r}")
        args = typing.get_args(hint)
        if args and args[-1] is not Ellipsis and len(value) != len(args):
            table.fail(where, f"must have {len(args)} entries; got {len(value)}")
        item = args[0] if args else Any
        return tuple(_convert(table, v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (Mapping, dict) or hint in (dict, Mapping):
        if not isinstance(value, Mapping):
            table.fail(where, f"must be a table; got {value!r}")
        args = typing.get_args(hint)
        item = args[1] if len(args) == 2 else Any
        return {k: _convert(table, v, item, _join(where, k)) for k, v in value.items()}
    if hint is bool:
        if not isinstance(value, bool):
            table.fail(where, f"must be true or false; got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            table.fail(where, f"must be an integer; got {value!r}")
        return value
    if hint is float:
        if not _is_number(value) or not math.isfinite(value):
            table.fail(where, f"must be a finite number; got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            table.fail(where, f"must be a string; got {value!r}")
        return value
    return value
