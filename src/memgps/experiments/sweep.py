"""Many runs at once: every (method, seed) of a task, compared.

Runs go to ``OUT/METHOD-seedN`` (each a normal run folder). Before training,
each run folder is looked at (:func:`plan_job`): a complete run made with
exactly the requested configuration is reused; a stopped one (interrupted,
killed or failed) with that configuration is resumed from its checkpoint; a
run made with another configuration is replaced. So rerunning an
interrupted sweep continues it, and changing a setting reruns what it changes.
A run that fails is recorded as failed, with its error, and the others go on.
The sweep writes ``summary.json``, ``summary.md`` and ``comparison.png`` to
``OUT``.

Backends: ``"local"``, a process pool on this machine (default); ``"ray"``,
Ray tasks on an existing cluster (``ray.init(address="auto")``) or a local
Ray instance, for when one machine is not enough (``pip install memgps[ray]``).

Local workers stop with the sweep: Ctrl-C or SIGTERM on the sweep process
sends SIGTERM to its workers (their runs save themselves as
``"interrupted"``), and each worker watches its parent and stops the same way
if the sweep process dies without telling it (``kill -9``).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from memgps.errors import ConfigError, RunFolderError
from memgps.threads import SIM_THREADS_ENV, usable_cpus


MAX_SEEDS = 10_000
"""The most seeds one ``--seeds`` may name (a typo such as ``0-50000000``
would otherwise plan millions of runs)."""


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,7"`` -> [0, 2, 7]; repeated seeds
    once. Raises ValueError with a one-line reason."""
    from memgps.experiments.config import MAX_SEED

    def seed(word: str, part: str) -> int:
        if not word.strip().isdigit():
            raise ValueError(f"{part!r} is not a seed or a range of seeds: give integers >= 0 as 0-4 or 0,2,7")
        value = int(word)
        if value > MAX_SEED:
            raise ValueError(f"seed {value} is larger than {MAX_SEED}")
        return value

    seeds: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        a = seed(lo, part)
        b = seed(hi, part) if sep else a
        if b < a:
            raise ValueError(f"empty range {part!r}")
        if len(seeds) + b - a + 1 > MAX_SEEDS:
            raise ValueError(f"{text!r} names more than {MAX_SEEDS} seeds")
        seeds.extend(range(a, b + 1))
    if not seeds:
        raise ValueError(f"no seeds in {text!r}")
    return list(dict.fromkeys(seeds))


def _run_one(config_dict: dict, out_dir: str, mode: str = "new") -> dict:
    """Worker: one training run; never raises, a failure is a summary row."""
    from memgps.experiments.config import RunConfig, from_dict
    from memgps.experiments.runner import train

    try:
        config = from_dict(RunConfig, config_dict)
        results = train(
            config, out_dir, progress=False, plots=True, resume=mode == "resume", overwrite=mode == "overwrite"
        )
        return summary_row(results, out_dir)
    except KeyboardInterrupt as exc:  # the run saved itself as "interrupted"
        if _IN_POOL.is_set():  # the sweep (or whoever sent SIGTERM) stops this worker
            os._exit(128 + signal.SIGTERM)
        return failed_row(config_dict, out_dir, exc, status="interrupted")
    except Exception as exc:
        return failed_row(config_dict, out_dir, exc)
    finally:
        if _ORPHANED.is_set():
            os._exit(128 + signal.SIGTERM)


STABLE_LAST = 3
"""A run is *stable* when every condition succeeds at each of its last 3 iterations."""


