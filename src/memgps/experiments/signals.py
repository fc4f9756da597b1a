"""Stopping on SIGTERM and SIGHUP the way Ctrl-C stops.

Python turns SIGINT (Ctrl-C) into ``KeyboardInterrupt``, but SIGTERM (``kill``,
a scheduler, a sweep stopping its workers) and SIGHUP (a closed terminal)
end the process at once, leaving ``results.json`` saying ``"running"``.
Inside :func:`signals_interrupt` they raise :class:`Terminated`, a
``KeyboardInterrupt``, so every ``except KeyboardInterrupt`` that saves an
interrupted run handles them too.

A stop that lands inside a ctypes callback of llvmlite (numba compiling
the core's kernels, in a run's first iterations) would be printed and
dropped there ("Exception ignored on calling ctypes callback function"),
and the run would go on; such a stop is held instead and raised by
:func:`raise_held_stop`, which the runner calls before every iteration.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP arrived; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signum)  # args = (signum,): pickles, e.g. out of a pool worker
        self.signum = signum

    def __str__(self) -> str:
        return f"stopped by {signal.Signals(self.signum).name}"


def interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The stop behind ``exc``: ``exc`` itself or the exception it was raised
    from or during. A Ctrl-C while an extension module initializes (``import
    mujoco``) surfaces as ``ImportError: initialization failed`` raised from
    the ``KeyboardInterrupt``."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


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


_HELD: list[int] = []
"""The stop signal held back from a callback that would drop its exception."""


def _drops_exceptions(frame) -> bool:
    """Whether ``frame`` runs inside llvmlite (numba's compiler), whose ctypes
    callbacks print an exception raised in them and go on."""
    while frame is not None:
        if "llvmlite" in frame.f_code.co_filename:
            return True
        frame = frame.f_back
    return False


def _stop(signum: int) -> KeyboardInterrupt:
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def raise_held_stop() -> None:
    """Raise the stop held back by :func:`signals_interrupt`, if any."""
    if _HELD:
        raise _stop(_HELD.pop())


@contextmanager
def signals_interrupt() -> Iterator[None]:
    """Within the block, Ctrl-C raises ``KeyboardInterrupt`` and SIGTERM and
    SIGHUP raise :class:`Terminated` in the main thread; one that arrives
    inside llvmlite is held for :func:`raise_held_stop`. Only the first
    SIGTERM or SIGHUP raises: repeats are ignored, so that the cleanup the
    first one starts (saving results, drawing plots) can finish. Outside the
    main thread (where Python cannot install handlers) this does nothing."""

    def handler(signum, frame):
        if signum != signal.SIGINT:
            for sig in STOP_SIGNALS:
                signal.signal(sig, signal.SIG_IGN)
        if _drops_exceptions(frame):
            if not _HELD:
                _HELD.append(signum)
            return
        raise _stop(signum)

    _HELD.clear()
    with _handling((signal.SIGINT, *STOP_SIGNALS), handler):
        yield


@contextmanager
def stops_held() -> Iterator[None]:
    """Within the block, Ctrl-C, SIGTERM and SIGHUP are held and delivered
    when it ends. For imports of extension modules (mujoco, torch): an
    exception raised inside their initialization comes out as
    ``ImportError: initialization failed`` or ``ctypes.ArgumentError`` (both
    seen on a Ctrl-C 0.9 s into ``memgps train``), not as the
    ``KeyboardInterrupt`` that ends a command cleanly.

    Two holds: the main thread's signal mask blocks the signals (so none
    interrupts C code there), and :func:`deferred_stop` holds one that
    another thread received, which the kernel hands a process-wide signal to
    when the main thread blocks it, and which Python would otherwise turn
    into an exception in the main thread, inside the block. Outside the main
    thread nothing changes; without ``pthread_sigmask`` only the second hold
    applies."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    masked = _blocked((signal.SIGINT, *STOP_SIGNALS)) if hasattr(signal, "pthread_sigmask") else nullcontext()
    with deferred_stop(), masked:
        yield


@contextmanager
def _blocked(signals) -> Iterator[None]:
    """``signals`` blocked by this thread's signal mask within the block."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, set(signals))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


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
