"""Training runs: the main loop, and what a run leaves in its folder.

The loop reads like the paper's algorithm::

    for iteration in range(config.iterations):
        samples = algorithm.sample(rng)       # run each teacher p_i(u|x) (RWR: the policy itself)
        algorithm.iteration(samples)          # fit dynamics, optimize teachers, train policy
        evaluate(policy)                      # noise-free rollout from each condition
        log(...)                              # results.json, progress.csv, policy.npz, checkpoint.npz

A run folder holds

* ``config.toml`` -- the resolved configuration;
* ``results.json`` -- per-iteration results (rewritten atomically after every
  iteration, so a stopped run leaves a valid file of what it finished);
  ``"status"`` is ``"running"``, ``"complete"``, ``"interrupted"`` (Ctrl-C,
  SIGTERM, SIGHUP) or ``"failed"`` (with ``"error"``);
* ``progress.csv`` -- the same per-iteration distances as a table;
* ``policy.npz`` -- the latest delivered policy (every method with a policy;
  :mod:`memgps.policies.files`);
* ``final_rollouts.npz`` -- the evaluation rollouts of the latest iteration;
* ``checkpoint.npz`` -- everything the next iteration needs (the
  algorithm's state tree, the generators, the results so far), written last
  in every iteration: :func:`resume` continues from it with the numbers an
  uninterrupted run would have given;
* ``task/`` -- a task-file run's copy of its task file and MJCF files, which
  it reads instead of the originals (:mod:`memgps.experiments.task_copy`);
* ``distance_vs_samples.png``, ``cost_vs_samples.png``, ``trajectories.png``
  -- the paper's plots, drawn from the files above only
  (:mod:`memgps.experiments.plots`);
* ``.lock`` (and, while a run replaces another, ``.replaced/``): see
  :mod:`memgps.experiments.run_folder`.

A run that stops before it has finished its first iteration keeps nothing:
its files are removed (or the run it was replacing is put back), so the
same command starts it again.
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from memgps.algorithms.local_models import layout_for
from memgps.algorithms.registry import get_method
from memgps.core.memory import MemoryLayout
from memgps.core.state import generator_state, load_tree, save_tree, set_generator_state, write_atomic
from memgps.errors import ConfigError, RunFolderError
from memgps.experiments.config import RunConfig, build_run_task, run_task_options, save_config, to_dict, upgrade_settings
from memgps.experiments.diagnostics import iteration_diagnostics
from memgps.experiments.evaluation import TrainedPolicy
from memgps.experiments.run_folder import (  # noqa: F401  (file names and loaders are part of this module's API)
    CHECKPOINT_FILE,
    CONFIG_FILE,
    LEGACY_POLICY_FILE,
    POLICY_FILE,
    PROGRESS_FILE,
    RESULTS_FILE,
    ROLLOUTS_FILE,
    RunFolder,
    load_results,
    load_run_config,
    strict_json as results_json,
)
from memgps.experiments.signals import deferred_stop, raise_held_stop, signals_interrupt
from memgps.experiments.task_copy import copy_task_files, folder_config, is_task_file_run, source_changes
from memgps.policies.files import load_policy_file, save_policy_file
from memgps.sampling import run_augmented, run_policy
from memgps.tasks.registry import build_task
from memgps.tasks.base import Task

CHECKPOINT_FORMAT = 1


def evaluate(task: Task, layout: MemoryLayout, algorithm) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free rollout from each condition: of the algorithm's delivered
    policy (a recurrent one carrying its hidden state), or, without one, of
    the teachers' means. Returns the augmented states ``(M, T, dX+dH)`` and
    observations ``(M, T, dO+dH)``."""
    policy = algorithm.delivered_policy
    if policy is not None:
        X, _, O, _ = run_policy(task, policy, layout)
        return X, O
    c = algorithm.controllers
    X, _, O, _ = run_augmented(task, np.arange(task.num_conditions), lambda t, x, o: c.act(t, x), layout)
    return X, O


