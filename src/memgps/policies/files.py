"""Policy files: one format for every kind of policy, read by one loader.

A policy file is a state tree of :mod:`memgps.core.state` (an ``.npz`` of
arrays plus a JSON member; no pickle, so loading one never runs code, and
saving a NumPy policy needs no torch)::

    {"format": 4, "kind": "mlp" | "lstm" | "hybrid" | "linear",
     "obs_dim": ..., "action_dim": ..., "memory_dim": ...,
     ...what the kind needs to rebuild the policy (its settings, weights,
     variance and input normalization; not its optimizer, which lives in
     run checkpoints)}

Each policy class writes its part with ``file_state()`` and is rebuilt by
``from_file_state(tree)``; :func:`save_policy_file` and
:func:`load_policy_file` are the only readers and writers.

Run folders written before this format hold ``policy.pt``, a ``torch.save``
file of formats 1-3 (see :func:`read_legacy_policy_file`); they still load,
unpickling tensors and plain data only.
"""

from __future__ import annotations

import importlib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from memgps.core.state import TREE_MEMBER, load_tree, save_tree

POLICY_FILE_FORMAT = 4

POLICY_KINDS: dict[str, str] = {
    "mlp": "memgps.policies.gaussian:GaussianMLPPolicy",
    "lstm": "memgps.policies.recurrent:GaussianRecurrentPolicy",
    "hybrid": "memgps.policies.recurrent:GaussianRecurrentPolicy",
    "linear": "memgps.policies.linear:LinearGaussianPolicy",
}
"""The class of each kind of policy: it builds fresh ones
(:func:`memgps.policies.make_policy`) and rebuilds them from files (loaded
on first use: the recurrent policies import torch)."""


def register_policy(kind: str, target: str) -> None:
    """Add a kind of policy: ``target`` is ``"module:Class"`` of a class with
    the protocol of :mod:`memgps.policies.base`, a classmethod
    ``build(kind, layout, config, seed, torch_threads, variance)`` and
    ``file_state()`` / ``from_file_state()`` (its files say ``kind``)."""
    POLICY_KINDS[kind] = target


def policy_class(kind: str) -> type:
    """The class that reads policy files of ``kind``."""
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; expected one of {', '.join(POLICY_KINDS)}")
    module, name = POLICY_KINDS[kind].split(":")
    return getattr(importlib.import_module(module), name)


def save_policy_file(policy, path: str | Path) -> None:
    """Write ``policy`` (any memgps policy) to ``path``, atomically."""
    save_tree(path, {"format": POLICY_FILE_FORMAT, **policy.file_state()})


def load_policy_file(path: str | Path):
    """The policy in ``path`` (this format, or a legacy ``policy.pt``).

    Raises:
        ValueError: naming the file, if it is missing, empty, truncated,
            corrupt, not a memgps policy, or holds anything but arrays and
            plain data.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} is not a memgps policy file (no such file)")
    state = load_tree(path) if _is_state_tree(path) else read_legacy_policy_file(path)
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a memgps policy file (it holds a {type(state).__name__}, not a table)")
    try:
        return policy_class(state.get("kind", "mlp")).from_file_state(state)
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
        raise ValueError(f"{path} is not a memgps policy file ({_first_line(exc)})") from exc


def _is_state_tree(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as archive:
            return f"{TREE_MEMBER}.npy" in archive.namelist()
    except (zipfile.BadZipFile, OSError):
        return False


def read_legacy_policy_file(path: Path) -> dict[str, Any]:
    """A ``policy.pt`` of formats 1-3 (``torch.save``) as a tree of this format.

    Only tensors, plain data and NumPy's float64 array reconstruction are
    unpickled (``weights_only=True`` with that one allowance, which format 1
    needs); anything else is refused. Format 3 held the MLP's weights as a
    list of ``(in, out)`` / ``(out,)`` tensors, formats 1 and 2 a torch
    ``nn.Sequential`` state dict (weights ``(out, in)``).
    """
    import torch

    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            state = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises many types (pickle, zip, EOF, runtime)
        raise ValueError(
            f"{path} is not a memgps policy file, or is damaged ({_refusal(exc)}); "
            "it was not loaded (it must not be loaded unsafely)"
        ) from None
    if not isinstance(state, dict):
        return state
    state = {k: _numpy(v) for k, v in state.items()}
    if "net" in state and "params" not in state:
        net = state.pop("net")
        names = sorted({k.rsplit(".", 1)[0] for k in net}, key=int)
        state["params"] = [a for n in names for a in (_numpy(net[f"{n}.weight"]).T, _numpy(net[f"{n}.bias"]))]
    if isinstance(state.get("config"), dict):
        config = dict(state["config"])
        if config.pop("fast_gradient", False):
            raise ValueError(f"{path} was trained with policy.fast_gradient, which this version no longer has")
        state["config"] = config
    return state


def _numpy(value: Any) -> Any:
    """Tensors (and lists of them) as NumPy arrays, the rest unchanged."""
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    if isinstance(value, list):
        return [_numpy(v) for v in value]
    return value


def _numpy_array_globals() -> list:
    """What format-1 files need besides tensors: NumPy's float64 array
    reconstruction, which builds arrays from bytes and runs no other code."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core.multiarray import _reconstruct
    names = [_reconstruct, (_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype]
    return names + [np.dtypes.Float64DType] if hasattr(np, "dtypes") else names


_TORCH_ADVICE = ("weights_only", "Weights only load failed", "Check the documentation", "Please file an issue",
                 "safe_globals", "trust")
"""Sentences of torch's refusals that advise loading the file anyway (with
``weights_only=False``, which runs any code in it, or by allowing more
globals): never shown, the file must not be loaded unsafely."""


def _refusal(exc: BaseException) -> str:
    """Why torch refused a file: the first sentence of its unpickler's reason
    (``Unsupported global: GLOBAL os.system ...``), never its advice to load
    the file unsafely (:data:`_TORCH_ADVICE`); else the exception's type."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc))  # torch bolds its advice with terminal escapes
    for line in text.splitlines():
        line = line.split("WeightsUnpickler error:", 1)[-1].strip()
        sentence = line.split(". ", 1)[0].strip().rstrip(".")
        if sentence and not any(a in sentence for a in _TORCH_ADVICE):
            return sentence
    return f"torch could not read it: {type(exc).__name__}" if not isinstance(exc, EOFError) else "it is empty or truncated"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def normalization_state(policy) -> dict[str, Any]:
    """The fields every policy's file shares: variance, input normalization,
    training calls so far."""
    return {
        "variance": np.array(policy.variance, dtype=np.float64),
        "obs_shift": policy.obs_shift.copy(),
        "obs_scale": policy.obs_scale.copy(),
        "normalization_frozen": bool(policy.normalization_frozen),
        "updates": int(policy.updates),
    }


def set_normalization_state(policy, state: dict[str, Any]) -> None:
    """Put :func:`normalization_state`'s fields back into ``policy``."""
    policy.variance = np.array(state["variance"], dtype=np.float64)
    policy.obs_shift = np.array(state["obs_shift"], dtype=np.float64)
    policy.obs_scale = np.array(state["obs_scale"], dtype=np.float64)
    policy.normalization_frozen = bool(state["normalization_frozen"])
    policy.updates = int(state["updates"])