def summary_row(results: dict, out_dir: str) -> dict:
    """One run's line in a sweep summary (from its ``results.json`` content)."""
    final = results.get("final") or {}
    rows = results.get("iterations", [])
    per_iteration = [int(sum(r["success"])) for r in rows]
    M = len(rows[-1]["success"]) if rows else 0
    return {
        "method": results["method"],
        "seed": results["seed"],
        "task": results.get("task"),
        "run_dir": str(out_dir),
        "status": results.get("status"),
        "iterations": len(rows),
        "samples": rows[-1]["samples"] if rows else 0,
        "distance": final.get("distance", []),
        "success": final.get("success", []),
        "all_success": final.get("all_success", False),
        "success_per_iteration": per_iteration,
        "stable": len(rows) >= STABLE_LAST and all(c == M for c in per_iteration[-STABLE_LAST:]),
        "thresholds": results.get("thresholds", []),
        "wall_s": results.get("wall_s"),
        "error": results.get("error"),
    }


def failed_row(config_dict: dict, out_dir: str, exc: BaseException, status: str = "failed") -> dict:
    """The summary row of a run that raised ``exc``: from its ``results.json``
    if the run wrote one, else from its configuration alone."""
    from memgps.experiments.runner import load_results

    error = f"{type(exc).__name__}: {exc}"
    results = None
    if not isinstance(exc, RunFolderError):  # else results.json may be another run's
        try:
            results = load_results(out_dir)
        except (RunFolderError, OSError):
            results = None
    if results is not None:
        return {**summary_row(results, out_dir), "status": status, "error": error}
    return {
        "method": config_dict.get("method"),
        "seed": config_dict.get("seed"),
        "task": config_dict.get("task"),
        "run_dir": str(out_dir),
        "status": status,
        "iterations": 0,
        "samples": 0,
        "distance": [],
        "success": [],
        "all_success": False,
        "success_per_iteration": [],
        "stable": False,
        "thresholds": [],
        "wall_s": None,
        "error": error,
    }


def plan_job(run_dir: Path, config) -> tuple[str, dict | None]:
    """What to do with ``run_dir`` for ``config``: ``("reuse", results)``
    for a complete run of exactly ``config``; ``("resume", None)`` for a
    stopped one; ``("new", None)`` for an empty folder; ``("overwrite", None)``
    for a run of another configuration (or one whose files are unreadable)."""
    from memgps.experiments.run_folder import RunFolder
    from memgps.experiments.runner import load_results, load_run_config, same_config

    if not RunFolder(run_dir).holds_run():
        return "new", None
    try:
        same = same_config(load_run_config(run_dir), config)
    except (ConfigError, RunFolderError):
        return "overwrite", None
    if not same:
        return "overwrite", None
    try:
        results = load_results(run_dir)
    except RunFolderError:
        return "resume", None  # the checkpoint holds the results too
    complete = results.get("status") == "complete" and len(results["iterations"]) >= config.iterations
    return ("reuse", results) if complete else ("resume", None)


def run_jobs(
    jobs: Sequence[tuple[str | Path, Any]], *, workers: int = 2, backend: str = "local", progress: bool = True
) -> list[dict]:
    """Train every ``(run_dir, RunConfig)`` as :func:`plan_job` says. Returns
    the summary rows, in job order (failed runs have ``"status": "failed"``
    and their ``"error"``)."""
    from memgps.experiments.config import to_dict
    from memgps.experiments.signals import signals_interrupt

    if backend not in ("local", "ray"):
        raise ConfigError(f"backend must be 'local' or 'ray'; got {backend!r}")
    rows: dict[str, dict] = {}
    todo = []
    for run_dir, config in jobs:
        action, previous = plan_job(Path(run_dir), config)
        if action == "reuse":
            rows[str(run_dir)] = summary_row(previous, str(run_dir))
        else:
            todo.append((to_dict(config), str(run_dir), action))
    with signals_interrupt():
        done = _run_local(todo, workers, progress) if backend == "local" else _run_ray(todo)
    rows.update({r["run_dir"]: r for r in done})
    return [rows[str(run_dir)] for run_dir, _ in jobs]


