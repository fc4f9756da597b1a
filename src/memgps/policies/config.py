"""Settings of the neural-network policies (no torch import here)."""

from __future__ import annotations

from dataclasses import dataclass

from memgps.settings import check_at_most, check_finite, check_integer, check_non_negative, check_positive, require


MAX_LEARNING_RATE = 1.0
"""The largest Adam step size: Adam moves every weight by about
``learning_rate`` per step, so at 1 a step is already ten times the initial
weights' scale (``init_weight_std`` 0.1); 1e10 broke the fitted policy's
Cholesky factor and 1e300 made its outputs non-finite."""

MAX_INIT_WEIGHT_STD = 1.0
"""The largest initial weight scale: a layer multiplies its inputs' scale by
about ``init_weight_std * sqrt(width)``, so at 1 a 40-wide network's initial
actions are already 40 times its inputs (its distances diverged), at 10 they
were 1e49 and at 1e10 not finite."""

MAX_MEMORY_INPUT_SCALE = 1e3
"""The largest factor on memory inputs: memory values are of the order of
the teachers' writes (standard deviation 0.03-0.3), so 1e3 already makes
them larger than any observation; at 1e10 the rollouts' distances were 1e104
and at 1e308 not finite."""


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
        learning_rate: Adam step size; at most 1 (Adam moves every weight by
            about this much per step; :data:`MAX_LEARNING_RATE`).
        learning_rate_decay: the GPS algorithms (BADMM, MDGPS) lower the step
            size log-linearly over a run, from ``learning_rate`` at the first
            iteration to ``learning_rate * learning_rate_decay`` at the last
            (:meth:`learning_rate_at`); in (0, 1], 1 keeps it constant (the
            library's default, the reference's behaviour). Every iteration
            refits the warm-started network to 5 new samples per condition;
            once the teachers have settled, full steps mostly fit those
            samples' noise, and a policy can lose, in one iteration, a
            condition it held for many (task files use 0.1,
            :data:`memgps.tasks.registry.FILE_TASK_DEFAULTS`).
        weight_decay: ``0.5 * weight_decay * |theta|^2`` added to the loss.
        obs_std_floor: physical observation dimensions are standardized with
            statistics frozen at the first training call; their standard
            deviation is floored at this value.
        memory_input_scale: memory inputs ``h`` are multiplied by this fixed
            factor instead of being standardized: memory is nearly constant
            early in training, and standardizing it would blow it up. At most
            1e3 (:data:`MAX_MEMORY_INPUT_SCALE`).
        init_weight_std: standard deviation of the initial weights of the
            feedforward layers (biases start at 0); at most 1, beyond which the
            initial outputs blow up layer by layer (:data:`MAX_INIT_WEIGHT_STD`).
        lstm_size: width of the LSTM layer of the recurrent policies
            (methods ``lstm`` and ``hybrid``); 0 means the width of the first
            hidden layer. ``lstm``: the LSTM replaces the first hidden layer;
            ``hybrid``: it runs beside a ReLU layer of the first hidden width,
            the two outputs concatenated (the paper's Fig. 2).
        sequence_batch_size: trajectories per Adam step of the recurrent
            policies, each trained through time over its whole length (0: all
            trajectories); ``batch_size`` is the feedforward policies' rows.
        max_grad_norm: recurrent policies: clip the gradient's norm to this
            value before each Adam step (0: no clipping). Backpropagation
            through time can produce rare huge gradients.
        weight_clip: row weights (BADMM's ``nu_t``) are scaled to mean 1 and
            clipped at this multiple of their median, so that a few large
            ``nu_t`` cannot dominate (the reference's rule, 2); 0 keeps them unclipped.
    """

    hidden_sizes: tuple[int, ...] = (40, 40)
    init_var: float = 0.1
    train_iterations: int = 500
    batch_size: int = 128
    learning_rate: float = 1e-3
    learning_rate_decay: float = 1.0
    weight_decay: float = 5e-3
    obs_std_floor: float = 1e-3
    memory_input_scale: float = 1.0
    init_weight_std: float = 0.1
    weight_clip: float = 2.0
    lstm_size: int = 0
    sequence_batch_size: int = 0
    max_grad_norm: float = 0.0

    def __post_init__(self) -> None:
        check_finite(self)
        require(self, "hidden_sizes", all(int(h) >= 1 for h in self.hidden_sizes), "a list of positive widths")
        check_positive(self, "init_var", "learning_rate", "obs_std_floor", "memory_input_scale", "init_weight_std")
        check_at_most(self, "learning_rate", MAX_LEARNING_RATE, "Adam moves every weight by about this much per step")
        require(self, "learning_rate_decay", 0.0 < self.learning_rate_decay <= 1.0,
                "in (0, 1]: the factor the step size falls by over a run (1: constant)")
        check_at_most(self, "init_weight_std", MAX_INIT_WEIGHT_STD, "larger initial weights blow the outputs up layer by layer")
        check_at_most(self, "memory_input_scale", MAX_MEMORY_INPUT_SCALE, "memory inputs would dwarf every observation")
        check_integer(self, "train_iterations", minimum=1)
        check_integer(self, "batch_size", minimum=0)
        check_non_negative(self, "weight_decay", "max_grad_norm")
        require(self, "weight_clip", self.weight_clip == 0 or self.weight_clip >= 1, "0 (no clipping) or >= 1")
        check_integer(self, "lstm_size", minimum=0)
        check_integer(self, "sequence_batch_size", minimum=0)

    def learning_rate_at(self, progress: float) -> float:
        """The Adam step size at ``progress`` in [0, 1] through a run:
        ``learning_rate * learning_rate_decay ** progress``."""
        return self.learning_rate * self.learning_rate_decay ** min(max(progress, 0.0), 1.0)

    @property
    def lstm_width(self) -> int:
        """The LSTM layer's width: ``lstm_size``, or the first hidden layer's."""
        return int(self.lstm_size) or int(self.hidden_sizes[0])
