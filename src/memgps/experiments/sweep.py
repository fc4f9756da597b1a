"""Many runs at once: every (method, seed) of a task, compared.

Runs go to ``OUT/METHOD-seedN`` (each a normal run folder). Before training,
each run folder is looked at (:func:`plan_job`): a complete run made with
exactly the requested configuration is reused; a stopped one (interrupted,
killed or failed) with that configuration is resumed from its checkpoint; a
run made with another configuration, or of a task file that changed since
the run copied it (:mod:`memgps.experiments.task_copy`), is replaced. So rerunning an
interrupted sweep continues it, and changing a setting reruns what it changes.
A run that fails is recorded as failed, with its error, and the others go on.
The sweep writes ``summary.json``, ``summary.md`` and ``comparison.png`` to
``OUT``.

One sweep at a time writes a sweep folder: :func:`run_sweep` (and
:func:`memgps.experiments.reproduce.run_reproduction`) hold an exclusive
lock on ``OUT/.sweep.lock`` (:func:`lock_folder`) while they run, and a
second sweep of the same folder stops with
:class:`~memgps.errors.RunFolderError` naming the folder and the process
holding it, before anything runs.

Backends: ``"local"``, processes on this machine (default); ``"ray"``,
Ray tasks on an existing cluster (``ray.init(address="auto")``) or a local
Ray instance, for when one machine is not enough (``pip install memgps[ray]``).

The local backend runs the runs in ``workers`` processes, one run at a
time each, and knows which run each process holds: a process that dies
(``kill -9``, the out-of-memory killer) fails its own run only, with a cause
naming it, and is replaced; the other runs go on, and rerunning the sweep
resumes the lost run from its checkpoint. Local workers stop with the
sweep: Ctrl-C or SIGTERM on the sweep process sends SIGTERM to its workers
(their runs save themselves as ``"interrupted"``), and each worker watches
its parent and stops the same way if the sweep process dies without
telling it (``kill -9``).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from multiprocessing import get_context
from multiprocessing.connection import wait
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


SWEEP_LOCK_FILE = ".sweep.lock"
"""The lock file of a sweep (or reproduction) folder; named apart from a run
folder's ``.lock``, so that a folder can be both without the two locks meeting."""


@contextmanager
def lock_folder(path: str | Path, what: str = "sweep folder") -> Iterator[None]:
    """Hold an exclusive lock on the folder ``path`` (which must exist) for
    the block: one sweep at a time writes it, so two sweeps never train the
    same run folders and write the same summary.

    The lock is an ``fcntl.flock`` on ``path/.sweep.lock``, which holds the
    pid of its holder; the kernel drops it when the process ends, however it
    ends, so a stale lock never blocks the next sweep. ``what`` names the
    folder in errors ("sweep folder", "reproduction folder").

    Raises:
        RunFolderError: another process holds the lock (the message names
            the folder and that process's pid), or the lock file cannot be
            created.
    """
    from memgps.experiments.run_folder import acquire_lock, release_lock

    fd = acquire_lock(Path(path), SWEEP_LOCK_FILE, what)
    try:
        yield
    finally:
        release_lock(fd)


def _run_one(config_dict: dict, out_dir: str, mode: str = "new") -> dict:
    """Worker: one training run; never raises, a failure (or a stop by
    SIGTERM, which the run saves as ``"interrupted"``) is a summary row."""
    try:
        from memgps.experiments.config import RunConfig, from_dict
        from memgps.experiments.runner import train

        config = from_dict(RunConfig, config_dict)
        results = train(
            config, out_dir, progress=False, plots=True, resume=mode == "resume", overwrite=mode == "overwrite"
        )
        return summary_row(results, out_dir)
    except KeyboardInterrupt as exc:  # the run saved itself as "interrupted"
        return failed_row(config_dict, out_dir, exc, status="interrupted")
    except Exception as exc:
        return failed_row(config_dict, out_dir, exc)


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
    if not same or _task_changed(run_dir, config):
        return "overwrite", None
    try:
        results = load_results(run_dir)
    except RunFolderError:
        return "resume", None  # the checkpoint holds the results too
    complete = results.get("status") == "complete" and len(results["iterations"]) >= config.iterations
    return ("reuse", results) if complete else ("resume", None)


