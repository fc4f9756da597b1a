"""Stop signals: SIGTERM raises like Ctrl-C inside ``signals_interrupt``, and
``deferred_stop`` holds any stop back until its block ends (the runner's
iteration files are written inside one)."""

import os
import time
import signal
import threading

import pytest

from memgps.experiments.signals import Terminated, deferred_stop, raise_held_stop, signals_interrupt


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


@pytest.mark.parametrize("sig, error", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)])
def test_a_stop_inside_llvmlite_is_held_for_the_next_iteration(sig, error):
    # numba compiles through ctypes callbacks of llvmlite, which print an
    # exception raised in them and go on: a Ctrl-C there was lost and the
    # run went on (seen once in CI, test_run_folders' early Ctrl-C). Code
    # whose file is llvmlite's stands in for the callback.
    inside = compile("import os\nos.kill(os.getpid(), SIG)\nfor _ in range(100000):\n    pass\n",
                     "/site-packages/llvmlite/binding/executionengine.py", "exec")
    with signals_interrupt():
        exec(inside, {"SIG": sig})  # no exception here: held
        with pytest.raises(error):
            raise_held_stop()
        raise_held_stop()  # raised once only


def test_an_import_failing_from_a_ctrl_c_ends_the_command_as_interrupted(monkeypatch, capsys):
    # A Ctrl-C while mujoco's extension initializes surfaces as
    # "ImportError: initialization failed" raised from the KeyboardInterrupt
    # (reproduced by sending SIGINT 0.95 s into `memgps train`).
    from memgps.experiments import cli

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as stop:
            raise ImportError("initialization failed") from stop

    monkeypatch.setattr(cli, "cmd_tasks", interrupted_import)
    assert cli.main(["tasks"]) == 130
    assert "interrupted" in capsys.readouterr().err

    def broken(args):
        raise ImportError("a real one")

    monkeypatch.setattr(cli, "cmd_tasks", broken)
    with pytest.raises(ImportError, match="a real one"):  # other errors still surface
        cli.main(["tasks"])


@pytest.mark.parametrize("another_thread", [False, True])
def test_stops_held_delivers_a_ctrl_c_after_the_block(another_thread):
    # With another thread started here (the process may hold others already,
    # torch's or numba's): the CI flake of 2026-12-24, seventh session. The
    # signal mask is the main thread's only, so the kernel hands a
    # process-wide SIGINT to the other thread, and Python runs its handler
    # in the main thread, inside the block, unless stops_held holds it there too.
    from memgps.experiments.signals import stops_held

    release = threading.Event()
    other = threading.Thread(target=release.wait, daemon=True)
    if another_thread:
        other.start()
    steps = []
    try:
        with pytest.raises(KeyboardInterrupt), signals_interrupt():
            with stops_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.3)  # time for the other thread to take it (Python runs the handler here)
                steps.append("block finished")
            steps.append("after the block")  # not reached: the Ctrl-C lands as the block ends
    finally:
        release.set()
        if another_thread:
            other.join()
    assert steps == ["block finished"]
