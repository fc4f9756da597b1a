"""Settings of the neural-network policies (no torch import here)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PolicyConfig:
    """A Gaussian policy ``pi([u; a] | [o; h]) = N(mu_theta([o; h]), diag(var))``.

    Attributes:
        hidden_sizes: widths of the ReLU hidden layers of the mean network
            (the paper: ``(10,)`` for navigation, ``(40, 40)`` for manipulation).
        init_var: action variance before the first training call.
        train_iterations: Adam steps per training call (the network is
            warm-started across calls, never re-initialized).
        batch_size: rows per Adam step (0: all rows).
        learning_rate: Adam step size.
        weight_decay: ``0.5 * weight_decay * |theta|^2`` added to the loss.
        obs_std_floor: physical observation dimensions are standardized with
            statistics frozen at the first training call; their standard
            deviation is floored at this value.
        memory_input_scale: memory inputs ``h`` are multiplied by this fixed
            factor instead of being standardized: memory is nearly constant
            early in training, and standardizing it would blow it up.
        init_weight_std: standard deviation of the initial weights (biases start at 0).
        weight_clip: row weights (BADMM's ``nu_t``) are scaled to mean 1 and
            clipped at this multiple of their median, so that a few large
            ``nu_t`` cannot dominate (the reference's rule, 2); 0 keeps them unclipped.
    """

    hidden_sizes: tuple[int, ...] = (40, 40)
    init_var: float = 0.1
    train_iterations: int = 500
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 5e-3
    obs_std_floor: float = 1e-3
    memory_input_scale: float = 1.0
    init_weight_std: float = 0.1
    weight_clip: float = 2.0

    def __post_init__(self) -> None:
        for name in ("init_var", "learning_rate", "weight_decay", "obs_std_floor", "memory_input_scale",
                     "init_weight_std"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PolicyConfig.{name} must be finite; got {getattr(self, name)!r}")
        if any(int(h) < 1 for h in self.hidden_sizes):
            raise ValueError(f"PolicyConfig.hidden_sizes must be positive; got {self.hidden_sizes}")
        for name in ("init_var", "learning_rate", "obs_std_floor", "memory_input_scale", "init_weight_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PolicyConfig.{name} must be > 0; got {getattr(self, name)}")
        if self.train_iterations < 1:
            raise ValueError(f"PolicyConfig.train_iterations must be >= 1; got {self.train_iterations}")
        if self.batch_size < 0:
            raise ValueError(f"PolicyConfig.batch_size must be >= 0; got {self.batch_size}")
        if not self.weight_decay >= 0:
            raise ValueError(f"PolicyConfig.weight_decay must be >= 0; got {self.weight_decay}")
        if not (self.weight_clip == 0 or self.weight_clip >= 1):
            raise ValueError(f"PolicyConfig.weight_clip must be 0 (no clipping) or >= 1; got {self.weight_clip}")
