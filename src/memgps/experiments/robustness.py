"""The robustness protocol of issue 7: success rates on seeds and condition
sets that were never used for tuning.

A *case* is a task, a method, task options and a list of seeds, one for
tuning (below 100) and one for evaluation (100 and up); with random
condition sets, run ``k`` trains on the set drawn from seed ``k``
(:func:`memgps.tasks.registry.random_task_options`) with run seed ``k``.
``benchmarks/robustness.py`` is the command line; the slow tests assert the
issue's thresholds through :func:`run_cases`.

A run is *stable* when every condition succeeds at each of its last 3
iterations; ``stable_rate`` and ``all_success_rate`` (the last iteration
only) are taken over a case's runs.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from memgps.experiments.config import resolve
from memgps.experiments.sweep import run_jobs
from memgps.settings import merge
from memgps.tasks.registry import random_task_options

CASES = {
    # name: (task, method, task_options, random condition sets?, evaluation seeds, tuning seeds)
    "nav2d_memory": ("nav2d", "memory", {}, False, range(100, 120), range(0, 20)),
    "nav2d_memory_random": ("nav2d", "memory", {}, True, range(100, 110), range(0, 10)),
    "nav2d_memory_nophase": ("nav2d", "memory", {"observe_phase": False}, False, range(100, 120), range(0, 20)),
    "nav2d_memory_phase": ("nav2d", "memory", {"observe_phase": True}, False, range(100, 120), range(0, 20)),
    "nav2d_feedforward": ("nav2d", "feedforward", {}, False, range(100, 120), range(0, 20)),
    "peg_memory": ("peg_sort", "memory", {}, False, range(100, 110), range(0, 10)),
    "peg_memory_random": ("peg_sort", "memory", {}, True, range(100, 105), range(0, 5)),
    "peg_feedforward": ("peg_sort", "feedforward", {}, False, range(100, 110), range(0, 10)),
    "cubby_memory": ("cubby", "memory", {"cue": True}, False, range(100, 105), range(0, 5)),
    "cubby_memory_random": ("cubby", "memory", {"cue": True}, True, range(100, 105), range(0, 5)),
    "cubby_feedforward": ("cubby", "feedforward", {"cue": True}, False, range(100, 105), range(0, 5)),
    # the paper's cubby: the slot found by touch (issue 26)
    "cubby_touch_memory": ("cubby", "memory", {"cue": False}, False, range(100, 110), range(0, 10)),
    "cubby_touch_feedforward": ("cubby", "feedforward", {"cue": False}, False, range(100, 110), range(0, 10)),
}
ALGORITHMS = {
    "badmm": {"memory": "memory", "feedforward": "feedforward"},
    "mdgps": {"memory": "mdgps", "feedforward": "mdgps_feedforward"},
}
"""The method each case runs, per algorithm: the cases name BADMM's methods;
``algorithm = "mdgps"`` runs mirror-descent GPS with the same policy."""

DEFAULT_CASES = [
    "nav2d_memory", "nav2d_memory_random", "nav2d_memory_nophase", "nav2d_feedforward",
    "peg_memory", "peg_memory_random", "peg_feedforward",
]


def run_layer(overrides: Mapping[str, Any], task: str, method: str, seed: int,
              task_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One benchmark run's settings: ``overrides`` (the benchmark's ``--set``)
    under the case's ``task``, ``method`` and ``seed``, and the case's
    ``task_options`` over the overrides' own (the case's win)."""
    layer = merge(overrides, {"task": task, "method": method, "seed": seed})
    options = {**dict(overrides.get("task_options", {})), **dict(task_options or {})}
    if options:
        layer["task_options"] = options
    return layer


