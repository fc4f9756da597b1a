"""State trees, checkpoints and resume: a run stopped in any way and resumed
gives the numbers of an uninterrupted run of the same seed."""

import json
import random
import signal
import time

import numpy as np
import pytest
from conftest import finished_iterations, memgps_process, numbers, read_results, stop_on_call, wait_for

from memgps.algorithms import local_models
from memgps.algorithms.registry import get_method
from memgps.algorithms.badmm import BADMMAlgorithm
from memgps.algorithms.local_models import layout_for
from memgps.core.dynamics import DynamicsPriorGMM, GMMPrior
from memgps.core.state import flatten_tree, generator_state, load_tree, save_tree, set_generator_state
from memgps.errors import RunFolderError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve, save_config
from memgps.experiments.run_folder import RunFolder
from memgps.sampling import sample_teachers
from memgps.tasks.registry import build_task

FAST_NAV = {"task": "nav2d", "method": "memory", "iterations": 4, "policy": {"train_iterations": 20}}


# --------------------------------------------------------------------------- #
# The serializer
# --------------------------------------------------------------------------- #
def assert_trees_equal(a, b):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b)
        for key in a:
            assert_trees_equal(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_trees_equal(x, y)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == b and type(a) is type(b), (a, b)


def test_state_tree_round_trips_arrays_and_plain_data_exactly(tmp_path):
    rng = np.random.default_rng(0)
    tree = {
        "f64": rng.normal(size=(3, 4)),
        "f32": rng.normal(size=5).astype(np.float32),
        "ints": np.arange(7, dtype=np.int64),
        "bytes": np.arange(256, dtype=np.uint8),
        "mask": np.array([True, False]),
        "scalar_array": np.array(2.5),
        "nested": {"list": [1, 2.0, None, "text", True, {"deep": np.eye(2)}], "tuple": (3, 4)},
        "specials": [float("nan"), float("inf"), -0.0, 0.1 + 0.2, 2**127 + 1],
        "empty": {},
        "none": None,
    }
    path = tmp_path / "s.npz"
    save_tree(path, tree)
    assert not list(tmp_path.glob("*.tmp"))
    loaded = load_tree(path)
    expected = {**tree, "nested": {**tree["nested"], "tuple": [3, 4]}}
    assert_trees_equal(expected, loaded)
    assert np.copysign(1.0, loaded["specials"][2]) == -1.0


def test_numpy_scalars_become_plain_values():
    structure, arrays = flatten_tree({"a": np.float64(1.5), "b": np.int32(3), "c": np.bool_(True)})
    assert structure == {"a": 1.5, "b": 3, "c": True} and arrays == {}
    assert type(structure["b"]) is int and type(structure["c"]) is bool


@pytest.mark.parametrize(
    "tree, where",
    [
        ({"a": {1: 2}}, "/a"),
        ({"a": [object()]}, "/a/0"),
        ({"a": np.array([object()])}, "/a"),
        ({"x": {"__array__": "a0"}}, "/x"),
    ],
)
def test_state_tree_rejects_what_it_cannot_store_naming_the_place(tree, where):
    with pytest.raises(TypeError, match=where):
        flatten_tree(tree)


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"not an archive at all"])
def test_unreadable_state_files_are_errors_naming_the_file(tmp_path, content):
    path = tmp_path / "checkpoint.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="checkpoint.npz"):
        load_tree(path)


def test_loading_never_unpickles(tmp_path):
    path = tmp_path / "evil.npz"
    np.savez(path, __tree__=np.frombuffer(b'{"x": {"__array__": "a0"}}', dtype=np.uint8), a0=np.array([print], dtype=object))
    with pytest.raises(ValueError, match="evil.npz"):
        load_tree(path)


def test_generator_state_round_trip():
    rng = np.random.default_rng(123)
    rng.normal(size=10)
    saved = json.loads(json.dumps(generator_state(rng)))  # plain data
    expected = rng.normal(size=5)
    other = np.random.default_rng(0)
    set_generator_state(other, saved)
    np.testing.assert_array_equal(other.normal(size=5), expected)


# --------------------------------------------------------------------------- #
# Objects: saved mid-way, loaded into a fresh one, both continue identically
# --------------------------------------------------------------------------- #
def through_file(tmp_path, tree):
    path = tmp_path / "state.npz"
    save_tree(path, tree)
    return load_tree(path)


