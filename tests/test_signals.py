"""Stop signals: SIGTERM raises like Ctrl-C inside ``signals_interrupt``, and
``deferred_stop`` holds any stop back until its block ends (the runner's
iteration files are written inside one)."""

import os
import time
import signal

import pytest

from memgps.experiments.signals import Terminated, deferred_stop, signals_interrupt


def test_sigterm_raises_terminated_inside_signals_interrupt():
    with pytest.raises(Terminated) as info, signals_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)
    assert info.value.signum == signal.SIGTERM


@pytest.mark.parametrize("sig, error", [(signal.SIGTERM, Terminated), (signal.SIGINT, KeyboardInterrupt)])
def test_a_stop_inside_deferred_stop_lands_after_the_block(sig, error):
    steps = []
    sigterm_before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(error), signals_interrupt():
        previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            with deferred_stop():
                os.kill(os.getpid(), sig)
                for _ in range(1000):  # Python runs handlers between bytecodes
                    steps.append(1)
                steps.append("block finished")
        finally:
            signal.signal(signal.SIGINT, previous_int)
    assert steps[-1] == "block finished"
    assert signal.getsignal(signal.SIGTERM) == sigterm_before


def test_deferred_stop_without_a_signal_changes_nothing():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with deferred_stop():
        pass
    assert {s: signal.getsignal(s) for s in before} == before
