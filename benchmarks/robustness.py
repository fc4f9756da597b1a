"""The robustness protocol: success rates on seeds and condition sets that were
never used for tuning (issue 7).

Cases (``--split eval``, the default; ``--split tune`` uses seeds below 100,
which is where settings may be tuned):

| case | task, method | runs (eval) | runs (tune) |
|---|---|---|---|
| ``nav2d_memory`` | nav2d memory, the default 4 starts | seeds 100-119 | seeds 0-19 |
| ``nav2d_memory_random`` | nav2d memory, random condition sets | sets 100-109 | sets 0-9 |
| ``nav2d_memory_nophase`` | nav2d memory, ``observe_phase = false`` | seeds 100-119 | seeds 0-19 |
| ``nav2d_memory_phase`` | nav2d memory, ``observe_phase = true`` | seeds 100-119 | seeds 0-19 |
| ``nav2d_feedforward`` | nav2d feedforward (the control) | seeds 100-119 | seeds 0-19 |
| ``peg_memory`` | peg_sort memory, the default holes | seeds 100-109 | seeds 0-9 |
| ``peg_memory_random`` | peg_sort memory, random hole sets | sets 100-104 | sets 0-4 |
| ``peg_feedforward`` | peg_sort feedforward (the control) | seeds 100-109 | seeds 0-9 |

A random condition set ``k`` is drawn from seed ``k``
(:func:`memgps.tasks.registry.random_task_options`) and trained with run seed
``k``. Every case uses the task's default settings, plus any ``--set``.

For each case the JSON holds, per run, the number of conditions succeeding
at every iteration, and over the runs ``all_success_rate`` (every condition
succeeds at the last iteration) and ``stable_rate`` (at each of the last 3
iterations), with wall times. Run folders go to ``--runs`` and are reused
when complete with the same resolved config, so an interrupted benchmark
resumes.

Usage::

    python benchmarks/robustness.py --json OUT.json [--cases nav2d_memory peg_memory]
        [--split eval|tune] [--workers 2] [--backend local|ray] [--runs DIR]
        [--set policy.train_iterations=1000 ...]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import tomllib
from pathlib import Path

from memgps.experiments.config import resolve
from memgps.experiments.sweep import run_jobs
from memgps.tasks.registry import merge, random_task_options

# name: (task, method, task_options, random condition sets?, eval seeds, tune seeds)
CASES = {
    "nav2d_memory": ("nav2d", "memory", {}, False, range(100, 120), range(0, 20)),
    "nav2d_memory_random": ("nav2d", "memory", {}, True, range(100, 110), range(0, 10)),
    "nav2d_memory_nophase": ("nav2d", "memory", {"observe_phase": False}, False, range(100, 120), range(0, 20)),
    "nav2d_memory_phase": ("nav2d", "memory", {"observe_phase": True}, False, range(100, 120), range(0, 20)),
    "nav2d_feedforward": ("nav2d", "feedforward", {}, False, range(100, 120), range(0, 20)),
    "peg_memory": ("peg_sort", "memory", {}, False, range(100, 110), range(0, 10)),
    "peg_memory_random": ("peg_sort", "memory", {}, True, range(100, 105), range(0, 5)),
    "peg_feedforward": ("peg_sort", "feedforward", {}, False, range(100, 110), range(0, 10)),
}
DEFAULT_CASES = [
    "nav2d_memory", "nav2d_memory_random", "nav2d_memory_nophase", "nav2d_feedforward",
    "peg_memory", "peg_memory_random", "peg_feedforward",
]


def parse_set(items: list[str]) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (values are TOML)."""
    out: dict = {}
    for item in items:
        key, _, text = item.partition("=")
        if not key or not _:
            raise SystemExit(f"--set expects KEY=VALUE; got {item!r}")
        value = tomllib.loads(f"v = {text}")["v"]
        layer: dict = value
        for part in reversed(key.split(".")):
            layer = {part: layer}
        out = merge(out, layer)
    return out


def case_jobs(name: str, split: str, runs_dir: Path, overrides: dict, seeds=None) -> list:
    task, method, options, random_sets, eval_seeds, tune_seeds = CASES[name]
    seeds = list(seeds if seeds is not None else (eval_seeds if split == "eval" else tune_seeds))
    jobs = []
    for seed in seeds:
        layer = merge(overrides, {"task": task, "method": method, "seed": seed})
        task_options = {**dict(overrides.get("task_options", {})), **options}
        if random_sets:
            task_options.update(random_task_options(task, seed))
        if task_options:
            layer["task_options"] = task_options
        jobs.append((runs_dir / name / f"seed{seed}", resolve(layer)))
    return jobs


def case_summary(rows: list[dict]) -> dict:
    n = len(rows)
    walls = [r["wall_s"] for r in rows if r.get("wall_s")]
    return {
        "runs": n,
        "all_success_rate": sum(bool(r["all_success"]) for r in rows) / n,
        "stable_rate": sum(bool(r["stable"]) for r in rows) / n,
        "wall_s_median": statistics.median(walls) if walls else None,
        "wall_s_max": max(walls) if walls else None,
        "per_run": [
            {
                "seed": r["seed"],
                "success_per_iteration": r["success_per_iteration"],
                "final_distance": [round(d, 4) for d in r["distance"]],
                "all_success": r["all_success"],
                "stable": r["stable"],
                "wall_s": r["wall_s"],
            }
            for r in rows
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="output file")
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=DEFAULT_CASES)
    parser.add_argument("--split", choices=["eval", "tune"], default="eval")
    parser.add_argument("--seeds", help="override the case's seeds, e.g. 100-104 (memgps sweep syntax)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--runs", default="runs/robustness", help="folder of the run folders")
    parser.add_argument("--set", nargs="*", default=[], help="extra settings KEY=VALUE (TOML values)")
    args = parser.parse_args()

    from memgps.experiments.sweep import parse_seeds

    overrides = parse_set(args.set)
    seeds = parse_seeds(args.seeds) if args.seeds else None
    runs_dir = Path(args.runs) / args.split
    jobs_by_case = {name: case_jobs(name, args.split, runs_dir, overrides, seeds) for name in args.cases}
    all_jobs = [job for jobs in jobs_by_case.values() for job in jobs]
    start = time.perf_counter()
    rows = run_jobs(all_jobs, workers=args.workers, backend=args.backend)
    by_dir = {r["run_dir"]: r for r in rows}
    report = {
        "split": args.split,
        "settings": overrides,
        "workers": args.workers,
        "backend": args.backend,
        "machine": platform.platform(),
        "wall_s": round(time.perf_counter() - start, 1),
        "cases": {
            name: case_summary([by_dir[str(d)] for d, _ in jobs]) for name, jobs in jobs_by_case.items()
        },
    }
    Path(args.json).write_text(json.dumps(report, indent=1))
    for name, case in report["cases"].items():
        print(
            f"{name:24s} runs {case['runs']:3d}  all_success {case['all_success_rate']:.2f}  "
            f"stable {case['stable_rate']:.2f}  wall median {case['wall_s_median'] or 0:.1f} s"
        )
        for run in case["per_run"]:
            mark = "stable" if run["stable"] else ("final" if run["all_success"] else "FAIL")
            print(f"    seed {run['seed']:4d} {mark:6s} " + " ".join(map(str, run["success_per_iteration"])))


if __name__ == "__main__":
    main()
