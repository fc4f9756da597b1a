"""A run folder holds everything its run depends on (a task file's copy and
hash), and a run that stops before its first iteration leaves no dead end."""

import json
import shutil

import numpy as np
import pytest
from conftest import stop_on_call

import memgps
from memgps.algorithms import local_models
from memgps.core.state import atomic_file, load_tree, save_tree
from memgps.errors import ConfigError, RunFolderError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.experiments.plots import plot_run
from memgps.experiments.run_folder import RunFolder
from memgps.experiments.sweep import plan_job
from memgps.experiments.task_copy import folder_config, source_changes, source_files

BODY = """<mujoco>
  <body name="puck">
    <joint name="x" type="slide" axis="1 0 0" damping="1"/>
    <joint name="y" type="slide" axis="0 1 0" damping="1"/>
    <geom type="sphere" size="0.03" mass="0.5"/>
    <site name="center"/>
  </body>
</mujoco>
"""

PUCK = """<mujoco model="puck">
  <option timestep="0.02" gravity="0 0 0"/>
  <worldbody>
    <include file="parts/body.xml"/>
  </worldbody>
  <actuator>
    <motor joint="x" ctrlrange="-2 2" ctrllimited="true"/>
    <motor joint="y" ctrlrange="-2 2" ctrllimited="true"/>
  </actuator>
</mujoco>
"""

TASK = """# a puck on two slides, the goal shown at the first step only
[model]
file = "puck.xml"

[time]
horizon = 12
substeps = 2

[state]
sites = ["center"]

[observation]
state = ["qpos", "qvel"]

[[conditions]]
name = "east"
cue = [0.3, 0.0]
targets = { center = [0.3, 0.0, 0.0] }

[[conditions]]
name = "west"
cue = [-0.3, 0.0]
targets = { center = [-0.3, 0.0, 0.0] }

[[cost.points]]
sites = ["center"]
weights = [1.0, 1.0, 0.0]
l2 = 10.0
l1 = 0.1

[cost.action]
weights = 0.01

[metric]
site = "center"
threshold = 0.03

[teacher]
init_var = 0.5
gains = 2.0
"""

FLAGS = ["--method", "memory", "--iterations", "3", "--samples", "3", "--no-progress", "--no-plots"]


@pytest.fixture
def puck(tmp_path):
    """A task file naming an MJCF file that includes another."""
    folder = tmp_path / "source"
    (folder / "parts").mkdir(parents=True)
    (folder / "parts" / "body.xml").write_text(BODY)
    (folder / "puck.xml").write_text(PUCK)
    (folder / "puck.toml").write_text(TASK)
    return folder / "puck.toml"


def stop_in_sampling(monkeypatch, n, exc):
    """``exc`` raised in the ``n``-th sampling of the teachers."""
    stop_on_call(monkeypatch, local_models, "sample_teachers", n, exc)


def interrupted_run(puck, run, monkeypatch, capsys, after=1):
    """``memgps train --task-file puck`` stopped by Ctrl-C after ``after`` iterations."""
    stop_in_sampling(monkeypatch, after + 1, KeyboardInterrupt())
    assert cli_main(["train", "--task-file", str(puck), "--out", str(run), *FLAGS]) == 130
    monkeypatch.undo()
    assert f"{after} of 3 iterations" in capsys.readouterr().err


def test_source_files_follow_the_mjcf_includes(puck):
    _, files = source_files(puck)
    assert [(f.role, f.copy) for f in files] == [
        ("task file", "original/puck.toml"),
        ("model.file", "models/0/puck.xml"),
        ("model.file > parts/body.xml", "models/0/parts/body.xml"),
    ]


def test_an_mjcf_naming_a_file_outside_its_folder_is_refused(puck):
    (puck.parent / "puck.xml").write_text(PUCK.replace("parts/body.xml", "../body.xml"))
    with pytest.raises(ConfigError, match=r"names '\.\./body\.xml' \(include file\) outside its folder"):
        source_files(puck)


def test_a_run_reads_its_copy_and_resumes_plots_and_loads_after_the_source_is_gone(puck, tmp_path, monkeypatch,
                                                                                   capsys):
    run = tmp_path / "run"
    interrupted_run(puck, run, monkeypatch, capsys)
    record = json.loads((run / "task" / "files.json").read_text())
    assert record["source"] == str(puck) and len(record["sha256"]) == 64
    assert json.loads((run / "results.json").read_text())["task_file"]["sha256"] == record["sha256"]
    for copy in ("puck.toml", "original/puck.toml", "models/0/puck.xml", "models/0/parts/body.xml"):
        assert (run / "task" / copy).is_file(), copy
    assert (run / "task" / "original" / "puck.toml").read_text() == TASK  # byte for byte
    config = runner.load_run_config(run)
    assert config.task_options["file"] == str(puck)  # config.toml keeps what the user asked for
    assert folder_config(config, run).task_options["file"] == str((run / "task" / "puck.toml").resolve())

    shutil.rmtree(puck.parent)  # the task file and its MJCF files are gone
    assert cli_main(["train", "--resume", str(run), "--no-progress"]) == 0, capsys.readouterr().err
    results = json.loads((run / "results.json").read_text())
    assert results["status"] == "complete" and len(results["iterations"]) == 3
    assert plot_run(run)[-1].name == "trajectories.png"
    assert memgps.load_policy(run).network.memory_dim > 0


