"""Reading any policy file back, whatever kind of policy wrote it.

``policy.pt`` names its kind (``"lstm"``, ``"hybrid"``, ``"linear"``); files
without one were written by the MLP (every format before the recurrent
policies existed).
"""

from __future__ import annotations

from pathlib import Path

from memgps.policies.gaussian import GaussianMLPPolicy, policy_from_file, read_policy_state

POLICY_KINDS: tuple[str, ...] = ("mlp", "lstm", "hybrid", "linear")


def policy_class(kind: str) -> type:
    """The class that reads policy files of ``kind``."""
    if kind == "mlp":
        return GaussianMLPPolicy
    if kind in ("lstm", "hybrid"):
        from memgps.policies.recurrent import GaussianRecurrentPolicy

        return GaussianRecurrentPolicy
    if kind == "linear":
        from memgps.policies.linear import LinearGaussianPolicy

        return LinearGaussianPolicy
    raise ValueError(f"unknown policy kind {kind!r}; expected one of {', '.join(POLICY_KINDS)}")


def load_policy_file(path: str | Path):
    """The policy in ``path`` (``weights_only`` loading; errors name the file)."""
    state = read_policy_state(path)
    kind = state.get("kind", "mlp")
    try:
        cls = policy_class(kind)
    except ValueError as exc:
        raise ValueError(f"{path} is not a memgps policy file ({exc})") from exc
    return policy_from_file(cls, path, state)