def train(
    config: RunConfig,
    out_dir: str | Path,
    *,
    progress: bool = True,
    plots: bool = True,
    resume: bool = False,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run ``config`` and write its folder ``out_dir`` (see the module docstring).

    Args:
        config: the run.
        out_dir: its folder. Without ``resume`` or ``overwrite`` it must not
            hold a run yet.
        progress: show a progress bar.
        plots: draw the plots at the end (also when the run stops early).
        resume: continue the run in ``out_dir`` (made with ``config``) from
            its last finished iteration.
        overwrite: replace the run in ``out_dir``.

    Returns:
        The results (the content of ``results.json``).

    Raises:
        KeyboardInterrupt: Ctrl-C, or SIGTERM / SIGHUP as
            :class:`~memgps.experiments.signals.Terminated`, after the finished
            iterations are saved with ``"status": "interrupted"``.
        RunFolderError: the folder is locked by another run, holds a run
            (without ``resume`` / ``overwrite``), is not writable, or cannot
            be resumed.
        Exception: whatever failed inside the run, after the finished
            iterations are saved with ``"status": "failed"`` and the error.
    """
    if resume and overwrite:
        raise ValueError("pass resume=True or overwrite=True, not both")
    mode = "resume" if resume else "overwrite" if overwrite else "new"
    with open_run(config, out_dir, mode=mode, progress=progress, plots=plots) as run:
        return run.run()


def resume(out_dir: str | Path, *, progress: bool = True, plots: bool = True) -> dict[str, Any]:
    """Continue the run in ``out_dir`` with its own ``config.toml``."""
    return train(load_run_config(out_dir), out_dir, progress=progress, plots=plots, resume=True)


@contextmanager
def open_run(
    config: RunConfig, out_dir: str | Path, *, mode: str = "new", progress: bool = True, plots: bool = True
) -> Iterator[Run]:
    """The :class:`Run` of ``config`` in ``out_dir``, with the folder locked,
    SIGTERM / SIGHUP raising like Ctrl-C, and BLAS limited to the run's threads."""
    from threadpoolctl import threadpool_limits

    with signals_interrupt(), RunFolder(out_dir, mode) as folder:
        with threadpool_limits(limits=config.blas_threads, user_api="blas"):
            yield Run(config, folder, progress=progress, plots=plots)


def fresh_slots(config: RunConfig, iteration: int) -> list[int]:
    """The conditions replaced by fresh draws before ``iteration`` (when
    :func:`refreshes_before`): ``fresh_conditions`` of them, in turn."""
    F, M = config.fresh_conditions, config.train_conditions
    return sorted(((iteration - 1) * F + j) % M for j in range(F))


def refreshed_options(config: RunConfig, task_options: dict[str, Any], iteration: int) -> tuple[dict[str, Any], list[int]]:
    """``task_options`` after the fresh draws before ``iteration`` (when
    :func:`refreshes_before`), and the slots they replaced: what a run does
    and what :func:`memgps.experiments.generalization.conditions_met` replays."""
    from memgps.tasks.registry import replace_conditions

    slots = fresh_slots(config, iteration)
    return replace_conditions(config.task, task_options, slots, config.seed, iteration, config.condition_draws), slots


def refreshes_before(config: RunConfig, iteration: int) -> bool:
    """Whether fresh conditions are drawn before ``iteration`` of a run
    (``fresh_conditions``, during the first ``fresh_until`` of the iterations)."""
    return bool(config.fresh_conditions) and 0 < iteration < config.fresh_until * config.iterations


class Run:
    """One training run writing its (locked) folder; :meth:`run` runs it.

    After :meth:`run` returns or raises, ``results`` holds what was saved
    and ``restored`` says whether the run stopped before its first iteration
    and the run it was replacing came back (``--overwrite``).
    """

    def __init__(self, config: RunConfig, folder: RunFolder, *, progress: bool = True, plots: bool = True):
        self.config = config
        self.task_config = config
        """``config`` reading a task file from the run folder's copy (:mod:`memgps.experiments.task_copy`)."""
        self.folder = folder
        self.progress = progress
        self.plots = plots
        self.task: Task | None = None
        self.layout: MemoryLayout | None = None
        self.algorithm = None
        self.rng = np.random.default_rng(np.random.SeedSequence(config.seed).spawn(1)[0])
        self.results = _new_results(config)
        self.timing = {"sampling": 0.0, "evaluation": 0.0, "wall": 0.0}  # earlier sessions' wall time in "wall"
        self.restored = False
        self.cleared = False
        self.saved_iterations = 0
        """Iterations on disk (in results.json and the checkpoint)."""
        self._start = time.perf_counter()
        self._bar = None
        if folder.mode == "resume":
            self._check_task_sources()  # before anything says the run is resuming

    def _setup(self) -> None:
        """Build the task, the algorithm and the network."""
        self.task_options = run_task_options(self.task_config)
        self.task = build_task(self.config.task, self.task_options)
        self.layout = layout_for(self.task, self.config.memory_dim, self.config.memory.noise_var)
        method = get_method(self.config.method)
        if self.config.fresh_conditions and not method.replaces_conditions:
            raise ConfigError(f"fresh_conditions needs a method with teachers and a policy; {self.config.method!r} "
                              "cannot replace its conditions")
        self.algorithm = method.build(self.config, self.task, self.layout)
        self.results["conditions"] = self.task.condition_names()
        self.results["thresholds"] = self.task.thresholds(np.arange(self.task.num_conditions)).tolist()

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, Any]:
        resuming = self.folder.mode == "resume"
        if resuming:
            # Errors here leave the folder as it was: nothing is written yet.
            self.task_config = folder_config(self.config, self.folder.path)
            self._setup()
            self._restore()
        try:
            if not resuming:
                record = copy_task_files(self.config, self.folder.path)
                if record is not None:
                    self.results["task_file"] = record
                    self.task_config = folder_config(self.config, self.folder.path)
                self._setup()
                save_config(self.config, self.folder.file(CONFIG_FILE))
            self._start = time.perf_counter()
            self.results["status"] = "running"
            self.results.pop("error", None)
            self.results.pop("traceback", None)
            first = self.finished_iterations
            self._bar = _progress_bar(self.config, self.progress, first)
            for iteration in range(first, self.config.iterations):
                self._iteration(iteration)
                self.folder.discard_replaced()  # the new run has a checkpoint now
        except KeyboardInterrupt:
            self._stop("interrupted", None)
            raise
        except Exception as exc:
            self._stop("failed", exc)
            raise
        self._record_generalization()
        self._finish("complete")
        return self.results

    def _record_generalization(self) -> None:
        """A complete run of a task with a distribution of conditions records
        how its delivered policy does on unseen ones (results.json ->
        ``generalization``; ``memgps evaluate`` for more)."""
        from memgps.experiments.generalization import RUN_END_CONDITIONS, evaluate_policy
        from memgps.tasks.registry import task_distribution

        policy = self.algorithm.delivered_policy
        if policy is None or task_distribution(self.task_config.task, self.task_config.task_options) is None:
            return
        report = evaluate_policy(self.task_config, policy, self.layout, RUN_END_CONDITIONS, seed=0, trained=self.task)
        self.results["generalization"] = {k: report[k] for k in
                                          ("conditions", "seed", "success_rate", "interval_95", "distance_median")}

    @property
    def finished_iterations(self) -> int:
        return len(self.results["iterations"])

    def _iteration(self, iteration: int) -> None:
        raise_held_stop()  # a stop that landed where it could not raise (numba compiling)
        if refreshes_before(self.config, iteration):
            self._refresh_conditions(iteration)
        config, task, algorithm, M = self.config, self.task, self.algorithm, self.task.num_conditions
        t0 = time.perf_counter()
        samples = algorithm.sample(self.rng)
        t1 = time.perf_counter()
        info = algorithm.iteration(samples)
        t2 = time.perf_counter()
        states, observations = evaluate(task, self.layout, algorithm)
        distance = task.distance(states[..., : task.state_dim], np.arange(M))
        success = distance < np.asarray(self.results["thresholds"])
        policy, teachers = algorithm.delivered_policy, algorithm.controllers
        diagnostics = (
            {}
            if policy is None or teachers is None
            else iteration_diagnostics(task, self.layout, teachers, samples, policy.mean, states, observations)
        )
        t3 = time.perf_counter()
        # A stop signal waits until the iteration is recorded and checkpointed.
        with deferred_stop():
            self.timing["sampling"] += t1 - t0
            self.timing["evaluation"] += t3 - t2
            self.results["iterations"].append(
                {
                    "iteration": iteration,
                    "samples": (iteration + 1) * M * config.sampling.samples_per_condition,
                    "distance": distance.tolist(),
                    "success": success.tolist(),
                    **algorithm.iteration_record(info),
                    **({"diagnostics": diagnostics} if diagnostics else {}),
                    "iteration_s": round(t3 - t0, 4),
                }
            )
            self.results["final"] = _final(distance, success)
            self._update_timing()
            self._write_iteration_files(states)
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str("d=[" + " ".join(f"{d:.3f}" for d in distance) + f"] ok={int(success.sum())}/{M}")

    def _refresh_conditions(self, iteration: int) -> None:
        """Replace ``fresh_conditions`` of the conditions, in turn, by fresh
        draws (their teachers start from the current policy), during the
        first ``fresh_until`` of the iterations."""
        M = self.task.num_conditions
        self.task_options, slots = refreshed_options(self.config, self.task_options, iteration)
        self.task = build_task(self.config.task, self.task_options)
        samples = self.config.fresh_teacher_samples or self.config.sampling.samples_per_condition
        self.algorithm.replace_conditions(self.task, slots, self.rng, samples)
        self.results["conditions"] = self.task.condition_names()
        self.results["thresholds"] = self.task.thresholds(np.arange(M)).tolist()

    # ---------------------------------------------------------- stopping
    def _stop(self, status: str, exc: BaseException | None) -> None:
        """Save a run that stopped early. A new run that stopped before its
        first iteration keeps nothing: the run it was replacing comes back,
        or its files are removed (the folder holds no run, and the same
        command starts it again)."""
        if self.finished_iterations == 0 and self.folder.mode != "resume":
            if self._bar is not None:
                self._bar.close()
            if self.folder.restore_replaced():
                self.restored = True
            else:
                self.folder.remove_run_files()
                self.cleared = True
            return
        if exc is not None:
            self.results["error"] = f"{type(exc).__name__}: {exc}"
            # Kept for debugging runs whose output nobody saw (sweep workers).
            self.results["traceback"] = "".join(traceback.format_exception(exc))
        self._finish(status)

    def _finish(self, status: str) -> None:
        if self._bar is not None:
            self._bar.close()
        self.results["status"] = status
        self._update_timing()
        # results.json first: a second Ctrl-C during the plots loses only plots.
        self._write(RESULTS_FILE, results_json(self.results))
        if self.plots and self.results["iterations"]:
            from memgps.experiments.plots import plot_run

            plot_run(self.folder.path)

    def _update_timing(self) -> None:
        self.results["wall_s"] = round(self.timing["wall"] + time.perf_counter() - self._start, 3)
        self.results["timing_s"] = {
            "sampling": round(self.timing["sampling"], 4),
            **(self.algorithm.clock.snapshot() if self.algorithm is not None else {}),
            "evaluation": round(self.timing["evaluation"], 4),
        }

    # ------------------------------------------------------- checkpoints
    def _write_iteration_files(self, states: np.ndarray) -> None:
        folder, task = self.folder, self.task
        self._write(RESULTS_FILE, results_json(self.results))
        self._write(PROGRESS_FILE, _progress_csv(self.results))
        if self.algorithm.delivered_policy is not None:
            save_policy_file(self.algorithm.delivered_policy, folder.file(POLICY_FILE))
            folder.file(LEGACY_POLICY_FILE).unlink(missing_ok=True)  # a resumed run's old policy.pt
        buf = io.BytesIO()
        np.savez(
            buf,
            states=states,
            trace_points=task.trace_points(states[..., : task.state_dim]),
            memory=states[..., task.state_dim :],
            iteration=self.finished_iterations - 1,
        )
        write_atomic(folder.file(ROLLOUTS_FILE), buf.getvalue())
        # Last: a run killed before this line resumes from the previous
        # iteration and redoes this one, identically.
        try:
            save_tree(folder.file(CHECKPOINT_FILE), self.checkpoint())
        except OSError as exc:
            raise self._write_error(CHECKPOINT_FILE, exc) from exc
        self.saved_iterations = self.finished_iterations

    def _write(self, name: str, text: str) -> None:
        try:
            write_atomic(self.folder.file(name), text)
        except OSError as exc:
            raise self._write_error(name, exc) from exc

    def _write_error(self, name: str, exc: OSError) -> RunFolderError:
        return RunFolderError(
            f"cannot write {self.folder.file(name)} ({exc.strerror or exc}); "
            f"{self.saved_iterations} of {self.config.iterations} iterations are saved in {self.folder.path}"
        )

    def checkpoint(self) -> dict[str, Any]:
        """The state tree of ``checkpoint.npz``."""
        return {
            "format": CHECKPOINT_FORMAT,
            "config": to_dict(self.config),
            "results": self.results,
            "rng": generator_state(self.rng),
            "torch_rng": _torch_rng_state(),
            "timing": {
                "sampling": self.timing["sampling"],
                "evaluation": self.timing["evaluation"],
                "wall": self.results["wall_s"],
                "clock": dict(self.algorithm.clock.totals),
            },
            "algorithm": self.algorithm.state_dict(),
            "task_options": self.task_options if self.config.fresh_conditions else None,
        }

    def _check_task_sources(self) -> None:
        """Refuse to resume a task-file run whose task file (or an MJCF file
        it names) changed since the run copied it: the run would go on, from
        its copy, with a task that is no longer the user's."""
        changes = source_changes(self.folder.path) if is_task_file_run(self.config) else None
        if changes:
            source = self.config.task_options["file"]
            raise RunFolderError(
                f"the task of the run in {str(self.folder.path)!r} {changes.describe()}\n"
                f"put the file back as it was (the run's copy is in {self.folder.file('task')}) to resume, "
                f"or start over on the edited file: memgps train --task-file {source} --out {self.folder.path} --overwrite"
            )

    def _restore(self) -> None:
        """Load the folder's checkpoint (none: the run stopped in its first
        iteration, and starts again)."""
        saved_config = load_run_config(self.folder.path)
        if not same_config(saved_config, self.config):
            raise RunFolderError(
                f"{self.folder.file(CONFIG_FILE)} is another configuration than the one asked for; "
                "resume the run with its own config (memgps train --resume DIR) or replace it (--overwrite)"
            )
        path = self.folder.file(CHECKPOINT_FILE)
        if not path.exists():
            return
        try:
            state = load_tree(path)
        except ValueError as exc:
            raise RunFolderError(f"{exc}; the run cannot be resumed (replace it with --overwrite)") from exc
        saved = state.get("config")
        try:
            saved = upgrade_settings(saved, str(path)) if isinstance(saved, dict) else saved
        except ConfigError as exc:
            raise RunFolderError(str(exc)) from exc
        if state.get("format") != CHECKPOINT_FORMAT or saved != _plain(to_dict(self.config)):
            raise RunFolderError(f"{path} was not written by this run's configuration; replace the run with --overwrite")
        try:
            mismatch = _shape_mismatch(self.algorithm.state_dict(), state["algorithm"], "algorithm")
            if mismatch:
                raise ValueError(mismatch)
            self._load_checkpoint(state)
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
            raise RunFolderError(f"{path} is damaged: it does not fit this run ({type(exc).__name__}: {exc}); "
                                 "replace the run with --overwrite") from exc
        self.saved_iterations = self.finished_iterations

    def _load_checkpoint(self, state: dict[str, Any]) -> None:
        if state.get("task_options") is not None:  # the conditions of the last iteration (fresh_conditions)
            self.task_options = dict(state["task_options"])
            if is_task_file_run(self.task_config):  # the copy where the folder is now
                self.task_options["file"] = self.task_config.task_options["file"]
            self.task = build_task(self.config.task, self.task_options)
            self.algorithm.task = self.task
        self.algorithm.load_state_dict(state["algorithm"])
        set_generator_state(self.rng, state["rng"])
        if state["torch_rng"] is not None:
            import torch

            torch.set_rng_state(torch.from_numpy(np.array(state["torch_rng"], dtype=np.uint8)))
        self.results = state["results"]
        timing = state["timing"]
        self.timing = {"sampling": timing["sampling"], "evaluation": timing["evaluation"], "wall": timing["wall"]}
        self.algorithm.clock.totals.update(timing["clock"])