def sweep_task(task: str | None, overrides: Mapping[str, Any] | None, config_file: str | Path | None) -> str:
    """The task of a sweep: ``task`` if given, else the config file's, else the default."""
    from memgps.experiments.config import resolve

    if task is not None:
        return task
    return resolve(dict(overrides or {}), config_file).task


def run_sweep(
    *,
    task: str | None,
    methods: Sequence[str],
    seeds: Sequence[int],
    out_dir: str | Path,
    overrides: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
    workers: int = 2,
    backend: str = "local",
    random_conditions: int = 0,
    condition_seed: int = 100,
) -> list[dict]:
    """Train every ``(method, seed)``, on the task's conditions or, with
    ``random_conditions = K``, on ``K`` condition sets drawn from seeds
    ``condition_seed .. condition_seed + K - 1``. ``task=None``: the config
    file's task, else the default. Returns the summary rows."""
    from memgps.experiments.config import resolve
    from memgps.experiments.plots import plot_comparison
    from memgps.tasks.registry import random_task_options

    task = sweep_task(task, overrides, config_file)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    condition_sets = (
        [(f"-cond{condition_seed + k}", random_task_options(task, condition_seed + k)) for k in range(random_conditions)]
        if random_conditions
        else [("", None)]
    )
    jobs = []
    for method in methods:
        for suffix, options in condition_sets:
            for seed in seeds:
                layer = {**dict(overrides or {}), "task": task, "method": method, "seed": seed}
                if options is not None:
                    layer["task_options"] = {**dict(layer.get("task_options", {})), **options}
                jobs.append((out / f"{method}{suffix}-seed{seed}", resolve(layer, config_file)))
    rows = run_jobs(jobs, workers=workers, backend=backend)
    rows.sort(key=lambda r: (r["method"], r["run_dir"]))
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    (out / "summary.md").write_text(format_summary(rows) + "\n")
    finished = [r for r in rows if r["distance"]]
    if finished:
        plot_comparison(finished, out / "comparison.png")
    return rows


# --------------------------------------------------------------------------- #
# Local process pool
# --------------------------------------------------------------------------- #
_IN_POOL = threading.Event()
"""Set in the worker processes of the local pool."""
_ORPHANED = threading.Event()
"""Set in a pool worker whose sweep process has died."""
PARENT_POLL_S = 0.5
ORPHAN_GRACE_S = 60.0


def worker_sim_threads(workers: int) -> int:
    """Simulation threads per run when ``workers`` runs share the CPUs."""
    return max(1, usable_cpus() // max(1, workers))


def _worker_init(parent_pid: int, sim_threads: int) -> None:
    """Pool worker start-up: leave Ctrl-C to the sweep process (which stops
    the workers with SIGTERM), watch for the sweep process dying, and cap
    the runs' simulation threads at this worker's share of the CPUs (unless
    the user set ``$MEMGPS_SIM_THREADS``)."""
    os.environ.setdefault(SIM_THREADS_ENV, str(sim_threads))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _IN_POOL.set()
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="memgps-watch-parent").start()