def _task_changed(run_dir: Path, config) -> bool:
    """Whether a task-file run's task file (or an MJCF file it names) changed
    since the run copied it: the run is of another task now, and is rerun."""
    from memgps.experiments.task_copy import is_task_file_run, source_changes

    if not is_task_file_run(config):
        return False
    try:
        return bool(source_changes(run_dir))
    except RunFolderError:  # a damaged record: rerun
        return True


def run_jobs(
    jobs: Sequence[tuple[str | Path, Any]], *, workers: int = 2, backend: str = "local", progress: bool = True
) -> list[dict]:
    """Train every ``(run_dir, RunConfig)`` as :func:`plan_job` says. Returns
    the summary rows, in job order (failed runs have ``"status": "failed"``
    and their ``"error"``). A run folder named by several jobs of the same
    configuration is trained once (each of those jobs gets its row).

    Raises:
        ConfigError: ``backend`` is unknown, or two jobs name the same run
            folder with different configurations.
    """
    from memgps.experiments.config import to_dict
    from memgps.experiments.runner import same_config
    from memgps.experiments.signals import signals_interrupt

    if backend not in ("local", "ray"):
        raise ConfigError(f"backend must be 'local' or 'ray'; got {backend!r}")
    first: dict[Path, tuple[str, Any]] = {}  # folder -> (run_dir as its first job names it, config)
    names = []
    for run_dir, config in jobs:
        folder = Path(run_dir).resolve()
        if folder not in first:
            first[folder] = (str(run_dir), config)
        elif not same_config(first[folder][1], config):
            raise ConfigError(
                f"jobs: the run folder {str(run_dir)!r} is named twice, with different configurations; "
                "expected one folder per run"
            )
        names.append(first[folder][0])
    rows: dict[str, dict] = {}
    todo = []
    for run_dir, config in first.values():
        action, previous = plan_job(Path(run_dir), config)
        if action == "reuse":
            rows[run_dir] = summary_row(previous, run_dir)
        else:
            todo.append((to_dict(config), run_dir, action))
    with signals_interrupt():
        done = _run_local(todo, workers, progress) if backend == "local" else _run_ray(todo)
    rows.update({r["run_dir"]: r for r in done})
    return [rows[name] for name in names]


def unique(values: Sequence[Any], name: str) -> list[Any]:
    """``values`` without repeats, in their order: a method or seed named
    twice runs once. Raises ConfigError naming ``name`` when ``values`` is a
    string (a single name where a list is expected) or empty."""
    if isinstance(values, (str, bytes)):
        raise ConfigError(f"{name} must be a list; got the string {values!r} (write [{values!r}] for one)")
    values = list(dict.fromkeys(values))
    if not values:
        raise ConfigError(f"{name} is empty; expected at least one")
    return values


def sweep_task(task: str | None, overrides: Mapping[str, Any] | None, config_file: str | Path | None) -> str:
    """The task of a sweep: ``task`` if given, else the config file's, else the default."""
    from memgps.experiments.config import resolve

    if task is not None:
        return task
    return resolve(dict(overrides or {}), config_file).task


