"""Stopping on SIGTERM and SIGHUP the way Ctrl-C stops.

Python turns SIGINT (Ctrl-C) into ``KeyboardInterrupt``, but SIGTERM (``kill``,
a scheduler, a sweep stopping its workers) and SIGHUP (a closed terminal)
end the process at once, leaving ``results.json`` saying ``"running"``.
Inside :func:`signals_interrupt` they raise :class:`Terminated`, a
``KeyboardInterrupt``, so every ``except KeyboardInterrupt`` that saves an
interrupted run handles them too.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signum)  # args = (signum,): pickles, e.g. out of a pool worker
        self.signum = signum

    def __str__(self) -> str:
        return f"stopped by {signal.Signals(self.signum).name}"


def exit_code(exc: KeyboardInterrupt) -> int:
    """The shell's convention, ``128 + signal``: 130 for Ctrl-C, 143 for SIGTERM."""
    return 128 + (exc.signum if isinstance(exc, Terminated) else signal.SIGINT)


@contextmanager
def _handling(signals, handler) -> Iterator[dict | None]:
    """``handler`` for ``signals`` within the block, the previous handlers
    restored after; yields those (``None`` outside the main thread, where
    Python cannot install handlers and nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield previous
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextmanager
def signals_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :class:`Terminated` in the
    main thread. Only the first one raises: repeats are ignored, so that the
    cleanup the first one starts (saving results, drawing plots) can finish.
    Outside the main thread (where Python cannot install handlers) this does
    nothing."""

    def handler(signum, frame):
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        raise Terminated(signum)

    with _handling(STOP_SIGNALS, handler):
        yield


@contextmanager
def deferred_stop() -> Iterator[None]:
    """Within the block, Ctrl-C, SIGTERM and SIGHUP are held back and take
    effect (with whatever handler was installed before) when it ends.

    Used around the writing of an iteration's files, so that a stop lands
    either before the iteration is recorded or after its checkpoint is on
    disk, never between ``results.json`` and ``checkpoint.npz``. Outside the
    main thread this does nothing."""
    pending: list[int] = []

    def hold(signum, frame):
        if not pending:
            pending.append(signum)

    with _handling((signal.SIGINT, *STOP_SIGNALS), hold) as previous:
        yield
    if pending:
        signum = pending[0]
        old = previous[signum]
        if callable(old):
            old(signum, None)
        elif old == signal.SIG_DFL:
            signal.raise_signal(signum)
