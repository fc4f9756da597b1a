"""The paper's comparison: every method on every task over several seeds, and
its results figure (Fig. 4).

``memgps reproduce --out DIR`` trains tasks x methods x seeds into
``DIR/TASK/METHOD-seedN`` (normal run folders, through
:func:`memgps.experiments.sweep.run_jobs`: complete runs are reused, stopped
ones resumed, so rerunning an interrupted reproduction continues it), then
draws and writes, from the run folders' files only,

* ``results_figure.png``: one row per task, one panel per condition, the
  policy's distance against training samples, one line per method (median
  over seeds, band min-max), the success threshold dashed;
* ``traces.png``: each method's noise-free trajectories per task (the first
  seed's last iteration);
* ``summary.md`` and ``summary.json``: per task, method and condition, the
  success rate over seeds and the median final distance, with the samples
  used and the wall time.

``DIR/reproduction.json`` records what was asked (tasks, methods, seeds);
:func:`report` redraws everything from the folder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memgps.errors import ConfigError
from memgps.settings import merge


@dataclass(frozen=True)
class Variant:
    """One line of the figure: a method with its settings.

    Attributes:
        label: its name in folders, the figure and the summary.
        method: the :class:`~memgps.experiments.config.RunConfig` method.
        overrides: further settings (merged over the task's defaults).
    """

    label: str
    method: str
    overrides: Mapping[str, Any] = field(default_factory=dict)


PAPER_VARIANTS: tuple[Variant, ...] = (
    Variant("memory", "memory"),
    Variant("feedforward", "feedforward"),
    Variant("lstm", "lstm"),
    Variant("hybrid", "hybrid"),
    Variant("rwr-5", "rwr", {"sampling": {"samples_per_condition": 5}}),
    Variant("rwr-25", "rwr", {"sampling": {"samples_per_condition": 25}}),
)
"""The paper's six methods: GPS with memory states, feedforward, LSTM and
hybrid policies, and RWR (linear policy with memory) at 5 and 25 samples per
condition per iteration."""

QUICK_TASKS = ("nav2d",)
QUICK_SEEDS = (0, 1)
MANIFEST_FILE = "reproduction.json"


def variants_named(labels: Sequence[str] | None) -> list[Variant]:
    """The variants with these labels, in the paper's order (``None``: all)."""
    if labels is None:
        return list(PAPER_VARIANTS)
    known = {v.label: v for v in PAPER_VARIANTS}
    unknown = [label for label in labels if label not in known]
    if unknown:
        raise ConfigError(f"unknown method {unknown[0]!r} for reproduce; expected some of {', '.join(known)}")
    return [v for v in PAPER_VARIANTS if v.label in labels]


def reproduction_jobs(
    tasks: Sequence[str],
    variants: Sequence[Variant],
    seeds: Sequence[int],
    out_dir: Path,
    overrides: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
) -> list[tuple[Path, Any]]:
    """``(run_dir, RunConfig)`` of every task x variant x seed. ``overrides``
    (command-line settings) win over the variant's, which win over the file's."""
    from memgps.experiments.config import resolve

    jobs = []
    for task in tasks:
        for variant in variants:
            for seed in seeds:
                layer = merge(dict(variant.overrides), dict(overrides or {}))
                layer.update(task=task, method=variant.method, seed=int(seed))
                jobs.append((out_dir / task / f"{variant.label}-seed{seed}", resolve(layer, config_file)))
    return jobs


def run_reproduction(
    *,
    tasks: Sequence[str],
    variants: Sequence[Variant],
    seeds: Sequence[int],
    out_dir: str | Path,
    overrides: Mapping[str, Any] | None = None,
    config_file: str | Path | None = None,
    workers: int = 2,
    backend: str = "local",
    progress: bool = True,
) -> dict[str, Any]:
    """Train every run (resumably) and write the figures and summaries.
    Returns the summary (the content of ``summary.json``)."""
    from memgps.experiments.sweep import run_jobs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = reproduction_jobs(tasks, variants, seeds, out, overrides, config_file)
    manifest = {
        "tasks": list(tasks),
        "methods": [{"label": v.label, "method": v.method, "overrides": dict(v.overrides)} for v in variants],
        "seeds": [int(s) for s in seeds],
    }
    earlier = _tasks_already_in(out, manifest)
    manifest["tasks"] = earlier + [t for t in manifest["tasks"] if t not in earlier]
    (out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1))
    rows = run_jobs(jobs, workers=workers, backend=backend, progress=progress)
    failed = [{"run_dir": r["run_dir"], "status": r["status"], "error": r.get("error")}
              for r in rows if r["status"] != "complete"]
    return report(out, failed)


def _tasks_already_in(out: Path, manifest: dict[str, Any]) -> list[str]:
    """The tasks of the folder's earlier reproduction if it had the same
    methods and seeds: a second call with other ``tasks`` adds them to the
    folder (its report covers all), rather than hiding the earlier ones."""
    path = out / MANIFEST_FILE
    if not path.is_file():
        return []
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    same = isinstance(old, dict) and old.get("methods") == manifest["methods"] and old.get("seeds") == manifest["seeds"]
    return [t for t in old.get("tasks", []) if isinstance(t, str)] if same else []