def default_sweep_methods(task: str) -> list[str]:
    """The methods a sweep of ``task`` runs when none are named: the task's
    method (:func:`memgps.tasks.registry.default_method`) and its feedforward
    control, the same algorithm and network without memory states (if one
    is registered)."""
    from memgps.algorithms.registry import counterpart
    from memgps.tasks.registry import default_method

    method = default_method(task)
    control = counterpart(method, memory=False)
    return [method] if control is None or control == method else [method, control]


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
    file's task, else the default. A method or seed named twice runs once.
    Returns the summary rows.

    The sweep folder is locked while the sweep runs (:func:`lock_folder`).

    Raises:
        RunFolderError: another process is sweeping ``out_dir``.
        ConfigError: ``methods`` or ``seeds`` is empty or a string, or a
            setting is wrong.
    """
    from memgps.experiments.config import resolve
    from memgps.experiments.plots import plot_comparison
    from memgps.tasks.registry import random_task_options

    methods, seeds = unique(methods, "methods"), unique(seeds, "seeds")
    task = sweep_task(task, overrides, config_file)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with lock_folder(out, "sweep folder"):
        condition_sets = (
            [(f"-cond{condition_seed + k}", random_task_options(task, condition_seed + k))
             for k in range(random_conditions)]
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
        from memgps.experiments.run_folder import strict_json

        (out / "summary.json").write_text(strict_json(rows))
        (out / "summary.md").write_text(format_summary(rows) + "\n")
        finished = [r for r in rows if r["distance"]]
        if finished:
            plot_comparison(finished, out / "comparison.png")
    return rows


# --------------------------------------------------------------------------- #
# Local processes
# --------------------------------------------------------------------------- #
_ORPHANED = threading.Event()
"""Set in a worker whose sweep process has died."""
PARENT_POLL_S = 0.5
ORPHAN_GRACE_S = 60.0
"""How long a worker told to stop (SIGTERM) may take to save its run before
it is killed: by its sweep process, or by itself when orphaned."""
EXIT_GRACE_S = 30.0
"""How long a worker that has sent its row may take to exit before it is killed."""


class WorkerLost(RuntimeError):
    """The process running a run died without reporting (``kill -9``, the
    out-of-memory killer, a crash in native code)."""


def worker_sim_threads(workers: int) -> int:
    """Simulation threads per run when ``workers`` runs share the CPUs."""
    return max(1, usable_cpus() // max(1, workers))


def _worker_init(parent_pid: int, sim_threads: int) -> None:
    """Worker start-up: leave Ctrl-C to the sweep process (which stops the
    workers with SIGTERM), watch for the sweep process dying, and cap the
    run's simulation threads at this worker's share of the CPUs (unless the
    user set ``$MEMGPS_SIM_THREADS``)."""
    os.environ.setdefault(SIM_THREADS_ENV, str(sim_threads))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="memgps-watch-parent").start()


def _watch_parent(parent_pid: int) -> None:
    """When the parent is gone (this process is re-parented), stop: SIGTERM
    makes the run save itself as "interrupted" (the worker then exits); the
    grace period bounds a run that cannot stop."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    _ORPHANED.set()
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(ORPHAN_GRACE_S)
    os._exit(128 + signal.SIGTERM)


def _worker_main(conn, parent_pid: int, sim_threads: int) -> None:
    """A worker process: runs the jobs (``(config dict, run_dir, mode)``)
    that come through ``conn``, one at a time, and sends back each one's
    summary row. It ends when the sweep closes the pipe, or after a run that
    was stopped (SIGTERM: from the sweep, or from anyone else)."""
    from memgps.experiments.signals import signals_interrupt

    _worker_init(parent_pid, sim_threads)
    try:
        with signals_interrupt():
            while True:
                row = _run_one(*conn.recv())
                conn.send(row)
                if row["status"] == "interrupted":
                    break
    except (KeyboardInterrupt, EOFError, OSError):  # stopped while idle, or the sweep is done or gone
        pass
    finally:
        conn.close()
        if _ORPHANED.is_set():
            os._exit(128 + signal.SIGTERM)


class _Worker:
    """A worker process, the pipe to it, and the job it is running (if any).

    The sweep knows which job each worker holds, so a worker that dies fails
    that job only (a ``ProcessPoolExecutor`` breaks when one of its workers
    dies, and fails every job it holds)."""

    def __init__(self, context, sim_threads: int):
        self.conn, child_end = context.Pipe()
        self.process = context.Process(
            target=_worker_main, args=(child_end, os.getpid(), sim_threads), name="memgps-sweep-worker"
        )
        self.job: tuple[dict, str, str] | None = None
        self.reusable = True
        try:
            self.process.start()
        finally:
            child_end.close()  # the worker holds it now: its exit ends the pipe

    def start(self, job: tuple[dict, str, str]) -> None:
        self.job = job
        try:
            self.conn.send(job)
        except OSError:  # the worker just died; row() reports it
            pass

    def row(self) -> dict:
        """The summary row of the job, once ``conn`` is ready: the one the
        worker sent, or, if it died without sending one, :func:`lost_worker_row`."""
        config_dict, run_dir, _ = self.job
        try:
            row = self.conn.recv()
        except (EOFError, OSError):
            self.close()
            return lost_worker_row(config_dict, run_dir, self.process.pid, self.process.exitcode)
        self.job = None
        self.reusable = row["status"] != "interrupted"  # a stopped worker is on its way out
        return row

    def close(self) -> None:
        """Close the pipe (an idle worker then exits) and reap the process,
        killing it if it does not exit within :data:`EXIT_GRACE_S`."""
        self.conn.close()
        self.process.join(timeout=EXIT_GRACE_S)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()


