"""Sweeps: failures are recorded and the others go on; stopped runs resume,
changed ones rerun; the workers stop with the sweep; the Ray backend."""

import json
import signal
import sys
from pathlib import Path

import pytest
from conftest import finish, finished_iterations, memgps_process, numbers, read_results, wait_for

from memgps.algorithms import local_models
from memgps.experiments import runner
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.experiments.run_folder import RunFolder
from memgps.experiments.sweep import failed_row, format_summary, plan_job, run_sweep

POINTMASS = {"task": "pointmass", "method": "trajopt", "iterations": 3}


def pointmass(**kw):
    return resolve({**POINTMASS, **kw})


def test_a_failing_run_is_recorded_and_the_others_go_on(pointmass_sweep):
    # The sweep: conftest.pointmass_sweep (one pool of workers for this test's runs and others').
    good, bad, locked = (pointmass_sweep.rows[name] for name in ("good", "singular", "locked"))
    assert good["status"] == "complete" and good["iterations"] == 3
    assert bad["status"] == "failed" and "regularization > 0" in bad["error"]
    # It failed in its first iteration: it keeps nothing, so the next sweep starts it afresh.
    assert not RunFolder(pointmass_sweep.dir / "singular").holds_run()
    assert locked["status"] == "failed" and "in use by another memgps process" in locked["error"]
    others = [pointmass_sweep.rows[name] for name in ("good", "reference", "stopped", "changed")]
    assert [r["status"] for r in others] == ["complete"] * 4  # the others went on
    text = format_summary([good, bad, locked])
    assert "singular failed: ValueError" in text and "| failed |" in text and "| complete |" in text