# --------------------------------------------------------------------------- #
# Reading the folder back
# --------------------------------------------------------------------------- #
@dataclass
class MethodRuns:
    """The runs of one variant on one task, read from their folders.

    Attributes:
        label: the variant.
        run_dirs: one per seed that has a ``results.json``.
        results: their ``results.json`` contents.
    """

    label: str
    run_dirs: list[Path]
    results: list[dict]

    def curves(self) -> tuple[np.ndarray, np.ndarray]:
        """``samples (I,)`` and ``distance (S, I, M)`` over the iterations every seed finished."""
        length = min(len(r["iterations"]) for r in self.results)
        rows = self.results[0]["iterations"][:length]
        distance = np.array([[it["distance"] for it in r["iterations"][:length]] for r in self.results])
        return np.array([it["samples"] for it in rows]), distance


def read_runs(out_dir: str | Path) -> tuple[dict, dict[str, list[MethodRuns]]]:
    """The manifest and, per task, every variant's runs that finished an iteration."""
    from memgps.experiments.runner import load_results

    out = Path(out_dir)
    path = out / MANIFEST_FILE
    if not path.is_file():
        raise ConfigError(f"{path} does not exist: is {str(out)!r} a memgps reproduce folder?")
    manifest = json.loads(path.read_text())
    by_task: dict[str, list[MethodRuns]] = {}
    for task in manifest["tasks"]:
        methods = []
        for entry in manifest["methods"]:
            dirs = [out / task / f"{entry['label']}-seed{seed}" for seed in manifest["seeds"]]
            found = [(d, load_results(d)) for d in dirs if (d / "results.json").is_file()]
            found = [(d, r) for d, r in found if r["iterations"]]
            if found:
                methods.append(MethodRuns(entry["label"], [d for d, _ in found], [r for _, r in found]))
        by_task[task] = methods
    return manifest, by_task


def summarize(manifest: dict, by_task: dict[str, list[MethodRuns]]) -> dict[str, Any]:
    """Per task, method and condition: success rate over seeds, median final
    distance; per method: seeds with every condition successful, samples, wall time."""
    tasks = {}
    for task, methods in by_task.items():
        entries = {}
        for runs in methods:
            final = np.array([r["iterations"][-1]["distance"] for r in runs.results])
            success = np.array([r["iterations"][-1]["success"] for r in runs.results])
            first = runs.results[0]
            entries[runs.label] = {
                "seeds": [r["seed"] for r in runs.results],
                "status": [r.get("status") for r in runs.results],
                "conditions": first.get("conditions") or [f"condition {m}" for m in range(final.shape[1])],
                "thresholds": first.get("thresholds", []),
                "success_rate": success.mean(axis=0).tolist(),
                "median_final_distance": np.median(final, axis=0).tolist(),
                "final_distance": final.tolist(),
                "all_conditions_seeds": int(success.all(axis=1).sum()),
                "samples": int(first["iterations"][-1]["samples"]),
                "iterations": int(len(first["iterations"])),
                "median_wall_s": float(np.median([r.get("wall_s") or 0.0 for r in runs.results])),
            }
        tasks[task] = entries
    return {"seeds": manifest["seeds"], "tasks": tasks}


def format_summary(summary: dict) -> str:
    """``summary.md``: one table per task."""
    lines = ["# Reproduction summary", "", f"Seeds: {', '.join(map(str, summary['seeds']))}. Success and "
             "distance at the last iteration (noise-free rollout of the policy); median over seeds."]
    for task, entries in summary["tasks"].items():
        lines += ["", f"## {task}", ""]
        if not entries:
            lines.append("(no finished run)")
            continue
        names = next(iter(entries.values()))["conditions"]
        head = "| method | " + " | ".join(f"{n}: success, median d" for n in names)
        lines += [head + " | all conditions | samples | median wall s |", "|---" * (len(names) + 4) + "|"]
        for label, e in entries.items():
            n = len(e["seeds"])
            cells = [f"{round(r * n)}/{n}, {d:.3f}" for r, d in zip(e["success_rate"], e["median_final_distance"])]
            lines.append(
                f"| {label} | " + " | ".join(cells)
                + f" | {e['all_conditions_seeds']}/{n} | {e['samples']} | {e['median_wall_s']:.1f} |"
            )
    for run in summary.get("failed_runs", []):
        lines.append(f"\n{run['run_dir']} {run['status']}: {run['error']}")
    return "\n".join(lines)


def report(out_dir: str | Path, failed: list[dict] | None = None) -> dict[str, Any]:
    """Read the folder's runs; write ``summary.json``, ``summary.md``,
    ``results_figure.png`` and ``traces.png``. Returns the summary
    (``failed``: the runs that did not complete, recorded in it)."""
    from memgps.experiments.plots import plot_reproduction_results, plot_reproduction_traces

    out = Path(out_dir)
    manifest, by_task = read_runs(out)
    summary = {**summarize(manifest, by_task), "failed_runs": list(failed or [])}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "summary.md").write_text(format_summary(summary) + "\n")
    if any(by_task.values()):
        plot_reproduction_results(by_task, out / "results_figure.png")
        plot_reproduction_traces(by_task, out / "traces.png")
    return summary
