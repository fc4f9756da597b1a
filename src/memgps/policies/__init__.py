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
]

_LAZY = {
    "GaussianMLPPolicy": "memgps.policies.gaussian",
    "TrainReport": "memgps.policies.gaussian",
    "GaussianRecurrentPolicy": "memgps.policies.recurrent",
    "LinearGaussianPolicy": "memgps.policies.linear",
    "load_policy_file": "memgps.policies.files",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'memgps.policies' has no attribute {name!r}")
