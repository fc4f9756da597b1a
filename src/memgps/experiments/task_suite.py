"""The task-file suite of issue 25: do the task-file defaults transfer to
tasks nobody tuned them for?

Every file of :data:`SUITE` is a memory task (a cue at the first step only,
3-4 conditions) on its own model, without a ``[training]`` table, so it
trains with :data:`memgps.tasks.registry.FILE_TASK_DEFAULTS`. A *case* is a
file and a role, trained by one algorithm (:data:`ALGORITHM`, mirror-descent
GPS by default): ``memory`` must be stable on all conditions (every
condition succeeds at each of the last 3 iterations, as in
:mod:`memgps.experiments.robustness`), and ``feedforward``, the control,
must fail a condition on every seed (else the task does not need memory).
The evaluation split is seeds 100-104; settings were chosen on seeds 0-4 of
the tuning files only (:data:`CHECKING` files were never used to choose
anything). ``benchmarks/task_suite.py`` is the command line.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from memgps.errors import ConfigError
from memgps.experiments.config import resolve
from memgps.experiments.robustness import ALGORITHMS, case_summary, run_layer
from memgps.experiments.sweep import run_jobs

EXAMPLES = Path(__file__).resolve().parents[3] / "examples"
SUITE = {
    "pusher_reach": EXAMPLES / "task_suite" / "pusher_reach.toml",
    "puck_goals": EXAMPLES / "task_suite" / "puck_goals.toml",
    "arm3_slots": EXAMPLES / "task_suite" / "arm3_slots.toml",
    "arm2_gravity": EXAMPLES / "task_suite" / "arm2_gravity.toml",
    "reacher_cue": EXAMPLES / "reacher_cue.toml",
}
"""The files the defaults were tuned on (seeds 0-4) and are judged on (100-104)."""
CHECKING = {
    "arm4_reach": EXAMPLES / "task_suite" / "checking" / "arm4_reach.toml",
}
"""Files kept for checking only: never trained while settings were chosen."""
SPLITS = {"eval": range(100, 105), "tune": range(0, 5)}
METHODS = ("memory", "feedforward")
"""The two roles of a case: the memory policy, and the feedforward control."""
ALGORITHM = "mdgps"
"""The algorithm the suite trains by default (a key of
:data:`memgps.experiments.robustness.ALGORITHMS`): mirror-descent GPS, the
task files' recommended method (``--method mdgps``; its task-file defaults
are :data:`memgps.tasks.registry.FILE_TASK_DEFAULTS`' ``mdgps`` table).
``"badmm"`` trains the paper's BADMM (``--method memory`` and
``feedforward``)."""
MEMORY_BAR = 0.8
"""Issue 25: memory stable on all conditions on at least 4 of 5 seeds."""


def suite_files(names=None) -> dict[str, Path]:
    """``{name: task file}`` of ``names`` (default: :data:`SUITE` and :data:`CHECKING`)."""
    files = {**SUITE, **CHECKING}
    names = list(files) if names is None else list(names)
    unknown = [n for n in names if n not in files]
    if unknown:
        raise ValueError(f"unknown suite task {unknown[0]!r}; tasks: {', '.join(files)}")
    return {n: files[n] for n in names}


SUITE_KEYS = ("task", "method", "seed")
"""Settings a suite run takes from the suite, never from ``overrides``."""


def suite_jobs(names=None, split: str = "eval", runs_dir: str | Path = "runs/task_suite", methods=METHODS,
               seeds=None, overrides: Mapping[str, Any] | None = None,
               algorithm: str = ALGORITHM) -> dict[str, list]:
    """``{"FILE/ROLE": [(run folder, resolved config), ...]}``, one job per
    seed of ``split`` (``seeds`` overrides the split's); ``methods`` are roles
    of :data:`METHODS`, run as ``algorithm``'s methods (run folders
    ``RUNS/SPLIT/FILE/METHOD/seedN`` name the method run). ``overrides`` are
    settings for every run, layered above the task-file defaults (the
    benchmark's ``--set``; :func:`~memgps.experiments.robustness.run_layer`);
    their ``task_options`` merge with the suite's ``file``. Raises
    :class:`~memgps.errors.ConfigError` for an unknown split, for overrides of
    what the suite sets (``task``, ``method``, ``seed``, the file) and, from
    :func:`~memgps.experiments.config.resolve`, for an unknown setting."""
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")
    if algorithm not in ALGORITHMS:
        raise ConfigError(f"algorithm must be one of {', '.join(ALGORITHMS)}; got {algorithm!r}")
    overrides = dict(overrides or {})
    taken = [key for key in SUITE_KEYS if key in overrides]
    taken += ["task_options.file"] if "file" in overrides.get("task_options", {}) else []
    if taken:
        raise ConfigError(f"overrides must not set {taken[0]!r}: the suite sets it for each run")
    seeds = list(SPLITS[split] if seeds is None else seeds)
    cases = {}
    for name, path in suite_files(names).items():
        for role in methods:
            method = ALGORITHMS[algorithm][role]
            cases[f"{name}/{role}"] = [
                (Path(runs_dir) / split / name / method / f"seed{seed}",
                 resolve(run_layer(overrides, "mujoco", method, seed, {"file": str(path)})))
                for seed in seeds
            ]
    return cases


def train_suite(cases: dict[str, list], workers: int = 2, backend: str = "local",
                progress: bool = True) -> dict[str, dict]:
    """Train the jobs of :func:`suite_jobs` (resuming complete runs) and
    summarize each case ``"FILE/ROLE"`` (:func:`case_summary`)."""
    rows = run_jobs([job for jobs in cases.values() for job in jobs], workers=workers, backend=backend,
                    progress=progress)
    by_dir = {r["run_dir"]: r for r in rows}
    return {case: case_summary([by_dir[str(d)] for d, _ in jobs]) for case, jobs in cases.items()}


def run_task_suite(names=None, split: str = "eval", runs_dir: str | Path = "runs/task_suite", methods=METHODS,
                   workers: int = 2, backend: str = "local", progress: bool = True, seeds=None,
                   overrides: Mapping[str, Any] | None = None, algorithm: str = ALGORITHM) -> dict[str, dict]:
    """:func:`suite_jobs`, trained and summarized by :func:`train_suite`."""
    return train_suite(suite_jobs(names, split, runs_dir, methods, seeds, overrides, algorithm), workers, backend,
                       progress)


def verdict(case: str, summary: dict) -> bool:
    """Whether a case meets its bar (memory: :data:`MEMORY_BAR`; feedforward: fails on every seed)."""
    if case.endswith("/feedforward"):
        return summary["all_success_rate"] == 0.0 and all(not r["stable"] for r in summary["per_run"])
    return summary["stable_rate"] >= MEMORY_BAR


SECTION_BEGIN = "<!-- task-suite:begin (generated by benchmarks/task_suite.py --markdown) -->"
SECTION_END = "<!-- task-suite:end -->"


def render_markdown(report: dict) -> str:
    """The summary table and per-run success counts of a report."""
    settings = f"settings beyond the defaults: `{report['settings']}`; " if report.get("settings") else ""
    algorithm = report.get("algorithm", "badmm")  # reports before the algorithm was recorded ran BADMM
    methods = ", ".join(f"{role} `{method}`" for role, method in ALGORITHMS[algorithm].items())
    lines = [
        f"Split `{report['split']}` (seeds {report['seeds']}); {algorithm.upper()} ({methods}); "
        f"every file without a `[training]` table; "
        f"{settings}{report.get('machine', '')}.",
        "",
        "| task file | method | runs | all conditions at the last iteration | stable (last 3) | bar | | wall s median |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for case, summary in report["cases"].items():
        name, method = case.split("/")
        kept = " (checking only)" if name in CHECKING else ""
        bar = "fails a condition on every seed" if method == "feedforward" else f"stable >= {MEMORY_BAR:.2f}"
        met = ("met" if verdict(case, summary) else "**not met**") if report["split"] == "eval" else "-"
        wall = f"{summary['wall_s_median']:.0f}" if summary.get("wall_s_median") else "-"
        lines.append(f"| `{name}`{kept} | {method} | {summary['runs']} | {summary['all_success_rate']:.2f} "
                     f"| {summary['stable_rate']:.2f} | {bar} | {met} | {wall} |")
    lines += ["", "| task file | method | seed | conditions succeeding, per iteration | final distance per condition |",
              "|---|---|---|---|---|"]
    for case, summary in report["cases"].items():
        name, method = case.split("/")
        for run in summary["per_run"]:
            counts = "".join(map(str, run["success_per_iteration"]))
            dist = " ".join(f"{d:.3f}" for d in run["final_distance"])
            lines.append(f"| `{name}` | {method} | {run['seed']} | `{counts}` | {dist} |")
    return "\n".join(lines) + "\n"