def test_resume_refuses_an_edited_task_file_and_shows_the_difference(puck, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    interrupted_run(puck, run, monkeypatch, capsys)
    puck.write_text(TASK.replace("threshold = 0.03", "threshold = 0.3").replace("horizon = 12", "horizon = 10"))
    assert cli_main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"changed since the run copied it: task file {puck}" in err
    assert "-threshold = 0.03\n+threshold = 0.3" in err and "-horizon = 12\n+horizon = 10" in err
    assert f"--task-file {puck} --out {run} --overwrite" in err and "Traceback" not in err
    assert len(json.loads((run / "results.json").read_text())["iterations"]) == 1  # the folder as it was

    puck.write_text(TASK)  # put back: the run goes on
    (puck.parent / "parts" / "body.xml").write_text(BODY.replace('mass="0.5"', 'mass="5"'))
    assert cli_main(["train", "--resume", str(run), "--no-progress"]) == 2
    assert "model.file > parts/body.xml" in capsys.readouterr().err  # an included MJCF counts too
    (puck.parent / "parts" / "body.xml").write_text(BODY)
    assert cli_main(["train", "--resume", str(run), "--no-progress", "--no-plots"]) == 0


def test_a_sweep_reruns_a_complete_run_whose_task_file_changed(puck, tmp_path):
    config = resolve({"task": "mujoco", "task_options": {"file": str(puck)}, "method": "trajopt", "iterations": 1,
                      "sampling": {"samples_per_condition": 3}})
    run = tmp_path / "run"
    runner.train(config, run, progress=False, plots=False)
    assert plan_job(run, config)[0] == "reuse"
    puck.write_text(TASK.replace("threshold = 0.03", "threshold = 0.3"))
    assert plan_job(run, config) == ("overwrite", None)
    assert bool(source_changes(run))


# --------------------------------------------------------------------------- #
# No dead end before the first iteration
# --------------------------------------------------------------------------- #
NAV = ["--task", "nav2d", "--method", "memory", "--iterations", "1", "--samples", "3", "--no-progress",
       "--no-plots"]


@pytest.mark.parametrize("exc, code", [(KeyboardInterrupt(), 130), (RuntimeError("setup broke"), 1)])
def test_a_run_stopped_before_its_first_iteration_keeps_nothing_and_starts_again(tmp_path, monkeypatch, capsys,
                                                                                 exc, code):
    (tmp_path / "notes.txt").write_text("mine")  # the user's file stays
    stop_in_sampling(monkeypatch, 1, exc)
    assert cli_main(["train", *NAV, "--out", str(tmp_path)]) == code
    err = capsys.readouterr().err
    assert "kept nothing" in err and "the same command starts it again" in err
    assert not RunFolder(tmp_path).holds_run() and (tmp_path / "notes.txt").read_text() == "mine"
    monkeypatch.undo()
    assert cli_main(["train", *NAV, "--out", str(tmp_path)]) == 0


def test_a_checkpoint_with_a_wrong_array_shape_is_damaged(tmp_path, monkeypatch, capsys):
    config = resolve({"task": "nav2d", "method": "memory", "iterations": 2, "sampling": {"samples_per_condition": 3},
                      "policy": {"train_iterations": 10}})
    stop_in_sampling(monkeypatch, 2, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        runner.train(config, tmp_path, progress=False, plots=False)
    monkeypatch.undo()
    state = load_tree(tmp_path / "checkpoint.npz")

    def first_array(tree):
        for key, value in tree.items():
            if isinstance(value, np.ndarray) and value.ndim >= 2:
                return tree, key
            if isinstance(value, dict) and (found := first_array(value)):
                return found
        return None

    node, key = first_array(state["algorithm"])
    node[key] = node[key][:-1]
    save_tree(tmp_path / "checkpoint.npz", state)
    assert cli_main(["train", "--resume", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint.npz is damaged" in err and "--overwrite" in err and "Traceback" not in err


def test_a_folder_whose_results_file_is_a_folder_is_refused_before_the_run(tmp_path, capsys):
    (tmp_path / "results.json").mkdir()
    assert cli_main(["train", *NAV, "--out", str(tmp_path)]) == 2
    assert "results.json is not a regular file" in capsys.readouterr().err


def test_a_lock_file_that_is_a_folder_is_named(tmp_path, capsys):
    (tmp_path / ".lock").mkdir()
    assert cli_main(["train", *NAV, "--out", str(tmp_path)]) == 2
    assert f"{tmp_path / '.lock'} is a folder; the lock file of a run folder must be a file" in capsys.readouterr().err


def test_a_folder_where_files_cannot_be_created_is_refused(tmp_path, monkeypatch):
    import errno
    import os

    from memgps.experiments import run_folder

    real_open = os.open

    def read_only(path, flags, *args):
        if str(path).endswith(run_folder.WRITE_PROBE):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_open(path, flags, *args)

    monkeypatch.setattr(run_folder.os, "open", read_only)
    with pytest.raises(RunFolderError, match="is not writable \\(Read-only file system\\)"):
        RunFolder(tmp_path).open()


# --------------------------------------------------------------------------- #
# Files
# --------------------------------------------------------------------------- #
def test_results_json_is_strict_json():
    text = runner.results_json({"distance": [0.1, float("nan")], "final": {"d": float("inf")}, "n": 3})

    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token}")

    assert json.loads(text, parse_constant=refuse) == {"distance": [0.1, None], "final": {"d": None}, "n": 3}


def test_a_failed_atomic_write_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "results.json"
    target.write_text("old")
    with pytest.raises(OSError):
        with atomic_file(target) as file:
            file.write(b"part")
            raise OSError(28, "No space left on device")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
