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


def make_policy(kind: str, layout, config: PolicyConfig, seed: int, torch_threads: int = 1):
    """A fresh network of ``kind`` for a task's memory ``layout`` (a
    :class:`~memgps.core.memory.MemoryLayout`): ``"mlp"``, the Gaussian MLP on
    ``[o; h]`` (NumPy), or ``"lstm"`` / ``"hybrid"``, the recurrent networks
    (PyTorch, limited to ``torch_threads`` threads, torch's generator seeded).
    RWR's ``"linear"`` policy starts from its teachers' variance and is built
    by RWR itself."""
    if kind == "mlp":
        from memgps.policies.gaussian import GaussianMLPPolicy

        return GaussianMLPPolicy(layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim, config, seed=seed)
    if kind in ("lstm", "hybrid"):
        import torch

        from memgps.policies.recurrent import GaussianRecurrentPolicy

        torch.set_num_threads(torch_threads)
        torch.manual_seed(seed)
        return GaussianRecurrentPolicy(layout.aug_obs_dim, layout.aug_action_dim, config, seed=seed, architecture=kind)
    raise ValueError(f"make_policy builds 'mlp', 'lstm' or 'hybrid' networks; got {kind!r}")


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'memgps.policies' has no attribute {name!r}")