def _watch_parent(parent_pid: int) -> None:
    """When the parent is gone (this process is re-parented), stop: SIGTERM
    makes a run save itself as "interrupted" (``_run_one`` then exits) and
    ends an idle worker; the grace period bounds a run that cannot stop."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    _ORPHANED.set()
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(ORPHAN_GRACE_S)
    os._exit(128 + signal.SIGTERM)


def _run_local(jobs: list[tuple[dict, str, str]], workers: int, progress: bool = True) -> list[dict]:
    if not jobs:
        return []
    from tqdm.auto import tqdm

    rows = []
    # "spawn": fresh interpreters, so no thread pools or RNG state leak across runs.
    pool = ProcessPoolExecutor(
        max_workers=max(1, workers), mp_context=get_context("spawn"), initializer=_worker_init,
        initargs=(os.getpid(), worker_sim_threads(workers)),
    )
    futures = {pool.submit(_run_one, cfg, run_dir, mode): (cfg, run_dir) for cfg, run_dir, mode in jobs}
    stopped = False
    try:
        with tqdm(total=len(futures), desc="sweep", unit="run", disable=not progress) as bar:
            for fut in as_completed(futures):
                row = _row_of(fut, *futures[fut])
                rows.append(row)
                bar.update(1)
                bar.set_postfix_str(f"{row['method']} seed {row['seed']}: {_outcome(row)}")
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM on the sweep process
        stopped = True
        _stop_workers(pool, futures)
        raise
    finally:
        if not stopped:
            pool.shutdown(cancel_futures=True)
    return rows


def _row_of(fut: Future, cfg: dict, run_dir: str) -> dict:
    try:
        return fut.result()
    except Exception as exc:  # the worker died (BrokenProcessPool), or the row could not be sent
        return failed_row(cfg, run_dir, exc)


def _outcome(row: dict) -> str:
    if row["status"] != "complete":
        return row["status"]
    return f"{sum(row['success'])}/{len(row['success'])} ok"


def _stop_workers(pool: ProcessPoolExecutor, futures: dict) -> None:
    """Cancel the queued runs and SIGTERM the running ones' workers."""
    for fut in futures:
        fut.cancel()
    # The executor has no public handle on its processes; _processes is stable
    # across CPython 3.8-3.13.
    processes = list(getattr(pool, "_processes", {}).values())
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=ORPHAN_GRACE_S)
    pool.shutdown(wait=False, cancel_futures=True)


# --------------------------------------------------------------------------- #
# Ray
# --------------------------------------------------------------------------- #
def _run_ray(jobs: list[tuple[dict, str, str]]) -> list[dict]:
    if not jobs:
        return []
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("backend 'ray' needs Ray: pip install 'memgps[ray]'") from exc
    if not ray.is_initialized():
        try:
            ray.init(address="auto")
        except ConnectionError:
            ray.init()
    remote = ray.remote(num_cpus=1)(_run_one)
    refs = [remote.remote(cfg, run_dir, mode) for cfg, run_dir, mode in jobs]
    rows = []
    for ref, (cfg, run_dir, _) in zip(refs, jobs):
        try:
            rows.append(ray.get(ref))
        except Exception as exc:  # the task's worker died
            rows.append(failed_row(cfg, run_dir, exc))
    return rows


def format_summary(rows: Sequence[dict]) -> str:
    """A markdown table: per run, the final distance per condition, success
    and status; then the errors of failed runs and a line per method."""
    if not rows:
        return "(no runs)"
    M = max(len(r["distance"]) for r in rows)
    head = "| run | " + "".join(f"d{m} | " for m in range(M)) + "success | stable | samples | wall s | status |"
    sep = "|" + "---|" * (M + 6)
    lines = [head, sep]
    for r in rows:
        cells = [f"{x:.3f}{'' if s else ' (fail)'}" for x, s in zip(r["distance"], r["success"])]
        cells += ["-"] * (M - len(cells))
        lines.append(
            f"| {Path(r['run_dir']).name} | " + "".join(f"{c} | " for c in cells)
            + f"{sum(r['success'])}/{len(r['success'])} | {'yes' if r.get('stable') else 'no'} | "
            f"{r['samples']} | {(r['wall_s'] or 0):.1f} | {r.get('status')} |"
        )
    for r in rows:
        if r.get("error"):
            lines.append(f"\n{Path(r['run_dir']).name} {r.get('status')}: {r['error']}")
    for method in sorted({r["method"] for r in rows}):
        sel = [r for r in rows if r["method"] == method]
        lines.append(
            f"\n{method}: all conditions succeed at the last iteration on {sum(r['all_success'] for r in sel)}/"
            f"{len(sel)} runs, at each of the last {STABLE_LAST} on {sum(bool(r.get('stable')) for r in sel)}/{len(sel)}"
        )
    return "\n".join(lines)
