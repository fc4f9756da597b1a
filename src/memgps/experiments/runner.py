"""Training runs: the main loop, and what a run leaves in its folder.

The loop reads like the paper's algorithm::

    for iteration in range(config.iterations):
        samples = sample_teachers(...)        # run each teacher p_i(u|x)
        algorithm.iteration(samples)          # fit dynamics, optimize teachers, train policy
        evaluate(policy)                      # noise-free rollout from each condition
        log(...)                              # results.json, progress.csv, policy.pt

A run folder holds

* ``config.toml`` -- the resolved configuration;
* ``results.json`` -- per-iteration results (rewritten atomically after every
  iteration, so an interrupted run leaves a valid file of what it finished);
* ``progress.csv`` -- the same per-iteration distances as a table;
* ``policy.pt`` -- the latest policy (memory and feedforward runs);
* ``final_rollouts.npz`` -- the evaluation rollouts of the latest iteration;
* ``distance_vs_samples.png``, ``trajectories.png`` -- the paper's plots,
  drawn from the files above only (:mod:`memgps.experiments.plots`).
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from memgps.algorithms.local_models import layout_for
from memgps.algorithms.trajopt import TrajOptAlgorithm, summarize_reports
from memgps.core.lingauss import LinearGaussianController
from memgps.core.memory import MemoryLayout, pad_controller
from memgps.experiments.config import RunConfig, load_config, save_config
from memgps.experiments.diagnostics import iteration_diagnostics
from memgps.experiments.evaluation import TrainedPolicy
from memgps.sampling import run_augmented, run_policy, sample_teachers
from memgps.tasks.base import Task
from memgps.tasks.registry import build_task

CONFIG_FILE = "config.toml"
RESULTS_FILE = "results.json"
PROGRESS_FILE = "progress.csv"
POLICY_FILE = "policy.pt"
ROLLOUTS_FILE = "final_rollouts.npz"


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def initial_teachers(task: Task, layout: MemoryLayout, memory_action_var: float) -> LinearGaussianController:
    """Each condition's initial physical teacher, padded to the augmented system."""
    return LinearGaussianController.stack(
        [pad_controller(task.initial_controller(m), layout, memory_action_var) for m in range(task.num_conditions)]
    )


def build_algorithm(config: RunConfig, task: Task, layout: MemoryLayout):
    """The algorithm (and the network, ``None`` for trajopt) of a run."""
    teachers = initial_teachers(task, layout, config.memory.initial_action_var)
    if config.method == "trajopt":
        algorithm = TrajOptAlgorithm(
            task,
            teachers,
            memory_action_cost=config.memory.action_cost,
            trajopt=config.trajopt,
            dynamics=config.dynamics,
            seed=config.seed,
        )
        return algorithm, None
    import torch

    from memgps.algorithms.badmm import BADMMAlgorithm
    from memgps.policies.gaussian import GaussianMLPPolicy

    torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    network = GaussianMLPPolicy(
        layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim, config.policy, seed=config.seed
    )
    algorithm = BADMMAlgorithm(
        task,
        network,
        teachers,
        memory_action_cost=config.memory.action_cost,
        config=config.badmm,
        trajopt=config.trajopt,
        dynamics=config.dynamics,
        iterations=config.iterations,
        seed=config.seed,
    )
    return algorithm, network


def evaluate(config: RunConfig, task: Task, layout: MemoryLayout, algorithm, network) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free rollout from each condition: of the network, or (trajopt) of
    the teachers' means. Returns the augmented states ``(M, T, dX+dH)`` and
    observations ``(M, T, dO+dH)``."""
    if network is not None:
        X, _, O, _ = run_policy(task, network.mean, layout)
        return X, O
    c = algorithm.controllers
    X, _, O, _ = run_augmented(task, np.arange(task.num_conditions), lambda t, x, o: c.act(t, x), layout)
    return X, O


def train(config: RunConfig, out_dir: str | Path, *, progress: bool = True, plots: bool = True) -> dict[str, Any]:
    """Run ``config`` and write its folder ``out_dir`` (see the module docstring).

    Returns the results (the content of ``results.json``). On Ctrl-C the
    results of the finished iterations are written, with ``"status":
    "interrupted"``, and ``KeyboardInterrupt`` is raised again.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=config.blas_threads, user_api="blas"):
        return _train(config, out_dir, progress, plots)