def test_gmm_prior_and_dynamics_prior_continue_identically(tmp_path):
    rng = np.random.default_rng(1)
    X, U = rng.normal(size=(8, 12, 3)), rng.normal(size=(8, 12, 2))
    a = DynamicsPriorGMM(max_trajectories=6, gmm=GMMPrior(min_samples_per_cluster=10, seed=4))
    a.update(X[:4], U[:4])
    b = DynamicsPriorGMM(max_trajectories=6, gmm=GMMPrior(min_samples_per_cluster=10, seed=99))
    b.load_state_dict(through_file(tmp_path, a.state_dict()))
    a.update(X[4:], U[4:])
    b.update(X[4:], U[4:])
    for field in ("weights", "means", "covars", "chol"):
        np.testing.assert_array_equal(getattr(a.gmm.gmm, field), getattr(b.gmm.gmm, field))
    pa, pb = a.prior(X[4:], U[4:]), b.prior(X[4:], U[4:])
    np.testing.assert_array_equal(pa.covar, pb.covar)
    assert a.num_trajectories == b.num_trajectories == 6


def test_gmm_prior_state_before_any_fit():
    prior = GMMPrior(seed=3)
    fresh = GMMPrior(seed=5)
    fresh.load_state_dict(prior.state_dict())
    assert fresh.gmm is None
    assert fresh._rng.random() == prior._rng.random()


def test_policy_continues_training_identically(tmp_path):
    from memgps.policies import GaussianMLPPolicy, PolicyConfig

    rng = np.random.default_rng(2)
    K, dO, dU = 200, 5, 3
    obs, target = rng.normal(size=(K, dO)), rng.normal(size=(K, dU))
    prec = np.broadcast_to(np.eye(dU), (K, dU, dU)).copy()
    w = rng.uniform(0.5, 2.0, size=K)
    cfg = PolicyConfig(hidden_sizes=(16,), train_iterations=30, batch_size=32)
    a = GaussianMLPPolicy(dO, dU, 1, cfg, seed=0)
    a.fit(obs, target, prec, w, ent_reg=1e-3)
    b = GaussianMLPPolicy(dO, dU, 1, cfg, seed=7)  # other weights: all of them must be overwritten
    b.load_state_dict(through_file(tmp_path, a.state_dict()))
    ra, rb = a.fit(obs, target, prec, w), b.fit(obs, target, prec, w)
    assert ra == rb
    for i, (pa, pb) in enumerate(zip(a.net.params, b.net.params)):
        assert (pa == pb).all(), i
    np.testing.assert_array_equal(a.variance, b.variance)
    np.testing.assert_array_equal(a.mean(obs), b.mean(obs))


@pytest.mark.parametrize("method", ["memory", "trajopt"])
def test_algorithm_state_continues_identically(tmp_path, method):
    task_name = "nav2d" if method == "memory" else "pointmass"
    cfg = resolve({"task": task_name, "method": method, "iterations": 4, "policy": {"train_iterations": 10}})
    task = build_task(cfg.task, cfg.task_options)
    layout = layout_for(task, cfg.memory_dim)

    def fresh():
        return get_method(cfg.method).build(cfg, task, layout)

    a = fresh()
    rng = np.random.default_rng(0)
    for _ in range(2):
        a.iteration(sample_teachers(task, a.controllers, layout, 5, rng))
    b = fresh()
    b.load_state_dict(through_file(tmp_path, a.state_dict()))
    samples = sample_teachers(task, a.controllers, layout, 5, rng)
    info_a, info_b = a.iteration(samples), b.iteration(samples)
    for key in ("sample_cost", "step_mult", "eta", "nu_mean", "policy_kl", "policy_loss"):
        if key in info_a:
            np.testing.assert_array_equal(info_a[key], info_b[key])
    np.testing.assert_array_equal(a.controllers.K, b.controllers.K)
    np.testing.assert_array_equal(a.controllers.covar, b.controllers.covar)
    if isinstance(a, BADMMAlgorithm):
        np.testing.assert_array_equal(a.lam, b.lam)
        np.testing.assert_array_equal(a.nu, b.nu)


# --------------------------------------------------------------------------- #
# Runs: stop, resume, compare with the uninterrupted run
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    return runner.train(resolve(FAST_NAV), out, progress=False, plots=False)


