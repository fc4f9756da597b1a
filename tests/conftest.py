"""Helpers shared by the tests."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

TIMING_KEYS = {"iteration_s"}


def numbers(results: dict) -> dict:
    """``results.json`` without its timings: what must be identical between an
    uninterrupted run and a resumed one."""
    return {
        **{k: v for k, v in results.items() if k not in ("wall_s", "timing_s")},
        "iterations": [{k: v for k, v in row.items() if k not in TIMING_KEYS} for row in results["iterations"]],
    }


def interrupted_then_resumed(config, tmp_path: Path, monkeypatch, interrupt_at_sample: int = 3) -> tuple[dict, dict]:
    """The results of ``config`` run through, and of the same run stopped by
    Ctrl-C in its ``interrupt_at_sample``-th sampling call, then resumed."""
    import pytest

    from memgps.algorithms.registry import get_method
    from memgps.experiments import runner

    uninterrupted = runner.train(config, tmp_path / "a", progress=False, plots=False)
    algorithm = get_method(config.method).algorithm_class()
    real, calls = algorithm.sample, {"n": 0}

    def stop_at_that_call(self, rng):
        calls["n"] += 1
        if calls["n"] == interrupt_at_sample:
            raise KeyboardInterrupt
        return real(self, rng)

    monkeypatch.setattr(algorithm, "sample", stop_at_that_call)
    with pytest.raises(KeyboardInterrupt):
        runner.train(config, tmp_path / "b", progress=False, plots=False)
    monkeypatch.setattr(algorithm, "sample", real)
    return uninterrupted, runner.resume(tmp_path / "b", progress=False, plots=False)


def stop_on_call(monkeypatch, target, name, n, exc):
    """Make ``target.name`` raise ``exc`` on its ``n``-th call."""
    real = getattr(target, name)
    calls = {"n": 0}

    def wrapper(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(target, name, wrapper)


def read_results(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "results.json").read_text())


def memgps_command() -> list[str]:
    """The installed ``memgps`` command (next to this interpreter), else the CLI module."""
    script = Path(sys.executable).with_name("memgps")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "memgps.experiments.cli"]


def _default_ctrl_c() -> None:
    # A shell without job control starts background commands with SIGINT
    # ignored, and the ignoring is inherited: the tests that send Ctrl-C
    # would then wait forever. The child gets Ctrl-C's default back.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def memgps_process(*args: str, **kwargs) -> subprocess.Popen:
    """``memgps ARGS`` in a fresh process (Ctrl-C not ignored)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [*memgps_command(), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_default_ctrl_c,
        **kwargs,
    )


def finish(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """``proc.communicate(timeout=...)``, killing the process if it times out
    (a test that fails must not leave a training run behind)."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise


def wait_for(predicate, timeout: float = 60.0, interval: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s")
        time.sleep(interval)


def finished_iterations(run_dir: Path) -> int:
    try:
        return len(read_results(run_dir)["iterations"])
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """Small networks train fastest on one thread, and two threads per
    process oversubscribe a busy 2-core machine badly (runs set this from
    their config; tests that use the policy directly need it too). Without
    torch (the core's tests need none), nothing to set."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


@pytest.fixture
def toml_file(tmp_path):
    """``toml_file(text)`` writes a TOML file and returns its path."""
    counter = iter(range(10**6))

    def write(text: str) -> Path:
        path = tmp_path / f"config{next(counter)}.toml"
        path.write_text(text)
        return path

    return write


# check_env's advice that does not apply to the MuJoCo task envs (the spaces
# are TaskEnv's design: torques in N m, unbounded observations); any other
# warning fails the test.
EXPECTED_CHECK_ENV_WARNINGS = (
    "For Box action spaces, we recommend using a symmetric and normalized space",
    "A Box observation space minimum value is -infinity",
    "A Box observation space maximum value is infinity",
    "Not able to test alternative render modes due to the environment not having a spec",
)


def strict_check_env(env) -> None:
    """``gymnasium.utils.env_checker.check_env`` with every unexpected warning an error."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for message in EXPECTED_CHECK_ENV_WARNINGS:
            warnings.filterwarnings("ignore", message=f".*{message}")
        check_env(env, skip_render_check=env.render_mode is None)
