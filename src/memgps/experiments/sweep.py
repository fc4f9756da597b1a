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
    return _summary_row(results, out_dir)


def _summary_row(results: dict, out_dir: str) -> dict:
    final = results.get("final") or {}
    rows = results.get("iterations", [])
    return {
        "method": results["method"],
        "seed": results["seed"],
        "run_dir": str(out_dir),
        "status": results.get("status"),
        "iterations": len(rows),
        "samples": rows[-1]["samples"] if rows else 0,
        "distance": final.get("distance", []),
        "success": final.get("success", []),
        "all_success": final.get("all_success", False),
        "thresholds": results.get("thresholds", []),
        "wall_s": results.get("wall_s"),
    }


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
) -> list[dict]:
    """Train every ``(method, seed)``; returns the summary rows."""
    from memgps.experiments.config import resolve, to_dict
    from memgps.experiments.plots import plot_comparison

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs, rows = [], []
    for method in methods:
        for seed in seeds:
            cfg = resolve({**dict(overrides or {}), "task": task, "method": method, "seed": seed}, config_file)
            run_dir = out / f"{method}-seed{seed}"
            done = run_dir / "results.json"
            if done.is_file():
                previous = json.loads(done.read_text())
                if previous.get("status") == "complete":
                    rows.append(_summary_row(previous, str(run_dir)))
                    continue
            jobs.append((to_dict(cfg), str(run_dir)))
    if backend == "local":
        rows += _run_local(jobs, workers)
    elif backend == "ray":
        rows += _run_ray(jobs)
    else:
        raise ConfigError(f"backend must be 'local' or 'ray'; got {backend!r}")
    rows.sort(key=lambda r: (r["method"], r["seed"]))
    (out / "summary.json").write_text(json.dumps(rows, indent=1))
    (out / "summary.md").write_text(format_summary(rows) + "\n")
    if rows:
        plot_comparison(rows, out / "comparison.png")
    return rows


def _run_local(jobs: list[tuple[dict, str]], workers: int) -> list[dict]:
    if not jobs:
        return []
    from tqdm.auto import tqdm

    rows = []
    # "spawn": fresh interpreters, so no thread pools or RNG state leak across runs.
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_run_one, cfg, run_dir): run_dir for cfg, run_dir in jobs}
        with tqdm(total=len(futures), desc="sweep", unit="run") as bar:
            for fut in as_completed(futures):
                row = fut.result()
                rows.append(row)
                bar.update(1)
                bar.set_postfix_str(f"{row['method']} seed {row['seed']}: {sum(row['success'])}/{len(row['success'])} ok")
    return rows


def _run_ray(jobs: list[tuple[dict, str]]) -> list[dict]:  # pragma: no cover - needs ray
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
    head = "| method | seed | " + " | ".join(f"d{m}" for m in range(M)) + " | success | samples | wall s |"
    sep = "|" + "---|" * (M + 5)
    lines = [head, sep]
    for r in rows:
        d = " | ".join(f"{x:.3f}{'' if s else ' (fail)'}" for x, s in zip(r["distance"], r["success"]))
        lines.append(
            f"| {r['method']} | {r['seed']} | {d} | {sum(r['success'])}/{len(r['success'])} | {r['samples']} | "
            f"{(r['wall_s'] or 0):.1f} |"
        )
    for method in sorted({r["method"] for r in rows}):
        sel = [r for r in rows if r["method"] == method]
        lines.append(f"\n{method}: all conditions succeed on {sum(r['all_success'] for r in sel)}/{len(sel)} seeds")
    return "\n".join(lines)