def _shape_mismatch(expected: Any, saved: Any, where: str) -> str | None:
    """Where ``saved`` (a checkpoint's state tree) holds an array of another
    shape than the same entry of ``expected`` (a freshly built one), if anywhere."""
    if isinstance(expected, np.ndarray) and isinstance(saved, np.ndarray):
        if expected.shape != saved.shape:
            return f"{where} has shape {saved.shape}, expected {expected.shape}"
    elif isinstance(expected, dict) and isinstance(saved, dict):
        for key in expected.keys() & saved.keys():
            found = _shape_mismatch(expected[key], saved[key], f"{where}/{key}")
            if found:
                return found
    elif isinstance(expected, (list, tuple)) and isinstance(saved, (list, tuple)) and len(expected) == len(saved):
        for i, (e, v) in enumerate(zip(expected, saved)):
            found = _shape_mismatch(e, v, f"{where}/{i}")
            if found:
                return found
    return None


def same_config(a: RunConfig, b: RunConfig) -> bool:
    """Equal settings, compared as plain data (a tuple in ``task_options``
    equals the list a TOML file gives back)."""
    return _plain(to_dict(a)) == _plain(to_dict(b))


def _plain(data: Any) -> Any:
    return json.loads(json.dumps(data))


def _torch_rng_state() -> np.ndarray | None:
    """torch's global generator, if torch is loaded (policy code may draw from
    it, e.g. dropout)."""
    torch = sys.modules.get("torch")
    return None if torch is None else torch.get_rng_state().numpy().copy()


