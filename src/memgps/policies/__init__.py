"""Neural-network policies (the only PyTorch code in memgps).

``PolicyConfig`` imports without torch; the policy classes load torch when
first used.
"""

from memgps.policies.config import PolicyConfig

__all__ = ["PolicyConfig", "GaussianMLPPolicy", "TrainReport"]


def __getattr__(name):
    if name in ("GaussianMLPPolicy", "TrainReport"):
        from memgps.policies import gaussian

        return getattr(gaussian, name)
    raise AttributeError(f"module 'memgps.policies' has no attribute {name!r}")
