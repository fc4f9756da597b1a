"""Policies: the MLP and the recurrent networks (the only PyTorch code in
memgps), and the linear-Gaussian policy of RWR (NumPy).

``PolicyConfig`` and the protocol of :mod:`memgps.policies.base` import without
torch; the policy classes load torch when first used.
"""

from memgps.policies.base import GaussianPolicy, is_sequence_policy
from memgps.policies.config import PolicyConfig

__all__ = [
    "PolicyConfig",
    "GaussianPolicy",
    "is_sequence_policy",
    "GaussianMLPPolicy",
    "GaussianRecurrentPolicy",
    "LinearGaussianPolicy",
    "TrainReport",
    "load_policy_file",
    "save_policy_file",
    "make_policy",
]

_LAZY = {
    "GaussianMLPPolicy": "memgps.policies.gaussian",
    "TrainReport": "memgps.policies.gaussian",
    "GaussianRecurrentPolicy": "memgps.policies.recurrent",
    "LinearGaussianPolicy": "memgps.policies.linear",
    "load_policy_file": "memgps.policies.files",
    "save_policy_file": "memgps.policies.files",
}


def make_policy(kind: str, layout, config: PolicyConfig, seed: int, torch_threads: int = 1, variance=None):
    """A fresh policy of ``kind`` (a key of :data:`memgps.policies.files.POLICY_KINDS`)
    for a task's memory ``layout`` (a :class:`~memgps.core.memory.MemoryLayout`):
    ``kind``'s class's ``build(kind, layout, config, seed, torch_threads, variance)``.
    ``variance``: the initial action variance (None: the class's own)."""
    from memgps.policies.files import policy_class

    return policy_class(kind).build(kind, layout, config, seed, torch_threads=torch_threads, variance=variance)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'memgps.policies' has no attribute {name!r}")