def test_plan_job_reuses_resumes_or_replaces(tmp_path, monkeypatch):
    assert plan_job(tmp_path / "empty", pointmass()) == ("new", None)
    runner.train(pointmass(), tmp_path / "done", progress=False, plots=False)
    action, results = plan_job(tmp_path / "done", pointmass())
    assert action == "reuse" and results["status"] == "complete"
    assert plan_job(tmp_path / "done", pointmass(iterations=4))[0] == "overwrite"
    assert plan_job(tmp_path / "done", pointmass(sampling={"samples_per_condition": 6}))[0] == "overwrite"
    (tmp_path / "done" / "config.toml").write_text("")  # damaged: run it again
    assert plan_job(tmp_path / "done", pointmass())[0] == "overwrite"

    real, calls = local_models.sample_teachers, {"n": 0}

    def interrupt_second(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(local_models, "sample_teachers", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        runner.train(pointmass(), tmp_path / "stopped", progress=False, plots=False)
    assert plan_job(tmp_path / "stopped", pointmass())[0] == "resume"


def test_rerunning_a_sweep_resumes_stopped_runs_and_reruns_changed_ones(pointmass_sweep):
    # The sweep: conftest.pointmass_sweep, which trained "reference" (complete), "stopped" (Ctrl-C in
    # its second iteration) and "changed" (3 iterations) before it asked for 3, 3 and 4 iterations.
    out, rows = pointmass_sweep.dir, pointmass_sweep.rows
    assert [rows[name]["status"] for name in ("reference", "stopped", "changed")] == ["complete"] * 3
    assert (out / "reference" / "results.json").read_bytes() == pointmass_sweep.reference_before  # not run again
    assert numbers(read_results(out / "stopped")) == numbers(pointmass_sweep.expected)  # resumed, same numbers
    assert rows["changed"]["iterations"] == 4 and runner.load_run_config(out / "changed").iterations == 4


def _workers_of(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _running(pid: int) -> bool:
    """Alive and not a zombie (a dead orphan may wait for a reaper)."""
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


LONG_SWEEP = ["sweep", "--task", "pointmass", "--methods", "trajopt", "--seeds", "0,1", "--iterations", "100000"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
# SIGTERM of a sweep is also tests/test_sweep_reliability.py's stopped sweep (runs saved, no traceback):
# that case runs with the slow suite, to keep the default one under 3 minutes.
@pytest.mark.parametrize("sig", [signal.SIGKILL, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)],
                         ids=["SIGKILL", "SIGTERM"])
def test_stopping_the_sweep_process_stops_its_workers(tmp_path, sig):
    out = tmp_path / "sweep"
    proc = memgps_process(*LONG_SWEEP, "--out", str(out))
    runs = [out / "trajopt-seed0", out / "trajopt-seed1"]
    wait_for(lambda: all(finished_iterations(r) >= 1 for r in runs), timeout=120)
    workers = _workers_of(proc.pid)
    assert len(workers) >= 2
    proc.send_signal(sig)
    _, err = finish(proc, 60)
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM and "Traceback" not in err
    wait_for(lambda: not any(_running(w) for w in workers), timeout=30)
    for run in runs:  # each worker saved its run before it stopped
        results = read_results(run)
        assert results["status"] == "interrupted" and len(results["iterations"]) >= 1
        assert (run / "checkpoint.npz").is_file()


def test_failed_row_without_results():
    row = failed_row({"method": "memory", "seed": 3, "task": "nav2d"}, "/nonexistent/run", ValueError("x"))
    assert row["status"] == "failed" and row["error"] == "ValueError: x" and row["distance"] == []
    assert "run failed: ValueError: x" in format_summary([row])


@pytest.mark.ray
@pytest.mark.slow  # 8 s, most of it starting Ray: with the slow suite, so the default one stays under 3 minutes
def test_ray_backend_runs_a_two_run_pointmass_sweep(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        rows = run_sweep(task="pointmass", methods=["trajopt"], seeds=[0, 1], out_dir=tmp_path,
                         overrides={"iterations": 2}, backend="ray")
    finally:
        ray.shutdown()
    assert [(r["seed"], r["status"], r["iterations"]) for r in rows] == [(0, "complete", 2), (1, "complete", 2)]
    local = runner.train(pointmass(iterations=2), tmp_path / "local", progress=False, plots=False)
    assert numbers(read_results(tmp_path / "trajopt-seed0")) == numbers(local)


def test_sweep_cli_takes_the_task_of_its_config_file_and_its_summary_records_failures(tmp_path, toml_file, capsys):
    # One sweep for two checks (its worker costs seconds to start): the task comes from the config
    # file (no --task), and a run that fails is in summary.json and summary.md, next to the one that did not.
    config = toml_file('task = "pointmass"\niterations = 2\n')
    out = tmp_path / "s"
    args = ["sweep", "--methods", "trajopt", "--seeds", "0,1", "--workers", "1", "--config", str(config)]
    with RunFolder(out / "trajopt-seed1"):  # another process is writing this one
        assert cli_main([*args, "--out", str(out)]) == 1  # not every run completed
    assert read_results(out / "trajopt-seed0")["task"] == "pointmass"
    printed = capsys.readouterr().out
    assert "| complete |" in printed and "| failed |" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert [r["status"] for r in summary] == ["complete", "failed"]
    assert summary[1]["status"] == "failed" and "in use" in summary[1]["error"]
    assert "trajopt-seed1 failed: RunFolderError" in (out / "summary.md").read_text()
    assert (out / "comparison.png").is_file()


@pytest.mark.parametrize("text, reason", [
    ("a", "'a' is not a seed or a range of seeds"),
    ("-1", "'-1' is not a seed or a range of seeds"),
    ("0-", "'0-' is not a seed or a range of seeds"),
    ("0-1e11", "'0-1e11' is not a seed or a range of seeds"),
    ("0-50000000", "names more than 10000 seeds"),
    ("4294967296", "larger than 4294967295"),
    ("5-3", "empty range '5-3'"),
])
def test_bad_seed_lists_are_one_line_errors(text, reason):
    from memgps.experiments.sweep import parse_seeds

    with pytest.raises(ValueError, match=reason):
        parse_seeds(text)


def test_seed_lists_name_each_seed_once():
    from memgps.experiments.sweep import parse_seeds

    assert parse_seeds("3, 1-2,3,2") == [3, 1, 2]


@pytest.mark.parametrize("argv, message", [
    (["--workers", "0"], "argument --workers: expected an integer >= 1; got 0"),
    (["--workers", "-1"], "argument --workers: expected an integer >= 1; got -1"),
    (["--random-conditions", "-2"], "argument --random-conditions: expected an integer >= 0; got -2"),
    (["--condition-seed", "-5"], "argument --condition-seed: expected an integer >= 0; got -5"),
])
def test_sweep_counts_are_checked_before_anything_runs(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as stop:
        cli_main(["sweep", "--task", "pointmass", "--out", str(tmp_path / "s"), *argv])
    assert stop.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_a_method_named_twice_runs_once(tmp_path, monkeypatch):
    import memgps.experiments.sweep as sweep_module

    seen = {}
    monkeypatch.setattr(sweep_module, "run_sweep", lambda **kw: seen.update(kw) or [])
    assert cli_main(["sweep", "--task", "pointmass", "--methods", "trajopt", "trajopt", "--seeds", "0,0",
                     "--out", str(tmp_path / "s")]) == 0
    assert seen["methods"] == ["trajopt"] and seen["seeds"] == [0]


def test_a_seed_too_large_for_the_generators_is_a_config_error():
    from memgps.errors import ConfigError

    with pytest.raises(ConfigError, match="seed must be an integer >= 0 and <= 4294967295"):
        pointmass(seed=2**64)