def lost_worker_row(config_dict: dict, run_dir: str, pid: int | None, exitcode: int | None) -> dict:
    """The summary row of a run whose worker (process ``pid``) ended with
    ``exitcode`` without reporting: what its folder holds, ``"failed"``
    with the cause, unless its ``results.json`` says the run of exactly this
    configuration completed (the worker died after the run ended)."""
    from memgps.experiments.config import RunConfig, from_dict
    from memgps.experiments.runner import load_results, load_run_config, same_config

    try:
        results = load_results(run_dir)
        if (results.get("status") == "complete" and len(results["iterations"]) >= config_dict["iterations"]
                and same_config(load_run_config(run_dir), from_dict(RunConfig, config_dict))):
            return summary_row(results, run_dir)
    except (ConfigError, RunFolderError, OSError, KeyError, TypeError):
        pass
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = "an unknown signal"
        how = f"was killed by signal {-exitcode} ({name}"
        how += ", which the out-of-memory killer sends)" if -exitcode == signal.SIGKILL else ")"
    else:
        how = f"exited with code {exitcode} before it reported"
    cause = WorkerLost(
        f"the worker running it (pid {pid}) died: it {how}; the other runs went on. "
        "Rerun the sweep to resume this run from its last finished iteration"
    )
    return failed_row(config_dict, run_dir, cause)


def _run_local(jobs: list[tuple[dict, str, str]], workers: int, progress: bool = True) -> list[dict]:
    """Run ``jobs`` (``(config dict, run_dir, mode)``) in at most ``workers``
    worker processes; rows in the order the runs end. A worker that dies is
    replaced, and its run alone is recorded as failed.

    "spawn": fresh interpreters, so no thread pools or RNG state of the
    sweep process leak into the runs."""
    if not jobs:
        return []
    from tqdm.auto import tqdm

    context = get_context("spawn")
    sim_threads = worker_sim_threads(workers)
    waiting = list(jobs)
    idle: list[_Worker] = []
    busy: dict[Any, _Worker] = {}
    rows = []
    try:
        with tqdm(total=len(jobs), desc="sweep", unit="run", disable=not progress) as bar:
            while waiting or busy:
                while waiting and len(busy) < max(1, workers):
                    worker = _idle_worker(idle) or _Worker(context, sim_threads)
                    worker.start(waiting.pop(0))
                    busy[worker.conn] = worker
                for conn in wait(list(busy)):
                    worker = busy[conn]
                    row = worker.row()
                    del busy[conn]  # only now: a stop while reading the row still stops this worker
                    if worker.reusable and worker.process.is_alive():
                        idle.append(worker)
                    else:
                        worker.close()
                    rows.append(row)
                    bar.update(1)
                    bar.set_postfix_str(f"{row['method']} seed {row['seed']}: {_outcome(row)}")
    finally:
        # Done: the idle workers exit when their pipes close. Ctrl-C or
        # SIGTERM on the sweep process (or an error in it): the busy ones are
        # stopped too.
        _stop_workers(list(busy.values()), idle)
    return rows


def _idle_worker(idle: list[_Worker]) -> _Worker | None:
    """A worker of ``idle`` that is still alive (taken from the list), if any."""
    while idle:
        worker = idle.pop()
        if worker.process.is_alive():
            return worker
        worker.close()
    return None


def _outcome(row: dict) -> str:
    if row["status"] != "complete":
        return row["status"]
    return f"{sum(row['success'])}/{len(row['success'])} ok"


def _stop_workers(busy: list[_Worker], idle: list[_Worker]) -> None:
    """SIGTERM the ``busy`` workers (their runs save themselves as
    "interrupted") and close every pipe (the workers then exit; one still
    sending its row gets a broken pipe instead of waiting for a reader);
    give them :data:`ORPHAN_GRACE_S` to exit, then kill the ones left."""
    for worker in busy:
        worker.process.terminate()
    for worker in busy + idle:
        worker.conn.close()
    deadline = time.monotonic() + ORPHAN_GRACE_S
    for worker in busy + idle:
        worker.process.join(timeout=max(0.0, deadline - time.monotonic()))
    for worker in busy + idle:
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join()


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


def _number(x) -> str:
    """A distance in a table (``nan`` for one that is not finite: null in results.json)."""
    return "nan" if x is None else f"{x:.3f}"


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
        cells = [f"{_number(x)}{'' if s else ' (fail)'}" for x, s in zip(r["distance"], r["success"])]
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
