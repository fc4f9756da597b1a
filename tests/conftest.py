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


def one_fit_update(make_policy, rows, **fit_kwargs):
    """The change of a new policy's parameters (flattened) over one ``fit``
    call on ``rows`` = ``(obs, target_mean, target_precision, weights)``."""
    import numpy as np

    policy = make_policy()
    before = [p.copy() for p in policy.get_parameters()]
    policy.fit(*rows, **fit_kwargs)
    return np.concatenate([(p - q).ravel() for p, q in zip(policy.get_parameters(), before)])


def assert_one_adam_step_scales_with_the_step_size(make_policy, rows):
    """One Adam step moves every weight by ``lr * g / (|g| + eps)``: a tenth
    of the policy's configured step size, passed to ``fit``, gives a tenth of
    the update. ``make_policy`` builds a policy trained one step per call.
    Returns the update at the configured step size."""
    import numpy as np

    full = one_fit_update(make_policy, rows)
    tenth = one_fit_update(make_policy, rows, learning_rate=0.1 * make_policy().config.learning_rate)
    assert np.abs(full).max() > 0
    np.testing.assert_allclose(tenth, 0.1 * full, rtol=1e-5, atol=1e-12)
    return full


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


@pytest.fixture(scope="session")
def pointmass_sweep(tmp_path_factory):
    """One ``run_jobs`` call (two worker processes) holding the jobs of several
    sweep tests: each call starts its own workers, and a worker costs seconds
    to start (the imports, Numba's cache, Matplotlib), most of a short sweep.
    Point-mass trajectory optimization, 3 iterations unless said otherwise,
    in this order:

    * ``victim`` (60 iterations), killed with ``kill -9`` (its worker, by a
      thread of this process) once it has a checkpoint and ``running`` (30
      iterations) has finished an iteration; then ``waiting``, which no
      worker has started yet (tests/test_sweep_reliability.py, a killed
      worker): every job after it runs in the pool that lost a worker;
    * ``good``; ``singular``, which fails in its first iteration (no prior,
      no regularization); ``locked``, whose folder this process holds while
      the sweep runs (tests/test_sweep.py, a failing run);
    * ``reference``, complete before the sweep (reused); ``stopped``,
      interrupted in its second iteration (resumed); ``changed``, run with 3
      iterations, asked for 4 (replaced) (tests/test_sweep.py, a rerun sweep);
    * ``twice``: one folder named by two jobs of one configuration, 1
      iteration (tests/test_sweep_reliability.py).

    Returns a namespace: ``dir``, ``configs`` (name -> RunConfig), ``rows``
    (name -> its row; ``twice`` -> its two rows), ``killed`` (what the
    killing thread saw: the victim's ``pid``, whether ``running`` was
    running), ``expected`` (the reference's results) and
    ``reference_before`` (the bytes of its ``results.json`` before the sweep).
    """
    import threading
    from types import SimpleNamespace

    from memgps.algorithms import local_models
    from memgps.experiments import runner
    from memgps.experiments.config import resolve
    from memgps.experiments.run_folder import RunFolder
    from memgps.experiments.sweep import run_jobs

    def config(**kw):
        return resolve({"task": "pointmass", "method": "trajopt", "iterations": 3, **kw})

    root = tmp_path_factory.mktemp("pointmass-sweep")
    expected = runner.train(config(), root / "reference", progress=False, plots=False)
    with pytest.MonkeyPatch.context() as patch:
        stop_on_call(patch, local_models, "sample_teachers", 2, KeyboardInterrupt)
        with pytest.raises(KeyboardInterrupt):
            runner.train(config(), root / "stopped", progress=False, plots=False)
    runner.train(config(), root / "changed", progress=False, plots=False)
    reference_before = (root / "reference" / "results.json").read_bytes()

    jobs = [
        ("victim", config(seed=2, iterations=60)), ("running", config(seed=0, iterations=30)),
        ("waiting", config(seed=1, iterations=3)),
        ("good", config()), ("singular", config(dynamics={"use_prior": False, "regularization": 0.0})),  # 5 samples, 6-dim [x; u]
        ("locked", config(seed=1)),
        ("reference", config()), ("stopped", config()), ("changed", config(iterations=4)),
        ("twice", config(iterations=1)), ("twice", config(iterations=1)),
    ]
    victim, running = root / "victim", root / "running"
    killed = {}

    def kill_the_victim_mid_run():
        deadline = time.monotonic() + 60
        # An iteration is checkpointed last: with a checkpoint, the victim dies mid-run, with an iteration to resume from.
        while not ((victim / "checkpoint.npz").is_file() and finished_iterations(running) >= 1):
            if time.monotonic() > deadline:
                return
            time.sleep(0.01)
        killed["pid"] = int((victim / ".lock").read_text())
        killed["other run was running"] = read_results(running)["status"] == "running"
        os.kill(killed["pid"], signal.SIGKILL)

    killer = threading.Thread(target=kill_the_victim_mid_run, daemon=True)
    killer.start()
    with RunFolder(root / "locked"):  # another process is writing this one
        rows = run_jobs([(root / name, cfg) for name, cfg in jobs], workers=2, progress=False)
    killer.join(timeout=5)
    named = [(name, row) for (name, _), row in zip(jobs, rows)]
    by_name = {name: row for name, row in named if name != "twice"}
    by_name["twice"] = [row for name, row in named if name == "twice"]
    return SimpleNamespace(dir=root, configs=dict(jobs), rows=by_name, killed=killed, expected=expected,
                           reference_before=reference_before)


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
