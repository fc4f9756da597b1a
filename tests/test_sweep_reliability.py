"""Sweeps and reproductions that go wrong (issue 28): a second sweep of a
folder is refused, repeated methods and seeds run once, a report of an
interrupted reproduction names what it misses, a worker killed with
``kill -9`` fails its own run only, and a stopped sweep prints no traceback."""

import json
import os
import signal

import pytest
from conftest import finish, finished_iterations, memgps_process, numbers, read_results, wait_for

from memgps.errors import ConfigError
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve, to_dict
from memgps.experiments.reproduce import MANIFEST_FILE, Variant, run_reproduction, variants_named
from memgps.experiments.run_folder import RunFolder
from memgps.experiments.sweep import lock_folder, lost_worker_row, plan_job, run_jobs, run_sweep

POINTMASS = {"task": "pointmass", "method": "trajopt"}


def pointmass(**kw):
    return resolve({**POINTMASS, "iterations": 3, **kw})


def no_traceback(err: str) -> None:
    assert "Traceback" not in err and "InvalidStateError" not in err, err


# --------------------------------------------------------------------------- #
# Item 4: one sweep (or reproduction) at a time per folder
# --------------------------------------------------------------------------- #
def test_a_locked_sweep_or_reproduction_folder_is_refused_before_anything_runs(tmp_path, capsys):
    sweep_out, reproduce_out = tmp_path / "s", tmp_path / "r"
    sweep_out.mkdir()
    reproduce_out.mkdir()
    (reproduce_out / MANIFEST_FILE).write_text(json.dumps(
        {"tasks": ["nav2d"], "methods": [{"label": "memory", "method": "memory", "overrides": {}}], "seeds": [0]}))
    with lock_folder(sweep_out), lock_folder(reproduce_out, "reproduction folder"):
        assert cli_main(["sweep", "--task", "nav2d", "--methods", "memory", "--seeds", "0", "--iterations", "2",
                         "--out", str(sweep_out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err == (f"error: sweep folder {str(sweep_out)!r} is in use by another memgps process "
                       f"(pid {os.getpid()}); wait for it to finish or choose another folder")
        assert cli_main(["reproduce", "--tasks", "nav2d", "--methods", "memory", "--seeds", "0", "--iterations", "2",
                         "--out", str(reproduce_out)]) == 2
        assert cli_main(["reproduce", "--report-only", "--out", str(reproduce_out)]) == 2
        errors = capsys.readouterr().err.strip().splitlines()
        assert len(errors) == 2 and all(f"reproduction folder {str(reproduce_out)!r} is in use" in e for e in errors)
    assert sorted(p.name for p in sweep_out.iterdir()) == [".sweep.lock"]  # nothing ran
    assert sorted(p.name for p in reproduce_out.iterdir()) == [".sweep.lock", MANIFEST_FILE]


# --------------------------------------------------------------------------- #
# Item 5: repeats run once; the summary says what the run folders say
# --------------------------------------------------------------------------- #
def test_a_method_or_seed_named_twice_runs_once(tmp_path, pointmass_sweep):
    rows = run_sweep(task="pointmass", methods=["trajopt", "trajopt"], seeds=[1, 1], out_dir=tmp_path,
                     overrides={"iterations": 2}, workers=2)
    assert [(r["seed"], r["status"], r["iterations"], r["error"]) for r in rows] == [(1, "complete", 2, None)]
    assert [r["status"] for r in json.loads((tmp_path / "summary.json").read_text())] == ["complete"]
    with lock_folder(tmp_path):  # released when the sweep ended
        pass

    # conftest.pointmass_sweep's run_jobs call (two workers) named the folder "twice" in two jobs of
    # one configuration (1 iteration), among other jobs: one worker pool for several tests.
    run_dir = pointmass_sweep.dir / "twice"
    twice = pointmass_sweep.rows["twice"]
    assert [r["status"] for r in twice] == ["complete", "complete"]  # one run, not two fighting over a folder
    assert [r["run_dir"] for r in twice] == [str(run_dir)] * 2 and read_results(run_dir)["status"] == "complete"
    assert len(read_results(run_dir)["iterations"]) == 1
    with pytest.raises(ConfigError, match="is named twice, with different configurations"):
        run_jobs([(run_dir, pointmass(iterations=1)), (run_dir, pointmass(iterations=2))], progress=False)
    with pytest.raises(ConfigError, match="methods must be a list; got the string 'trajopt'"):
        run_sweep(task="pointmass", methods="trajopt", seeds=[0], out_dir=tmp_path / "x")
    with pytest.raises(ConfigError, match="seeds is empty; expected at least one"):
        run_sweep(task="pointmass", methods=["trajopt"], seeds=[], out_dir=tmp_path / "x")
    with pytest.raises(ConfigError, match="two variants are labelled 'memory', with different settings"):
        run_reproduction(tasks=["nav2d"], variants=[*variants_named(["memory"]), Variant("memory", "feedforward")],
                         seeds=[0], out_dir=tmp_path / "x")
    with pytest.raises(ConfigError, match="tasks must be a list; got the string 'nav2d'"):
        run_reproduction(tasks="nav2d", variants=variants_named(["memory"]), seeds=[0], out_dir=tmp_path / "x")
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------- #
# Items 6 and 8: an interrupted reproduction, and its report
# --------------------------------------------------------------------------- #
def test_report_only_names_the_runs_an_interrupted_reproduction_misses(tmp_path, toml_file, capsys):
    out = tmp_path / "rep"
    tiny = toml_file("[policy]\ntrain_iterations = 5\n")  # a first iteration in a tenth of a second, not half a second
    proc = memgps_process("reproduce", "--tasks", "nav2d", "--methods", "memory", "feedforward", "rwr-5",
                          "--seeds", "0", "--iterations", "100000", "--workers", "2", "--config", str(tiny),
                          "--out", str(out))
    started = [out / "nav2d" / "memory-seed0", out / "nav2d" / "feedforward-seed0"]
    try:
        wait_for(lambda: all(finished_iterations(r) >= 1 for r in started), timeout=90)
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = finish(proc, 90)
    assert proc.returncode == 128 + signal.SIGINT
    no_traceback(err)

    assert cli_main(["reproduce", "--report-only", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    missing = {r["method"]: (r["status"], r["iterations"] >= 1, r["expected_iterations"])
               for r in summary["missing_runs"]}
    assert missing == {"memory": ("interrupted", True, 100000), "feedforward": ("interrupted", True, 100000),
                       "rwr-5": ("not started", False, None)}
    assert summary["expected_runs"] == 3 and len(summary["failed_runs"]) == 3
    markdown = (out / "summary.md").read_text()
    assert "## Missing runs" in markdown and "| nav2d/rwr-5-seed0 | not started | 0 |" in markdown
    assert "3 of 3 runs are not complete" in captured.err
    assert "nav2d/rwr-5-seed0: not started" in captured.err and "nav2d/memory-seed0: interrupted" in captured.err


# --------------------------------------------------------------------------- #
# Item 7: a worker killed with kill -9
# --------------------------------------------------------------------------- #
def test_a_killed_worker_fails_its_own_run_only(tmp_path, pointmass_sweep):
    # The sweep: conftest.pointmass_sweep, whose first jobs are "victim" (60 iterations, its worker
    # killed with kill -9 mid-run), "running" (30 iterations, on the other worker) and "waiting"
    # (3 iterations, not started when the victim dies); the jobs after these run in the same pool.
    out, rows, configs, seen = pointmass_sweep.dir, pointmass_sweep.rows, pointmass_sweep.configs, pointmass_sweep.killed
    victim, running, waiting = out / "victim", out / "running", out / "waiting"
    lost, others = rows["victim"], [rows["running"], rows["waiting"]]
    assert seen["other run was running"]
    assert lost["status"] == "failed" and lost["iterations"] >= 1
    assert lost["error"].startswith(f"WorkerLost: the worker running it (pid {seen['pid']}) died: "
                                    "it was killed by signal 9 (SIGKILL")
    assert [r["status"] for r in others] == ["complete", "complete"]
    for run_dir in (running, waiting):  # the same numbers as runs nobody disturbed
        clean = runner.train(configs[run_dir.name], tmp_path / f"clean-{run_dir.name}", progress=False, plots=False)
        assert numbers(read_results(run_dir)) == numbers(clean)
    assert plan_job(victim, configs["victim"]) == ("resume", None)  # the next sweep continues it
    assert (victim / "checkpoint.npz").is_file()
    # A worker that dies after its run completed loses nothing.
    after = lost_worker_row(to_dict(configs["waiting"]), str(waiting), 12345, -signal.SIGKILL)
    assert after["status"] == "complete" and after["error"] is None


# --------------------------------------------------------------------------- #
# Item 8, with item 4 across processes: stopping a sweep
# --------------------------------------------------------------------------- #
LONG_SWEEP = ["sweep", "--task", "pointmass", "--methods", "trajopt", "--seeds", "0-2", "--iterations", "100000",
              "--workers", "2"]


def test_a_stopped_sweep_saves_its_runs_without_a_traceback(tmp_path, capsys):
    out = tmp_path / "sweep"
    proc = memgps_process(*LONG_SWEEP, "--out", str(out))
    runs = [out / "trajopt-seed0", out / "trajopt-seed1"]
    try:
        wait_for(lambda: all(finished_iterations(r) >= 1 for r in runs), timeout=90)
        # A second sweep of the folder is refused, naming the one that runs.
        assert cli_main([*LONG_SWEEP[:-4], "--iterations", "3", "--out", str(out)]) == 2
        assert f"is in use by another memgps process (pid {proc.pid})" in capsys.readouterr().err
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = finish(proc, 90)
    assert proc.returncode == 128 + signal.SIGTERM
    no_traceback(err)
    for run in runs:
        results = read_results(run)
        assert results["status"] == "interrupted" and (run / "checkpoint.npz").is_file()
    assert not RunFolder(out / "trajopt-seed2").holds_run()  # never started