def _train(config: RunConfig, out_dir: str | Path, progress: bool, plots: bool) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    task = build_task(config.task, config.task_options)
    layout = layout_for(task, config.memory_dim, config.memory.noise_var)
    save_config(config, out / CONFIG_FILE)
    algorithm, network = build_algorithm(config, task, layout)
    rng = np.random.default_rng(np.random.SeedSequence(config.seed).spawn(1)[0])
    M, N = task.num_conditions, config.sampling.samples_per_condition
    conditions = np.arange(M)
    thresholds = task.thresholds(conditions)
    results: dict[str, Any] = {
        "task": config.task,
        "method": config.method,
        "seed": config.seed,
        "status": "running",
        "conditions": task.condition_names(),
        "thresholds": thresholds.tolist(),
        "iterations": [],
        "final": None,
        "wall_s": 0.0,
        "timing_s": {},
    }
    sampling_s = evaluation_s = 0.0
    bar = _progress_bar(config, progress)
    try:
        for iteration in range(config.iterations):
            t0 = time.perf_counter()
            samples = sample_teachers(
                task,
                algorithm.controllers,
                layout,
                N,
                rng,
                smooth_noise_sigma=config.sampling.smooth_noise_sigma,
                renormalize_noise=config.sampling.renormalize_noise,
            )
            t1 = time.perf_counter()
            info = algorithm.iteration(samples)
            t2 = time.perf_counter()
            states, observations = evaluate(config, task, layout, algorithm, network)
            physical = states[..., : task.state_dim]
            distance = task.distance(physical, conditions)
            success = distance < thresholds
            diagnostics = (
                {}
                if network is None
                else iteration_diagnostics(
                    task, layout, algorithm.controllers, samples, network.mean, states, observations
                )
            )
            t3 = time.perf_counter()
            sampling_s += t1 - t0
            evaluation_s += t3 - t2
            results["iterations"].append(
                {
                    "iteration": iteration,
                    "samples": (iteration + 1) * M * N,
                    "distance": distance.tolist(),
                    "success": success.tolist(),
                    "sample_cost": np.asarray(info["sample_cost"]).tolist(),
                    "step_mult": np.asarray(info["step_mult"]).tolist(),
                    "trajopt": summarize_reports(info["trajopt"]),
                    **_badmm_fields(info),
                    **({"diagnostics": diagnostics} if diagnostics else {}),
                    "iteration_s": round(t3 - t0, 4),
                }
            )
            results["final"] = _final(distance, success)
            results["wall_s"] = round(time.perf_counter() - start, 3)
            results["timing_s"] = {"sampling": round(sampling_s, 4), **algorithm.clock.snapshot(), "evaluation": round(evaluation_s, 4)}
            _write_iteration_files(out, results, network, task, states, layout)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(
                    "d=[" + " ".join(f"{d:.3f}" for d in distance) + f"] ok={int(success.sum())}/{M}"
                )
    except KeyboardInterrupt:
        results["status"] = "interrupted"
        _finish(out, results, start, plots, bar)
        raise
    results["status"] = "complete"
    _finish(out, results, start, plots, bar)
    return results


def _badmm_fields(info: dict) -> dict[str, Any]:
    out = {}
    for key in ("policy_kl", "nu_mean", "nu_max", "lambda_norm", "eta", "policy_loss", "policy_loss_start", "ent_reg"):
        value = info.get(key)
        if value is not None:
            out[key] = np.asarray(value).tolist()
    return out


def _final(distance: np.ndarray, success: np.ndarray) -> dict[str, Any]:
    return {"distance": distance.tolist(), "success": success.tolist(), "all_success": bool(success.all())}


def _progress_bar(config: RunConfig, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=config.iterations, desc=f"{config.task}/{config.method} seed {config.seed}", unit="it")


def _write_iteration_files(out: Path, results: dict, network, task: Task, states: np.ndarray, layout) -> None:
    write_atomic(out / RESULTS_FILE, json.dumps(results, indent=1))
    write_atomic(out / PROGRESS_FILE, _progress_csv(results))
    if network is not None:
        network.save(out / POLICY_FILE)
    physical = states[..., : task.state_dim]
    buf = io.BytesIO()
    np.savez(
        buf,
        states=states,
        trace_points=task.trace_points(physical),
        memory=states[..., task.state_dim :],
        iteration=len(results["iterations"]) - 1,
    )
    write_atomic(out / ROLLOUTS_FILE, buf.getvalue())


def _progress_csv(results: dict) -> str:
    rows = results["iterations"]
    M = len(rows[0]["distance"]) if rows else 0
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["iteration", "samples", *[f"distance_{m}" for m in range(M)], *[f"success_{m}" for m in range(M)], "iteration_s"])
    for r in rows:
        writer.writerow([r["iteration"], r["samples"], *[f"{d:.6g}" for d in r["distance"]], *[int(s) for s in r["success"]], r["iteration_s"]])
    return buf.getvalue()


def _finish(out: Path, results: dict, start: float, plots: bool, bar) -> None:
    if bar is not None:
        bar.close()
    results["wall_s"] = round(time.perf_counter() - start, 3)
    write_atomic(out / RESULTS_FILE, json.dumps(results, indent=1))
    if plots and results["iterations"]:
        from memgps.experiments.plots import plot_run

        plot_run(out)


# --------------------------------------------------------------------------- #
# Reading runs back
# --------------------------------------------------------------------------- #
def load_results(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / RESULTS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: is {str(run_dir)!r} a memgps run folder?")
    return json.loads(path.read_text())


def load_policy(run_dir: str | Path) -> TrainedPolicy:
    """The trained policy of a run folder, ready for
    :func:`~memgps.experiments.evaluation.rollout_policy_in_env`."""
    run_dir = Path(run_dir)
    config_path = run_dir / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path} does not exist: is {str(run_dir)!r} a memgps run folder?")
    config = load_config(config_path)
    if config.method == "trajopt":
        raise ValueError(f"{str(run_dir)!r} is a trajopt run: it trained linear-Gaussian teachers, no policy")
    policy_path = run_dir / POLICY_FILE
    if not policy_path.is_file():
        raise FileNotFoundError(f"{policy_path} does not exist: the run has not finished an iteration")
    from memgps.policies.gaussian import GaussianMLPPolicy

    task = build_task(config.task, config.task_options)
    return TrainedPolicy(GaussianMLPPolicy.load(policy_path), layout_for(task, config.memory_dim), config.task)


