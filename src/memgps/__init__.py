"""memgps: guided policy search with continuous memory states.

Zhang, McCarthy, Finn, Levine, Abbeel, "Learning Deep Neural Network Policies
with Continuous Memory States", ICRA 2016.

* :mod:`memgps.core` -- the numeric core (NumPy/SciPy only);
* :mod:`memgps.policies` -- neural-network policies (the only PyTorch code);
* :mod:`memgps.algorithms` -- trajectory optimization alone and BADMM GPS;
* :mod:`memgps.tasks` -- Gymnasium environments (``memgps/Nav2D-v0``, ``memgps/PegSort-v0``,
  ``memgps/Cubby-v0``);
* :mod:`memgps.experiments` -- configs, the runner, plots and the ``memgps`` CLI.

Heavy modules load on first use, so ``import memgps.core`` stays light.
"""

from __future__ import annotations

import os as _os
import signal as _signal
import sys as _sys

__version__ = "0.1.0"


def _defer_ctrl_c_if_cli() -> bool:
    """Started as the ``memgps`` command: hold Ctrl-C (SIGINT) back while the
    package imports. The command's ``main()`` releases it inside its handler,
    so an early Ctrl-C ends it with "interrupted", not an import traceback.
    Library use (any other program) is untouched."""
    argv0 = (getattr(_sys, "argv", None) or [""])[0]
    if _os.path.basename(argv0) != "memgps" or not hasattr(_signal, "pthread_sigmask"):
        return False
    _signal.pthread_sigmask(_signal.SIG_BLOCK, {_signal.SIGINT})
    return True


_SIGINT_DEFERRED = _defer_ctrl_c_if_cli()

_LAZY = {
    "load_policy": ("memgps.experiments.runner", "load_policy"),
    "TrainedPolicy": ("memgps.experiments.evaluation", "TrainedPolicy"),
    "rollout_policy_in_env": ("memgps.experiments.evaluation", "rollout_policy_in_env"),
    "evaluate_run": ("memgps.experiments.generalization", "evaluate_run"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'memgps' has no attribute {name!r}")


try:  # Registration is by entry-point string: it imports neither torch nor mujoco.
    from memgps.tasks.registry import register_envs as _register_envs

    _register_envs()
except ImportError:  # pragma: no cover - gymnasium is a hard dependency
    pass
