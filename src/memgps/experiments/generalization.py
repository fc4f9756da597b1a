"""How well a trained policy does on conditions it was never trained on.

``memgps evaluate RUN`` (and :func:`evaluate_run`) draws ``N`` conditions
from the run's task distribution (:class:`~memgps.tasks.base.ConditionDistribution`;
a stream of draws separate from the training sets', so an evaluation never
meets a training draw by construction), rolls the run's delivered policy out
noise-free from each of them in one batch, and reports the success rate with
its 95% (Wilson score) interval, the distances, and where in the condition
space the policy succeeds (:func:`plot_generalization`: the unseen
conditions coloured by success, the training conditions marked).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from memgps.errors import ConfigError

DEFAULT_CONDITIONS = 200
RUN_END_CONDITIONS = 100
"""The unseen conditions a run evaluates at its end (results.json -> ``generalization``)."""


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95% by default)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate_policy(config, policy, layout, conditions: int = DEFAULT_CONDITIONS, seed: int = 0,
                    trained=None) -> dict[str, Any]:
    """The generalization report of ``policy`` (any memgps policy) trained by
    the run ``config`` (a :class:`~memgps.experiments.config.RunConfig`; its
    memory ``layout``) on ``conditions`` conditions drawn with ``seed`` from
    the task's distribution, the task's other options as the run's.
    ``trained``: the run's task, if at hand."""
    from memgps.sampling import run_policy
    from memgps.tasks.registry import build_task, draw_conditions, task_distribution

    task_name, task_options = config.task, config.task_options
    distribution = task_distribution(task_name, task_options)
    if distribution is None:
        raise ConfigError(f"task {task_name!r} declares no distribution of its conditions; nothing to evaluate on")
    trained = trained if trained is not None else conditions_met(config)
    unseen = build_task(task_name, draw_conditions(task_name, conditions, seed, task_options, purpose="evaluate"))
    X, _, _, _ = run_policy(unseen, policy, layout)
    states = X[..., : unseen.state_dim]
    index = np.arange(unseen.num_conditions)
    distance = unseen.distance(states, index)
    success = distance < unseen.thresholds(index)
    low, high = wilson_interval(int(success.sum()), len(success))
    return {
        "task": task_name,
        "conditions": int(len(success)),
        "seed": int(seed),
        "success_rate": float(success.mean()),
        "interval_95": [low, high],
        "distance": distance.tolist(),
        "success": success.tolist(),
        "distance_median": float(np.median(distance)),
        "coordinates": distribution.coordinates(unseen).tolist(),
        "training_coordinates": distribution.coordinates(trained).tolist(),
        "labels": list(distribution.labels),
    }


def conditions_met(config):
    """The task of every condition the run ``config`` trained on: its drawn
    conditions and, with ``fresh_conditions``, every fresh draw (replayed as
    the run drew them)."""
    from memgps.experiments.config import run_task_options
    from memgps.experiments.runner import refreshed_options, refreshes_before
    from memgps.tasks.registry import build_task, task_distribution

    options = run_task_options(config)
    fresh = [i for i in range(config.iterations) if refreshes_before(config, i)]
    if not fresh:
        return build_task(config.task, options)
    key = task_distribution(config.task, options).key
    met = list(options[key])
    for i in fresh:
        options, slots = refreshed_options(config, options, i)
        met += [options[key][slot] for slot in slots]
    return build_task(config.task, {**options, key: met})


def evaluate_run(run_dir: str | Path, conditions: int = DEFAULT_CONDITIONS, seed: int = 0) -> dict[str, Any]:
    """The generalization report of a run folder's delivered policy (see the module docstring)."""
    from memgps.experiments.evaluation import run_folder_argument
    from memgps.experiments.runner import load_policy
    from memgps.experiments.run_folder import load_folder_config

    run_dir = run_folder_argument(run_dir)
    config = load_folder_config(run_dir)
    trained = load_policy(run_dir)
    report = evaluate_policy(config, trained.network, trained.layout, conditions, seed)
    return {"run": str(run_dir), "method": config.method, "run_seed": config.seed, **report}


def format_report(report: dict[str, Any]) -> str:
    low, high = report["interval_95"]
    return (f"success on {report['conditions']} unseen conditions (evaluation seed {report['seed']}): "
            f"{100 * report['success_rate']:.1f}% (95% interval {100 * low:.1f}-{100 * high:.1f}%), "
            f"median distance {report['distance_median']:.4f}")


def plot_generalization(report: dict[str, Any], path: str | Path) -> Path:
    """Success over the condition space: the unseen conditions (green: success,
    red: failure) and the training conditions (black crosses)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xy = np.asarray(report["coordinates"], dtype=float)
    ok = np.asarray(report["success"], dtype=bool)
    train = np.asarray(report["training_coordinates"], dtype=float)
    fig, ax = plt.subplots(figsize=(5.2, 4.8))
    ax.scatter(xy[ok, 0], xy[ok, 1], s=14, c="tab:green", label=f"unseen, success ({ok.sum()})")
    ax.scatter(xy[~ok, 0], xy[~ok, 1], s=14, c="tab:red", label=f"unseen, failure ({(~ok).sum()})")
    ax.scatter(train[:, 0], train[:, 1], s=60, c="black", marker="x", label=f"training ({len(train)})")
    low, high = report["interval_95"]
    ax.set_title(f"{report['task']}: {100 * report['success_rate']:.0f}% of {report['conditions']} unseen "
                 f"conditions ({100 * low:.0f}-{100 * high:.0f}%)", fontsize=10)
    ax.set_xlabel(report["labels"][0])
    ax.set_ylabel(report["labels"][1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