def environment() -> dict[str, str]:
    """What a run's numbers depend on beyond its config: Python, the platform,
    the numeric packages, the CPU and the BLAS kernels chosen for it.

    Other versions round differently, and so do other CPUs with the same
    versions: OpenBLAS picks its kernels for the processor it finds
    (``blas_kernels``), and the chaotic training loop turns the round-off into
    other runs (the same seed gives the same numbers on one machine; a task
    file with contacts ran differently on two machines, docs/results.md)."""
    import platform
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu_model()}
    for package in ("memgps", "numpy", "scipy", "numba", "mujoco", "gymnasium", "torch"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = "not installed"
    out["blas_kernels"] = blas_kernels()
    return out


def cpu_model() -> str:
    """The processor's name (Linux: ``/proc/cpuinfo``), else what
    :func:`platform.processor` says, else ``"unknown"``."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def blas_kernels() -> str:
    """The BLAS libraries loaded, with the kernels each chose for this CPU
    (e.g. ``"openblas 0.3.31 Haswell"``), as threadpoolctl reports them.
    OpenBLAS honours ``OPENBLAS_CORETYPE`` to pin the kernels."""
    from threadpoolctl import threadpool_info

    found = sorted({" ".join(str(lib.get(key, "")) for key in ("internal_api", "version", "architecture")).strip()
                    for lib in threadpool_info() if lib.get("user_api") == "blas"})
    return "; ".join(found) or "unknown"


def _new_results(config: RunConfig) -> dict[str, Any]:
    return {
        "task": config.task,
        "method": config.method,
        "seed": config.seed,
        "status": "running",
        "conditions": [],
        "thresholds": [],
        "iterations": [],
        "final": None,
        "wall_s": 0.0,
        "timing_s": {},
        "environment": environment(),
    }


def _final(distance: np.ndarray, success: np.ndarray) -> dict[str, Any]:
    return {"distance": distance.tolist(), "success": success.tolist(), "all_success": bool(success.all())}


def _progress_bar(config: RunConfig, enabled: bool, initial: int = 0):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    desc = f"{config.task}/{config.method} seed {config.seed}"
    return tqdm(total=config.iterations, initial=initial, desc=desc, unit="it")


def _progress_csv(results: dict) -> str:
    rows = results["iterations"]
    M = len(rows[0]["distance"]) if rows else 0
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["iteration", "samples", *[f"distance_{m}" for m in range(M)], *[f"success_{m}" for m in range(M)], "iteration_s"])
    for r in rows:
        writer.writerow([r["iteration"], r["samples"], *[f"{d:.6g}" for d in r["distance"]], *[int(s) for s in r["success"]], r["iteration_s"]])
    return buf.getvalue()


# --------------------------------------------------------------------------- #
# Reading runs back
# --------------------------------------------------------------------------- #
def load_policy(run_dir: str | Path) -> TrainedPolicy:
    """The trained policy of a run folder, ready for
    :func:`~memgps.experiments.evaluation.rollout_policy_in_env`."""
    from memgps.experiments.evaluation import run_folder_argument

    run_dir = run_folder_argument(run_dir)
    config = folder_config(load_run_config(run_dir), run_dir)
    if get_method(config.method).policy_kind(config) is None:
        raise RunFolderError(f"{str(run_dir)!r} is a {config.method} run: it trained linear-Gaussian teachers, no policy")
    policy_path = run_dir / POLICY_FILE
    if not policy_path.is_file() and (run_dir / LEGACY_POLICY_FILE).is_file():
        policy_path = run_dir / LEGACY_POLICY_FILE  # a run folder of an earlier version
    if not policy_path.is_file():
        raise RunFolderError(f"{policy_path} does not exist: the run has not finished an iteration")
    try:
        network = load_policy_file(policy_path)
    except ValueError as exc:
        raise RunFolderError(str(exc)) from exc
    task = build_run_task(config)
    layout = layout_for(task, config.memory_dim, config.memory.noise_var)
    dims = (network.obs_dim, network.action_dim, network.memory_dim)
    if dims != (layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim):
        raise RunFolderError(
            f"{policy_path} (inputs, outputs, memory {dims}) does not belong to the run of {run_dir / CONFIG_FILE} "
            f"(which needs {(layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim)})"
        )
    return TrainedPolicy(network, layout, config.task, task.name)
