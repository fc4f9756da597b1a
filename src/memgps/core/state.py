"""Saving and restoring the state of stateful objects, without pickle.

Every stateful object in memgps (the algorithms, the dynamics models, the GMM
priors, the policy linearizations, the policy) has ``state_dict()``, which
returns a *state tree*, and ``load_state_dict(tree)``, which puts it back. A
state tree is nested ``dict`` (string keys) and ``list`` / ``tuple`` of NumPy
arrays and plain scalars: ``int``, ``float``, ``bool``, ``str`` and ``None``.
Adding a field to an object's state is one line in each of the two methods.

:func:`save_tree` writes a tree to one ``.npz`` file, atomically: every array
is a member of the archive and the rest of the tree is JSON, stored as a
member too, so that one rename publishes all of it. :func:`load_tree` reads
it back with ``allow_pickle=False``: loading a file never runs code.

Also here: the same for immutable values (frozen dataclasses of arrays, e.g.
controllers and fitted dynamics) and for NumPy generators.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

TREE_MEMBER = "__tree__"
"""The archive member holding the JSON structure of the tree."""
ARRAY_KEY = "__array__"
"""In the JSON structure, ``{"__array__": name}`` stands for archive member ``name``."""


# --------------------------------------------------------------------------- #
# Tree <-> (JSON structure, arrays)
# --------------------------------------------------------------------------- #
def flatten_tree(tree: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """Split a state tree into a JSON-serializable structure and its arrays.

    Raises:
        TypeError: a value of another type, or a non-string key, naming its
            place in the tree (e.g. ``algorithm/linearizations/0/prior``).
    """
    arrays: dict[str, np.ndarray] = {}

    def walk(node: Any, where: str) -> Any:
        if isinstance(node, np.ndarray):
            if node.dtype.hasobject:  # NumPy would pickle these
                raise TypeError(f"state tree array at {where or '/'} has dtype object; expected numbers")
            name = f"a{len(arrays)}"
            arrays[name] = node
            return {ARRAY_KEY: name}
        if isinstance(node, np.generic):  # NumPy scalars become plain ones
            return node.item()
        if node is None or isinstance(node, (bool, int, float, str)):
            return node
        if isinstance(node, Mapping):
            out = {}
            for key, value in node.items():
                if not isinstance(key, str):
                    raise TypeError(f"state tree key {key!r} at {where or '/'} must be a string")
                if key == ARRAY_KEY:
                    raise TypeError(f"state tree key {ARRAY_KEY!r} at {where or '/'} is reserved")
                out[key] = walk(value, f"{where}/{key}")
            return out
        if isinstance(node, (list, tuple)):
            return [walk(value, f"{where}/{i}") for i, value in enumerate(node)]
        raise TypeError(
            f"state tree value at {where or '/'} has type {type(node).__name__}; expected a NumPy array, "
            "a plain scalar, None, or a dict or list of those"
        )

    return walk(tree, ""), arrays


def unflatten_tree(structure: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    """The inverse of :func:`flatten_tree` (tuples come back as lists)."""
    if isinstance(structure, dict):
        if set(structure) == {ARRAY_KEY}:
            return arrays[structure[ARRAY_KEY]]
        return {key: unflatten_tree(value, arrays) for key, value in structure.items()}
    if isinstance(structure, list):
        return [unflatten_tree(value, arrays) for value in structure]
    return structure


# --------------------------------------------------------------------------- #
# Files
# --------------------------------------------------------------------------- #
@contextmanager
def atomic_file(path: str | Path) -> Iterator[BinaryIO]:
    """A binary file to write ``path``'s new content into: a temporary file,
    renamed to ``path`` when the block ends without an error, so that readers
    (and a process killed mid-write) see the old or the new content, never a
    part. If the writing fails (a full disk, an error in the block), the
    temporary file is removed and ``path`` keeps its old content."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            yield file
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_file`)."""
    with atomic_file(path) as file:
        file.write(data.encode() if isinstance(data, str) else data)


def save_tree(path: str | Path, tree: Any) -> None:
    """Write a state tree to the ``.npz`` file ``path``, atomically."""
    structure, arrays = flatten_tree(tree)
    # allow_nan: NaN and inf are valid state (e.g. an unset bracket); Python's
    # JSON reads them back.
    text = json.dumps(structure, allow_nan=True)
    # Straight into the file: no in-memory copy of a checkpoint of tens of MB.
    with atomic_file(path) as file:
        np.savez(file, **{TREE_MEMBER: np.frombuffer(text.encode(), dtype=np.uint8)}, **arrays)


def load_tree(path: str | Path) -> Any:
    """Read a state tree written by :func:`save_tree`.

    Raises:
        ValueError: the file is not such an archive (truncated, corrupt, or
            another file), naming it and why (:func:`npz_refusal`).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
        structure = json.loads(bytes(arrays.pop(TREE_MEMBER)).decode())
        return unflatten_tree(structure, arrays)
    except (OSError, ValueError, KeyError, EOFError, UnicodeDecodeError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a memgps state file, or is damaged ({npz_refusal(exc)})") from exc


def npz_refusal(exc: BaseException) -> str:
    """Why ``np.load(..., allow_pickle=False)`` (or reading the archive's
    members) refused a file, in a few words: never NumPy's advice to load
    it with ``allow_pickle``, which would run whatever code the file holds."""
    text = str(exc).strip()
    if "Object arrays" in text:
        return "it holds an object array, which is pickled data: it was not loaded, and must not be loaded unsafely"
    if "pickle" in text:
        return ("it is not an .npz archive (NumPy would read it as pickled data): it was not loaded, "
                "and must not be loaded unsafely")
    if isinstance(exc, KeyError):
        return f"an .npz archive without the member {text}: not written by memgps"
    if isinstance(exc, EOFError) or not text:
        return "it is empty or truncated"
    first = text.splitlines()[0]
    return f"{type(exc).__name__}: {first}"


# --------------------------------------------------------------------------- #
# Values and generators
# --------------------------------------------------------------------------- #
def value_state(value: Any) -> dict[str, Any]:
    """The fields of a frozen dataclass of arrays and scalars (a controller,
    fitted dynamics, a quadratic term, a mixture), as a state tree."""
    return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}


def value_from_state(cls: type, state: Mapping[str, Any]):
    """Rebuild a dataclass written by :func:`value_state`."""
    return cls(**{f.name: state[f.name] for f in dataclasses.fields(cls) if f.init})


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """The bit generator's state (plain data: names and integers)."""
    return rng.bit_generator.state


def set_generator_state(rng: np.random.Generator, state: Mapping[str, Any]) -> None:
    """Put ``rng`` back into ``state`` (from :func:`generator_state`)."""
    rng.bit_generator.state = dict(state)


def optional(value: Any, convert=np.array) -> Any:
    """``convert(value)``, or ``None`` for ``None`` (for optional fields)."""
    return None if value is None else convert(value)


def record_state(record: Any) -> dict[str, Any]:
    """A frozen dataclass whose fields are value dataclasses (e.g. the local
    model an iteration optimized under), as a state tree."""
    return {f.name: value_state(getattr(record, f.name)) for f in dataclasses.fields(record)}


def record_from_state(cls: type, state: Mapping[str, Any]):
    """Rebuild a record written by :func:`record_state`; each field's class
    comes from ``cls``'s annotations."""
    import typing

    hints = typing.get_type_hints(cls)
    return cls(**{f.name: value_from_state(hints[f.name], state[f.name]) for f in dataclasses.fields(cls)})
