"""Run folders: one writer, no mixed runs, every stop recorded, readable
errors for damaged files, safe policy loading, and the CLI's messages."""

import dataclasses
import errno
import os
import shutil
import signal
import time

import numpy as np
import pytest
import torch
from conftest import finish, finished_iterations, memgps_process, read_results, stop_on_call, wait_for

import memgps
from memgps.algorithms import local_models
from memgps.errors import RunFolderError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.experiments.run_folder import RunFolder

FAST = {"task": "nav2d", "method": "memory", "iterations": 2, "policy": {"train_iterations": 10}}
TRAJOPT = ["--task", "pointmass", "--method", "trajopt", "--no-progress"]


def fast(**kw):
    return resolve({**FAST, **kw})


def fail_on_call(monkeypatch, n, exc):
    """``exc`` raised in the ``n``-th sampling of the teachers."""
    stop_on_call(monkeypatch, local_models, "sample_teachers", n, exc)


# --------------------------------------------------------------------------- #
# Locking
# --------------------------------------------------------------------------- #
def test_a_second_writer_gets_a_one_line_error(tmp_path, capsys):
    with RunFolder(tmp_path / "run"):
        assert cli_main(["train", *TRAJOPT, "--iterations", "1", "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"in use by another memgps process (pid {os.getpid()})" in err
        with pytest.raises(RunFolderError, match="in use"):
            runner.train(fast(), tmp_path / "run", progress=False)


# A duplicate in the default suite: tests/test_state.py::test_kill_9_then_resume_gives_the_uninterrupted_numbers
# kills a `memgps train` process with kill -9 after checking that its folder is in use, then opens the
# folder and resumes it. Here with the slow suite (a process start less in the default one).
@pytest.mark.slow
def test_a_killed_writer_releases_the_lock(tmp_path):
    out = tmp_path / "run"
    proc = memgps_process("train", *TRAJOPT, "--iterations", "100000", "--out", str(out))
    wait_for(lambda: (out / "checkpoint.npz").exists())
    with pytest.raises(RunFolderError, match="in use"):
        RunFolder(out, "resume").open()
    proc.kill()
    proc.communicate()
    with RunFolder(out, "resume"):
        pass


# --------------------------------------------------------------------------- #
# Replacing a run never mixes two
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def pristine_memory_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pristine") / "run"
    runner.train(fast(), out, progress=False, plots=False)
    return out


@pytest.fixture
def memory_run(tmp_path, pristine_memory_run):
    """A complete nav2d memory run of its own (a copy: training one per test is slow)."""
    out = tmp_path / "run"
    shutil.copytree(pristine_memory_run, out)
    return out


def assert_is_the_memory_run(out):
    assert runner.load_run_config(out).method == "memory"
    assert read_results(out)["method"] == "memory" and read_results(out)["status"] == "complete"
    policy = memgps.load_policy(out)
    assert policy.memory_dim == 4
    import gymnasium as gym

    ep = memgps.rollout_policy_in_env(policy, gym.make("memgps/Nav2D-v0"), condition=0)
    assert ep.distance == pytest.approx(read_results(out)["final"]["distance"][0], rel=1e-9)


def test_a_run_folder_is_not_overwritten_without_asking(memory_run):
    with pytest.raises(RunFolderError, match="already holds a run; continue it with --resume"):
        runner.train(fast(method="feedforward"), memory_run, progress=False)
    assert_is_the_memory_run(memory_run)


@pytest.mark.parametrize("stop", [RuntimeError("boom"), KeyboardInterrupt()])
def test_overwrite_that_stops_in_iteration_0_restores_the_old_run(memory_run, monkeypatch, stop):
    fail_on_call(monkeypatch, 1, stop)
    with pytest.raises(type(stop)):
        runner.train(fast(method="feedforward"), memory_run, overwrite=True, progress=False)
    assert_is_the_memory_run(memory_run)
    assert not (memory_run / ".replaced").exists()


def test_overwrite_deletes_the_old_run_after_the_first_iteration(memory_run, monkeypatch):
    fail_on_call(monkeypatch, 2, KeyboardInterrupt())  # in iteration 1 of the new run
    with pytest.raises(KeyboardInterrupt):
        runner.train(resolve({"task": "pointmass", "method": "trajopt", "iterations": 3}), memory_run,
                     overwrite=True, progress=False, plots=False)
    assert not (memory_run / ".replaced").exists()
    assert read_results(memory_run)["method"] == "trajopt" and finished_iterations(memory_run) == 1
    assert not (memory_run / "policy.npz").exists()  # the memory run's policy went with it


def test_overwrite_killed_before_its_first_iteration_leaves_no_mixed_folder(memory_run):
    # What a kill -9 leaves: the old run moved aside, the new run's config written, nothing else.
    new = fast(method="feedforward")
    with RunFolder(memory_run, "overwrite") as folder:
        from memgps.experiments.config import save_config

        save_config(new, folder.file("config.toml"))
    assert sorted(p.name for p in memory_run.iterdir()) == [".lock", ".replaced", "config.toml"]
    with pytest.raises(RunFolderError, match="has not finished an iteration"):
        memgps.load_policy(memory_run)
    runner.resume(memory_run, progress=False, plots=False)  # the new run, from scratch
    assert not (memory_run / ".replaced").exists()
    assert memgps.load_policy(memory_run).memory_dim == 0


def test_policy_of_another_run_is_refused(tmp_path, memory_run):
    other = tmp_path / "ff"
    runner.train(fast(method="feedforward", iterations=1), other, progress=False, plots=False)
    (memory_run / "policy.npz").write_bytes((other / "policy.npz").read_bytes())
    with pytest.raises(RunFolderError, match="does not belong to the run"):
        memgps.load_policy(memory_run)


# --------------------------------------------------------------------------- #
# Every stop is recorded
# --------------------------------------------------------------------------- #
def test_a_crash_marks_the_run_failed_with_the_error_and_draws_the_plots(tmp_path, monkeypatch, capsys):
    fail_on_call(monkeypatch, 2, ValueError("bad things"))
    code = cli_main(["train", "--task", "nav2d", "--iterations", "3", "--out", str(tmp_path), "--no-progress",
                     "--config", str(_fast_toml(tmp_path))])
    assert code == 1
    err = capsys.readouterr().err
    assert "error: the run failed: ValueError: bad things" in err and "Traceback" not in err
    assert f"continue with: memgps train --resume {tmp_path}" in err
    results = read_results(tmp_path)
    assert results["status"] == "failed" and results["error"] == "ValueError: bad things"
    assert len(results["iterations"]) == 1
    assert (tmp_path / "distance_vs_samples.png").is_file()


def _fast_toml(tmp_path):
    path = tmp_path.parent / f"{tmp_path.name}-fast.toml"
    path.write_text("[policy]\ntrain_iterations = 10\n")
    return path


def test_sigterm_marks_the_run_interrupted_and_draws_the_plots(tmp_path):
    out = tmp_path / "run"
    proc = memgps_process("train", *TRAJOPT, "--iterations", "100000", "--out", str(out))
    wait_for(lambda: finished_iterations(out) >= 1)
    proc.send_signal(signal.SIGTERM)
    _, err = finish(proc, 60)
    assert proc.returncode == 128 + signal.SIGTERM
    assert "Traceback" not in err and f"continue with: memgps train --resume {out}" in err
    results = read_results(out)
    assert results["status"] == "interrupted" and len(results["iterations"]) >= 1
    assert (out / "distance_vs_samples.png").is_file() and (out / "trajectories.png").is_file()


def test_ctrl_c_early_gives_no_traceback_and_no_missing_file(tmp_path):
    for k, delay in enumerate((0.3, 1.2)):  # during the imports; while the run is set up or starts
        out = tmp_path / f"run{k}"
        proc = memgps_process("train", *TRAJOPT, "--iterations", "100000", "--out", str(out))
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = finish(proc, 60)
        assert proc.returncode == 130, err
        assert "Traceback" not in err
        if "results.json" in err:
            assert (out / "results.json").is_file(), err


def test_plot_paths_are_printed_only_with_plots(tmp_path, capsys):
    assert cli_main(["train", *TRAJOPT, "--iterations", "1", "--out", str(tmp_path / "a"), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "results:" in out and ".png" not in out
    assert not list((tmp_path / "a").glob("*.png"))
    assert cli_main(["train", *TRAJOPT, "--iterations", "1", "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    for name in ("distance_vs_samples.png", "trajectories.png"):
        assert name in out and (tmp_path / "b" / name).is_file()


def test_resume_from_the_cli(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    fail_on_call(monkeypatch, 2, KeyboardInterrupt())
    assert cli_main(["train", *TRAJOPT, "--iterations", "3", "--out", str(out)]) == 130
    assert "1 of 3 iterations are in" in capsys.readouterr().err
    monkeypatch.undo()
    assert cli_main(["train", "--resume", str(out), "--seed", "2"]) == 2
    assert "drop --seed" in capsys.readouterr().err
    assert cli_main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert finished_iterations(out) == 3 and read_results(out)["status"] == "complete"
    assert cli_main(["train", "--resume", str(out)]) == 0
    assert "is complete (3 iterations); nothing to resume" in capsys.readouterr().out
    assert cli_main(["train", "--resume", str(tmp_path / "nothing")]) == 2
    assert "config.toml does not exist" in capsys.readouterr().err


# --------------------------------------------------------------------------- #
# --out that cannot hold a run
# --------------------------------------------------------------------------- #
def test_out_pointing_at_a_file(tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("x")
    assert cli_main(["train", *TRAJOPT, "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a file; expected a folder" in err


def test_out_pointing_at_a_read_only_folder(tmp_path, capsys, monkeypatch):
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    if os.geteuid() == 0:  # root may write anyway: refuse the lock file as the kernel would for a user
        real_open = os.open

        def deny(path, flags, *args):
            if str(path).startswith(str(folder)) and flags & os.O_CREAT:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
            return real_open(path, flags, *args)

        monkeypatch.setattr(os, "open", deny)
    try:
        assert cli_main(["train", *TRAJOPT, "--out", str(folder)]) == 2
    finally:
        folder.chmod(0o755)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not writable (Permission denied)" in err


# --------------------------------------------------------------------------- #
# Damaged run files: errors name the file
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
@pytest.mark.parametrize("name", ["policy.npz", "config.toml", "results.json"])
def test_damaged_run_files_give_errors_naming_the_file(memory_run, capsys, name, damage):
    path = memory_run / name
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"\xff\xfe\x00junk[="}[damage])
    with pytest.raises(Exception) as info:
        memgps.load_policy(memory_run) if name != "results.json" else runner.load_results(memory_run)
    assert isinstance(info.value, ValueError) and name in str(info.value), info.value
    command = ["train", "--resume", str(memory_run)] if name == "config.toml" else ["plot", str(memory_run)]
    if name != "policy.npz":
        assert cli_main(command) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and name in err and "Traceback" not in err


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {_Evil.marker}",))


def legacy_policy_file(policy, path, layout: int = 3, payload=None) -> dict:
    """Write ``policy`` (an MLP) as the ``torch.save`` file of an earlier
    version: format 3 (weights as a list of tensors), 2 (an ``nn.Sequential``
    state dict) or 1 (the same with NumPy arrays); returns what was saved."""
    state = {
        "format": layout, "obs_dim": policy.obs_dim, "action_dim": policy.action_dim,
        "memory_dim": policy.memory_dim, "seed": policy.seed, "normalization_frozen": True, "updates": 3,
        "config": {**dataclasses.asdict(policy.config), "hidden_sizes": list(policy.config.hidden_sizes),
                   "fast_gradient": False},
    }
    tensor = torch.from_numpy if layout > 1 else (lambda a: a.copy())
    for key in ("variance", "obs_shift", "obs_scale"):
        state[key] = tensor(getattr(policy, key).copy())
    if layout == 3:
        state["params"] = [torch.from_numpy(p.copy()) for p in policy.net.params]
    else:
        state["net"] = {f"{2 * i}.{name}": torch.from_numpy(a.T.copy() if name == "weight" else a.copy())
                        for i in range(len(policy.net.params) // 2)
                        for name, a in (("weight", policy.net.params[2 * i]), ("bias", policy.net.params[2 * i + 1]))}
    if layout == 1:
        state.pop("format")
    if payload is not None:
        state["payload"] = payload
    torch.save(state, path)
    return state


@pytest.mark.parametrize("layout", [1, 2, 3])
def test_policy_files_of_earlier_versions_still_load(memory_run, layout):
    current = memgps.load_policy(memory_run).network
    (memory_run / "policy.npz").unlink()
    legacy_policy_file(current, memory_run / "policy.pt", layout)
    policy = memgps.load_policy(memory_run)
    obs = np.random.default_rng(0).normal(size=(7, current.obs_dim))
    np.testing.assert_array_equal(policy.network.mean(obs), current.mean(obs))
    np.testing.assert_array_equal(policy.network.variance, current.variance)


@pytest.mark.parametrize("payload", ["object", "array"])
def test_a_crafted_legacy_policy_file_does_not_run_code(memory_run, tmp_path, payload):
    _Evil.marker = tmp_path / "pwned"
    current = memgps.load_policy(memory_run).network
    (memory_run / "policy.npz").unlink()
    evil = _Evil() if payload == "object" else np.array([_Evil()], dtype=object)  # code hidden in an object array
    legacy_policy_file(current, memory_run / "policy.pt", 1, payload=evil)
    with pytest.raises(RunFolderError, match="policy.pt.*not a memgps policy file.*must not be loaded unsafely"):
        memgps.load_policy(memory_run)
    assert not _Evil.marker.exists()


def test_a_policy_file_is_arrays_and_plain_data_only(memory_run, tmp_path):
    """policy.npz opens without pickle (np.load's allow_pickle=False), every
    member a numeric array; an object array put into it makes it unreadable
    rather than run anything."""
    with np.load(memory_run / "policy.npz", allow_pickle=False) as archive:
        assert all(archive[name].dtype.kind in "biuf" for name in archive.files)
    import zipfile

    _Evil.marker = tmp_path / "pwned"
    with zipfile.ZipFile(memory_run / "policy.npz", "a") as archive, archive.open("a99.npy", "w") as member:
        np.lib.format.write_array(member, np.array([_Evil()], dtype=object), allow_pickle=True)
    with pytest.raises(RunFolderError, match="policy.npz"):
        memgps.load_policy(memory_run)
    assert not _Evil.marker.exists()


def test_numpy_policies_save_and_load_without_torch(tmp_path):
    """Saving and loading an MLP or linear policy needs no torch (torch made
    unimportable in a fresh interpreter)."""
    import subprocess
    import sys

    script = f"""
import sys
sys.modules["torch"] = None
import numpy as np
from memgps.policies import PolicyConfig
from memgps.policies.files import load_policy_file, save_policy_file
from memgps.policies.gaussian import GaussianMLPPolicy
from memgps.policies.linear import LinearGaussianPolicy
for policy in (GaussianMLPPolicy(5, 3, 1, PolicyConfig(hidden_sizes=(4,)), seed=2),
               LinearGaussianPolicy(5, 3, 1, np.ones(3))):
    path = {str(tmp_path)!r} + "/p.npz"
    save_policy_file(policy, path)
    back = load_policy_file(path)
    obs = np.arange(10.0).reshape(2, 5)
    assert (back.mean(obs) == policy.mean(obs)).all() and type(back) is type(policy)
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr