"""How many threads a process may use (simulation batches, sweep workers).

At the bottom of the package, so that tasks (the MuJoCo batches) and
experiments (the sweep) share it without one importing the other."""

from __future__ import annotations

import os

SIM_THREADS_ENV = "MEMGPS_SIM_THREADS"
"""Environment variable: at most this many threads per MuJoCo batch (unset:
the usable CPUs). ``memgps sweep`` sets it to ``CPUs // workers`` in its
workers, so that parallel runs do not oversubscribe the cores."""


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
