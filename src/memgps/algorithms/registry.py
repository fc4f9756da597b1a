"""The training methods: per method, which algorithm, which policy, which defaults.

A *method* is what ``--method`` names: an algorithm (a class following
:class:`Algorithm`) trained with a kind of policy, with or without memory
states, and the run settings it needs by default. Adding an algorithm is
its own module plus one line in :data:`METHODS` (or one
:func:`register_method` call from your own code); the runner, the CLI and
the configs know methods only through this table.

Algorithms are named by ``"module:Class"`` and imported on first use, so this
module stays light (no torch, no MuJoCo).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from memgps.errors import ConfigError
from memgps.settings import close_match_hint


class Algorithm(Protocol):
    """What the runner needs of a training algorithm.

    Its class has ``build(config, task, layout, policy_kind)``, a classmethod
    making it for a run (``config`` a
    :class:`~memgps.experiments.config.RunConfig`, ``layout`` the task's
    :class:`~memgps.core.memory.MemoryLayout`, ``policy_kind`` what the
    method's :attr:`Method.policy` names). One iteration of a run is::

        samples = algorithm.sample(rng)
        info = algorithm.iteration(samples)
        record = algorithm.iteration_record(info)   # into results.json

    Attributes:
        controllers: the linear-Gaussian teachers ``(M, ...)`` on the
            augmented system, or None (an algorithm without teachers).
        delivered_policy: the policy a run evaluates and saves after each
            iteration, or None (then the teachers' means are evaluated).
        clock: a :class:`~memgps.timing.Stopwatch` of where the time went.
    """

    controllers: Any
    delivered_policy: Any
    clock: Any

    def sample(self, rng) -> Any: ...

    def iteration(self, samples) -> dict: ...

    def iteration_record(self, info: dict) -> dict: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass(frozen=True)
class Method:
    """A registered training method.

    Attributes:
        name: what ``--method`` says.
        algorithm: ``"module:Class"`` of its :class:`Algorithm`.
        policy: the kind of policy it trains (``"mlp"``, ``"lstm"``,
            ``"hybrid"``, ``"linear"``; see :func:`memgps.policies.make_policy`),
            a setting that names one (``"rwr.policy"``), or None (no policy).
        memory: whether its policy reads and writes memory states
            (``memory.dim`` of them; otherwise none).
        description: one line for ``memgps methods``.
        defaults: run settings of this method, above the task's defaults.
    """

    name: str
    algorithm: str
    policy: str | None
    memory: bool
    description: str
    defaults: Mapping[str, Any] = field(default_factory=dict)

    def algorithm_class(self) -> type:
        module, cls = self.algorithm.split(":")
        return getattr(importlib.import_module(module), cls)

    @property
    def replaces_conditions(self) -> bool:
        """Whether its algorithm can start some conditions afresh
        (``replace_conditions``: teachers and a policy; ``fresh_conditions``)."""
        return hasattr(self.algorithm_class(), "replace_conditions")

    def policy_kind(self, config) -> str | None:
        """The policy this method trains in the run ``config``."""
        if self.policy is None or "." not in self.policy:
            return self.policy
        value = config
        for part in self.policy.split("."):
            value = getattr(value, part)
        return value

    def build(self, config, task, layout) -> Algorithm:
        """The algorithm of the run ``config`` on ``task``."""
        return self.algorithm_class().build(config, task, layout, self.policy_kind(config))


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> None:
    """Add (or replace) a method."""
    METHODS[method.name] = method


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}{close_match_hint(name, METHODS)}; methods: {', '.join(METHODS)}")
    return METHODS[name]


def counterpart(name: str, *, algorithm: str | None = None, policy: str | None = None,
                memory: bool | None = None) -> str | None:
    """The registered method like method ``name`` but trained by
    ``algorithm``, training ``policy``, with or without ``memory`` (each
    defaulting to ``name``'s own), or None if none is registered:
    ``counterpart("memory", memory=False)`` is ``"feedforward"``,
    ``counterpart("memory", algorithm=MDGPS)`` is ``"mdgps"``."""
    method = get_method(name)
    want = (method.algorithm if algorithm is None else algorithm, method.policy if policy is None else policy,
            method.memory if memory is None else memory)
    return next((m.name for m in METHODS.values() if (m.algorithm, m.policy, m.memory) == want), None)


BADMM = "memgps.algorithms.badmm:BADMMAlgorithm"
MDGPS = "memgps.algorithms.mdgps:MDGPSAlgorithm"
MDGPS_DEFAULTS: dict[str, Any] = {
    "policy": {"train_iterations": 1200},
    "sampling": {"samples_per_condition": 10},
    "trajopt": {"min_step_mult": 0.1},
}
"""What MDGPS needs beyond the tasks' settings (measured on tuning seeds,
docs/algorithm.md): its S-step is the only policy update of an iteration,
so it gets the policy training BADMM spreads over its 4 inner iterations
(1,200 Adam steps); the policy's linearization, the centre of every KL step,
is fitted from twice the samples; and the step multiplier stops at 0.1,
since the predicted gain of a step exceeds what the policy realizes of it
and the step would otherwise shrink to nothing."""

for _method in (
    Method("memory", BADMM, "mlp", True, "BADMM guided policy search, an MLP with memory states (the paper's method)"),
    Method("feedforward", BADMM, "mlp", False, "the same, without memory states"),
    Method("lstm", BADMM, "lstm", False, "the same BADMM loop training an LSTM policy through time"),
    Method("hybrid", BADMM, "hybrid", False, "the same, a ReLU and an LSTM branch side by side (the paper's Fig. 2)"),
    # RWR's iterations are cheap (no dynamics, no trajectory optimization),
    # so it runs more of them; the results figure compares methods at equal
    # samples, so the longer run only extends its curve.
    Method("rwr", "memgps.algorithms.rwr:RWRAlgorithm", "rwr.policy", True,
           "reward-weighted regression of a policy with memory states (no teachers)", {"iterations": 50}),
    Method("trajopt", "memgps.algorithms.trajopt:TrajOptAlgorithm", None, False,
           "linear-Gaussian teachers alone (trajectory optimization, no policy)"),
    Method("mdgps", MDGPS, "mlp", True, "mirror descent guided policy search (MDGPS), an MLP with memory states",
           MDGPS_DEFAULTS),
    Method("mdgps_feedforward", MDGPS, "mlp", False, "the same MDGPS, without memory states", MDGPS_DEFAULTS),
    Method("mdgps_lstm", MDGPS, "lstm", False, "the same MDGPS loop training an LSTM policy through time",
           MDGPS_DEFAULTS),
):
    register_method(_method)
