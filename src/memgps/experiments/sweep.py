"""Many runs at once: every (method, seed) of a task, compared.

Runs go to ``OUT/METHOD-seedN`` (each a normal run folder); a run whose
``results.json`` says ``"complete"`` is not run again, so an interrupted sweep
resumes where it stopped. The sweep writes ``summary.json``, ``summary.md`` and
``comparison.png`` to ``OUT``.

Backends: ``"local"``, a process pool on this machine (default); ``"ray"``,
Ray tasks on an existing cluster (``ray.init(address="auto")``) or a local
Ray instance, for when one machine is not enough (``pip install memgps[ray]``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from memgps.errors import ConfigError


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,7"`` -> [0, 2, 7]."""
    seeds: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            a, b = int(lo), int(hi)
            if b < a:
                raise ValueError(f"empty range {part!r}")
            seeds.extend(range(a, b + 1))
        else:
            seeds.append(int(part))
    if not seeds:
        raise ValueError(f"no seeds in {text!r}")
    return seeds


def _run_one(config_dict: dict, out_dir: str) -> dict:
    """Worker: one training run (in a fresh process)."""
    from memgps.experiments.config import RunConfig, from_dict
    from memgps.experiments.runner import train

    config = from_dict(RunConfig, config_dict)
    results = train(config, out_dir, progress=False, plots=True)
    return summary_row(results, out_dir)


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
    }


def _reusable(run_dir: Path, config_dict: dict) -> dict | None:
    """The results of a complete run in ``run_dir`` made with exactly
    ``config_dict``, else None (a changed setting means the run is redone)."""
    import tomllib

    from memgps.experiments.runner import CONFIG_FILE, RESULTS_FILE

    done, saved = run_dir / RESULTS_FILE, run_dir / CONFIG_FILE
    if not (done.is_file() and saved.is_file()):
        return None
    try:
        previous = json.loads(done.read_text())
        same = tomllib.loads(saved.read_text()) == json.loads(json.dumps(config_dict))
    except (ValueError, OSError):
        return None
    return previous if same and previous.get("status") == "complete" else None


def run_jobs(
    jobs: Sequence[tuple[str | Path, Any]], *, workers: int = 2, backend: str = "local", progress: bool = True
) -> list[dict]:
    """Train every ``(run_dir, RunConfig)``; complete runs with the same
    resolved config are reused. Returns the summary rows, in job order."""
    from memgps.experiments.config import to_dict

    rows: dict[str, dict] = {}
    todo = []
    for run_dir, config in jobs:
        cfg = to_dict(config)
        previous = _reusable(Path(run_dir), cfg)
        if previous is not None:
            rows[str(run_dir)] = summary_row(previous, str(run_dir))
        else:
            todo.append((cfg, str(run_dir)))
    if backend == "local":
        done = _run_local(todo, workers, progress)
    elif backend == "ray":
        done = _run_ray(todo)
    else:
        raise ConfigError(f"backend must be 'local' or 'ray'; got {backend!r}")
    rows.update({r["run_dir"]: r for r in done})
    return [rows[str(run_dir)] for run_dir, _ in jobs]


def run_sweep(
    *,
    task: str,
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
    ``condition_seed .. condition_seed + K - 1``. Returns the summary rows."""
    from memgps.experiments.config import resolve
    from memgps.experiments.plots import plot_comparison
    from memgps.tasks.registry import random_task_options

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
    if rows:
        plot_comparison(rows, out / "comparison.png")
    return rows


def _run_local(jobs: list[tuple[dict, str]], workers: int, progress: bool = True) -> list[dict]:
    if not jobs:
        return []
    from tqdm.auto import tqdm

    rows = []
    # "spawn": fresh interpreters, so no thread pools or RNG state leak across runs.
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_run_one, cfg, run_dir): run_dir for cfg, run_dir in jobs}
        with tqdm(total=len(futures), desc="sweep", unit="run", disable=not progress) as bar:
            for fut in as_completed(futures):
                row = fut.result()
                rows.append(row)
                bar.update(1)
                bar.set_postfix_str(f"{row['method']} seed {row['seed']}: {sum(row['success'])}/{len(row['success'])} ok")
    return rows


def _run_ray(jobs: list[tuple[dict, str]]) -> list[dict]:  # pragma: no cover - needs ray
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
    return ray.get([remote.remote(cfg, run_dir) for cfg, run_dir in jobs])


def format_summary(rows: Sequence[dict]) -> str:
    """A markdown table: per run, the final distance per condition and success."""
    if not rows:
        return "(no runs)"
    M = max(len(r["distance"]) for r in rows)
    head = "| run | " + " | ".join(f"d{m}" for m in range(M)) + " | success | stable | samples | wall s |"
    sep = "|" + "---|" * (M + 5)
    lines = [head, sep]
    for r in rows:
        d = " | ".join(f"{x:.3f}{'' if s else ' (fail)'}" for x, s in zip(r["distance"], r["success"]))
        lines.append(
            f"| {Path(r['run_dir']).name} | {d} | {sum(r['success'])}/{len(r['success'])} | "
            f"{'yes' if r.get('stable') else 'no'} | {r['samples']} | {(r['wall_s'] or 0):.1f} |"
        )
    for method in sorted({r["method"] for r in rows}):
        sel = [r for r in rows if r["method"] == method]
        lines.append(
            f"\n{method}: all conditions succeed at the last iteration on {sum(r['all_success'] for r in sel)}/"
            f"{len(sel)} runs, at each of the last {STABLE_LAST} on {sum(bool(r.get('stable')) for r in sel)}/{len(sel)}"
        )
    return "\n".join(lines)