def case_jobs(name: str, split: str, runs_dir: Path, overrides: dict, seeds=None, algorithm: str = "badmm") -> list:
    """``(run_dir, RunConfig)`` of every run of case ``name`` (``split``:
    ``"eval"`` or ``"tune"``; ``seeds`` overrides the case's; ``algorithm``:
    a key of :data:`ALGORITHMS`)."""
    if name not in CASES:
        raise ValueError(f"unknown robustness case {name!r}; cases: {', '.join(CASES)}")
    if split not in ("eval", "tune"):
        raise ValueError(f"split must be 'eval' or 'tune'; got {split!r}")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(map(repr, ALGORITHMS))}; got {algorithm!r}")
    task, method, options, random_sets, eval_seeds, tune_seeds = CASES[name]
    method = ALGORITHMS[algorithm][method]
    seeds = list(seeds if seeds is not None else (eval_seeds if split == "eval" else tune_seeds))
    jobs = []
    for seed in seeds:
        case_options = {**options, **(random_task_options(task, seed) if random_sets else {})}
        jobs.append((runs_dir / name / f"seed{seed}", resolve(run_layer(overrides, task, method, seed, case_options))))
    return jobs


def case_summary(rows: list[dict]) -> dict:
    """Rates over a case's runs, and per run the success count at every iteration."""
    n = len(rows)
    walls = [r["wall_s"] for r in rows if r.get("wall_s")]
    firsts = [first_all_success_samples(r) for r in rows]
    reached = [f for f in firsts if f is not None]
    return {
        "runs": n,
        "all_success_rate": sum(bool(r["all_success"]) for r in rows) / n,
        "stable_rate": sum(bool(r["stable"]) for r in rows) / n,
        "wall_s_median": statistics.median(walls) if walls else None,
        "wall_s_max": max(walls) if walls else None,
        "first_all_success_samples_median": statistics.median(reached) if reached else None,
        "first_all_success_runs": len(reached),
        "per_run": [
            {
                "seed": r["seed"],
                "success_per_iteration": r["success_per_iteration"],
                "final_distance": [round(d, 4) for d in r["distance"]],
                "all_success": r["all_success"],
                "stable": r["stable"],
                "wall_s": r["wall_s"],
                "first_all_success_samples": first,
            }
            for r, first in zip(rows, firsts)
        ],
    }


def first_all_success_samples(row: dict) -> int | None:
    """The training samples a run (its summary row) had used when every
    condition first succeeded (None: never); every iteration uses as many."""
    per_iteration = row["success_per_iteration"]
    M = len(row.get("success") or row.get("distance") or [])
    first = next((i for i, count in enumerate(per_iteration) if M and count == M), None)
    if first is None or not row.get("iterations") or not row.get("samples"):
        return None
    return (first + 1) * row["samples"] // row["iterations"]



def run_cases(
    names, split: str, runs_dir: str | Path, overrides: dict | None = None, seeds=None,
    workers: int = 2, backend: str = "local", progress: bool = True, algorithm: str = "badmm",
) -> dict[str, dict]:
    """Run the cases ``names`` with ``algorithm`` (resuming complete runs)
    and summarize each (:func:`case_summary`)."""
    overrides = dict(overrides or {})
    runs_dir = Path(runs_dir) / split
    jobs_by_case = {name: case_jobs(name, split, runs_dir, overrides, seeds, algorithm) for name in names}
    rows = run_jobs([job for jobs in jobs_by_case.values() for job in jobs], workers=workers, backend=backend,
                    progress=progress)
    by_dir = {r["run_dir"]: r for r in rows}
    return {name: case_summary([by_dir[str(d)] for d, _ in jobs]) for name, jobs in jobs_by_case.items()}


# The bars of issues 7 and 10 on the evaluation split: case -> minimum
# stable_rate (memory) or "fails" (the feedforward control must fail a
# condition on every run). Issue 10 also asks for every cubby memory run of
# the tuning seeds 0-4 to be stable (tests/test_cubby.py).
BAR = {
    "nav2d_memory": 0.95,
    "nav2d_memory_random": 0.9,
    "nav2d_memory_nophase": 0.9,
    "peg_memory": 0.9,
    "peg_memory_random": 0.9,
    "cubby_memory": 0.8,
    "nav2d_feedforward": "fails",
    "peg_feedforward": "fails",
    "cubby_feedforward": "fails",
}

RESULTS_BEGIN = "<!-- robustness:begin (generated by benchmarks/robustness.py --markdown) -->"
RESULTS_END = "<!-- robustness:end -->"


def _bar_cell(name: str, case: dict) -> tuple[str, str]:
    bar = BAR.get(name)
    if bar is None:
        return "-", "-"
    if bar == "fails":
        ok = case["all_success_rate"] == 0.0
        return "fails on every run", "met" if ok else "**not met**"
    return f"stable >= {bar:.2f}", "met" if case["stable_rate"] >= bar else "**not met**"