def test_ctrl_c_then_resume_gives_the_uninterrupted_numbers(tmp_path, monkeypatch, uninterrupted):
    stop_on_call(monkeypatch, local_models, "sample_teachers", 3, KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        runner.train(resolve(FAST_NAV), tmp_path, progress=False, plots=False)
    assert read_results(tmp_path)["status"] == "interrupted"
    monkeypatch.undo()
    resumed = runner.resume(tmp_path, progress=False, plots=False)
    assert resumed["status"] == "complete"
    assert numbers(resumed) == numbers(uninterrupted)


def test_crash_inside_an_iteration_then_resume_gives_the_uninterrupted_numbers(tmp_path, monkeypatch, uninterrupted):
    # Policy training runs 3 times in iteration 0 and 4 times in each later one: the 9th call is
    # the second of iteration 2, when the algorithm's state in memory is half updated (the
    # checkpoint on disk is not).
    stop_on_call(monkeypatch, BADMMAlgorithm, "train_policy", 9, RuntimeError("simulated crash"))
    with pytest.raises(RuntimeError, match="simulated crash"):
        runner.train(resolve(FAST_NAV), tmp_path, progress=False, plots=False)
    failed = read_results(tmp_path)
    assert failed["status"] == "failed" and failed["error"] == "RuntimeError: simulated crash"
    assert len(failed["iterations"]) == 2
    monkeypatch.undo()
    resumed = runner.resume(tmp_path, progress=False, plots=False)
    assert "error" not in resumed
    assert numbers(resumed) == numbers(uninterrupted)


def test_run_killed_in_its_first_iteration_resumes_from_scratch(tmp_path, uninterrupted):
    save_config(resolve(FAST_NAV), tmp_path / "config.toml")  # all a run leaves before iteration 0 ends
    resumed = runner.resume(tmp_path, progress=False, plots=False)
    assert numbers(resumed) == numbers(uninterrupted)


def test_resume_refuses_another_configuration_and_damaged_checkpoints(tmp_path, monkeypatch):
    stop_on_call(monkeypatch, local_models, "sample_teachers", 2, KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        runner.train(resolve(FAST_NAV), tmp_path, progress=False, plots=False)
    monkeypatch.undo()
    with pytest.raises(RunFolderError, match="another configuration"):
        runner.train(resolve({**FAST_NAV, "seed": 1}), tmp_path, resume=True, progress=False)
    (tmp_path / "checkpoint.npz").write_bytes(b"PK\x03\x04")
    with pytest.raises(RunFolderError, match="checkpoint.npz"):
        runner.resume(tmp_path, progress=False)
    assert read_results(tmp_path)["status"] == "interrupted"  # the folder is left as it was


def folder_in_use(out, pid: int) -> bool:
    """Opening the run folder ``out`` fails, naming the process ``pid`` that holds it."""
    folder = RunFolder(out, "resume")
    try:
        folder.open()
        return False
    except RunFolderError as exc:
        return f"in use by another memgps process (pid {pid})" in str(exc)
    finally:
        folder.close()


def kill_and_resume(tmp_path, overrides: dict, min_iterations: int, seed: int) -> dict:
    """Start ``memgps train``, SIGKILL it at a random moment after it has
    finished ``min_iterations`` (checking on the way that its folder is
    locked, ``"in_use"``), then ``memgps train --resume``, in this process
    (the killed process is the one that must be real; another interpreter
    would cost its start-up, seconds, again)."""
    config_path = tmp_path / "run.toml"
    save_config(resolve(overrides), config_path)
    out = tmp_path / "killed"
    proc = memgps_process("train", "--config", str(config_path), "--out", str(out), "--no-progress", "--no-plots")
    try:
        wait_for(lambda: finished_iterations(out) >= min_iterations or proc.poll() is not None, timeout=300)
        in_use = folder_in_use(out, proc.pid)
        time.sleep(random.Random(seed).uniform(0.0, 0.3))  # anywhere in the next iteration
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.communicate()
    killed_at = finished_iterations(out)
    with RunFolder(out, "resume"):  # a killed writer releases the lock
        pass
    assert cli_main(["train", "--resume", str(out), "--no-progress", "--no-plots"]) == 0
    return {"results": read_results(out), "killed_at": killed_at, "was_running": proc.returncode == -signal.SIGKILL,
            "in_use": in_use}


def test_kill_9_then_resume_gives_the_uninterrupted_numbers(tmp_path):
    # Enough iterations that the kill (up to 0.3 s after the second one) lands
    # before the end however fast an iteration is (~0.05-0.1 s here).
    iterations = 12
    overrides = {**FAST_NAV, "iterations": iterations, "policy": {"train_iterations": 50}}
    expected = runner.train(resolve(overrides), tmp_path / "full", progress=False, plots=False)
    outcome = kill_and_resume(tmp_path, overrides, min_iterations=2, seed=0)
    assert outcome["was_running"], "the run finished before it could be killed"
    # Also tests/test_run_folders.py's killed writer (slow suite): the folder was locked while the run
    # ran, and kill -9 released it (kill_and_resume opened it before resuming).
    assert outcome["in_use"]
    assert outcome["killed_at"] < iterations
    assert numbers(outcome["results"]) == numbers(expected)


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, min_iterations",
    [
        ({"task": "nav2d", "method": "memory"}, 3),  # the full nav2d run, 20 iterations
        ({"task": "peg_sort", "method": "memory", "iterations": 3}, 1),
    ],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_kill_9_at_a_random_point_then_resume_full_runs(tmp_path, overrides, min_iterations, seed):
    expected = runner.train(resolve(overrides), tmp_path / "full", progress=False, plots=False)
    rng = random.Random(seed)
    at = rng.randint(min_iterations, resolve(overrides).iterations - 1)
    outcome = kill_and_resume(tmp_path, overrides, min_iterations=at, seed=seed)
    assert outcome["was_running"]
    assert numbers(outcome["results"]) == numbers(expected)