def render_markdown(report: dict) -> str:
    """A Markdown section (summary table, then per-run success counts and
    final distances) of a ``benchmarks/robustness.py`` JSON report."""
    lines = [
        f"Split `{report['split']}`; settings beyond the defaults: `{json.dumps(report.get('settings') or {})}`; "
        f"{report.get('workers')} runs in parallel ({report.get('backend')}); {report.get('machine', '')}.",
        "",
        "| case | runs | all conditions at the last iteration | stable (last 3) | bar | | wall s median (max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, case in report["cases"].items():
        bar, verdict = _bar_cell(name, case) if report["split"] == "eval" else ("-", "-")
        wall = f"{case['wall_s_median']:.0f} ({case['wall_s_max']:.0f})" if case.get("wall_s_median") else "-"
        lines.append(
            f"| `{name}` | {case['runs']} | {case['all_success_rate']:.2f} | {case['stable_rate']:.2f} "
            f"| {bar} | {verdict} | {wall} |"
        )
    for name, case in report["cases"].items():
        lines += [
            "",
            f"#### `{name}`",
            "",
            "| seed | conditions succeeding, per iteration | final distance per condition | |",
            "|---|---|---|---|",
        ]
        for run in case["per_run"]:
            mark = "stable" if run["stable"] else ("final only" if run["all_success"] else "fails")
            counts = " ".join(map(str, run["success_per_iteration"]))
            dist = " ".join(f"{d:.3f}" for d in run["final_distance"])
            lines.append(f"| {run['seed']} | `{counts}` | {dist} | {mark} |")
    return "\n".join(lines) + "\n"


COMPARISON_BEGIN = "<!-- algorithms:begin (generated by benchmarks/robustness.py --compare) -->"
COMPARISON_END = "<!-- algorithms:end -->"


def render_comparison(reports: dict[str, dict]) -> str:
    """A Markdown table of several robustness reports of the same cases
    (``{label: report}``, e.g. BADMM's and MDGPS's): per case and report,
    the all-success and stable rates, the median samples to the first
    all-condition success and the median wall time per run."""
    labels = list(reports)
    cases = [name for name in next(iter(reports.values()))["cases"]]
    lines = [
        "| case | algorithm | runs | all conditions at the last iteration | stable (last 3) "
        "| median samples to the first all-condition success (runs reaching it) | median wall s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in cases:
        for label in labels:
            case = reports[label]["cases"].get(name)
            if case is None:
                continue
            first = case.get("first_all_success_samples_median")
            first_cell = f"{first:.0f} ({case.get('first_all_success_runs')})" if first is not None else "never"
            wall = f"{case['wall_s_median']:.1f}" if case.get("wall_s_median") else "-"
            lines.append(f"| `{name}` | {label} | {case['runs']} | {case['all_success_rate']:.2f} "
                         f"| {case['stable_rate']:.2f} | {first_cell} | {wall} |")
    return "\n".join(lines) + "\n"


def benchmark_report(cases: dict, wall_s: float, **fields) -> dict:
    """A benchmark's JSON report: ``fields`` (split, seeds, settings, workers,
    ...), then the machine and the package versions the numbers depend on,
    the wall time and the ``cases`` (name -> :func:`case_summary`)."""
    import platform

    from memgps.experiments.runner import environment

    return {**fields, "machine": platform.platform(), "environment": environment(), "wall_s": round(wall_s, 1),
            "cases": cases}


def write_results_section(path: str | Path, markdown: str, begin: str = RESULTS_BEGIN, end: str = RESULTS_END,
                          what: str = "robustness") -> None:
    """Replace the generated block of ``path`` (between the markers ``begin``
    and ``end``, the robustness block's by default) with ``markdown``; the
    rest of the file is kept."""
    path = Path(path)
    text = path.read_text()
    start, stop = text.find(begin), text.find(end)
    if start < 0 or stop < start:
        raise ValueError(f"{path} has no generated {what} block ({begin!r} ... {end!r})")
    path.write_text(text[: start + len(begin)] + "\n" + markdown + text[stop:])
