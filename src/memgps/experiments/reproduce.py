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

``DIR/reproduction.json`` records what each invocation asked (its tasks,
methods and seeds, one request each); the report covers every run any of
them asked for, so a folder can be filled in parts (``--tasks cubby`` after
``--tasks nav2d``, ``--methods hybrid`` after the others, more seeds), and
:func:`report` (``--report-only``) redraws all of it from the folder. Every summary lists the
runs that were asked for but are not complete (``missing_runs``: not
started, interrupted, failed, or killed while running), so that a report of
an interrupted reproduction says what it leaves out.

One process at a time writes the folder: the reproduction, and a report
alone, lock it (:func:`memgps.experiments.sweep.lock_folder`).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memgps.errors import ConfigError, RunFolderError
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
    plots: bool = True,
) -> dict[str, Any]:
    """Train every run (resumably) and write the figures (unless ``plots``
    is false) and summaries. A task, variant or seed named twice runs once.
    Returns the summary (the content of ``summary.json``).

    Raises:
        RunFolderError: another process is using ``out_dir``.
        ConfigError: ``tasks``, ``variants`` or ``seeds`` is empty, two
            variants share a label with different settings, or a setting is
            wrong.
    """
    from memgps.experiments.sweep import lock_folder, run_jobs, unique

    tasks, seeds = unique(tasks, "tasks"), [int(s) for s in unique(seeds, "seeds")]
    variants = _unique_variants(variants)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with lock_folder(out, "reproduction folder"):
        jobs = reproduction_jobs(tasks, variants, seeds, out, overrides, config_file)
        request = {
            "tasks": list(tasks),
            "methods": [{"label": v.label, "method": v.method, "overrides": dict(v.overrides)} for v in variants],
            "seeds": seeds,
        }
        manifest = add_request(_earlier_manifest(out), request)
        (out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1))
        rows = run_jobs(jobs, workers=workers, backend=backend, progress=progress)
        failed = [{"run_dir": r["run_dir"], "status": r["status"], "error": r.get("error")}
                  for r in rows if r["status"] != "complete"]
        return _write_report(out, failed, plots=plots)


def _unique_variants(variants: Sequence[Variant]) -> list[Variant]:
    """``variants`` with each label once (in their order); two variants of one
    label with different settings would share run folders, and are an error."""
    if not variants:
        raise ConfigError("variants is empty; expected at least one")
    by_label: dict[str, Variant] = {}
    for variant in variants:
        earlier = by_label.setdefault(variant.label, variant)
        if earlier != variant:
            raise ConfigError(
                f"variants: two variants are labelled {variant.label!r}, with different settings; "
                "expected one label per variant"
            )
    return list(by_label.values())


def _earlier_manifest(out: Path) -> dict[str, Any]:
    """The folder's ``reproduction.json`` (no requests if there is none). One
    that cannot be read is said on stderr and replaced by this invocation's."""
    path = out / MANIFEST_FILE
    if not path.is_file():
        return {"requests": []}
    try:
        manifest = json.loads(path.read_text())
        requests_of(manifest)
    except (OSError, ValueError, ConfigError) as exc:
        print(f"memgps reproduce: {path} could not be read ({exc}); it now records this invocation only, "
              "and the report leaves out the runs only earlier invocations asked for", file=sys.stderr)
        return {"requests": []}
    return manifest


def requests_of(manifest: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The requests of a manifest: ``{"requests": [...]}``, or the single
    request (``tasks``, ``methods``, ``seeds``) that folders written before
    requests accumulated hold.

    Raises:
        ConfigError: it is neither.
    """
    if isinstance(manifest, Mapping) and isinstance(manifest.get("requests"), list):
        requests = manifest["requests"]
    elif isinstance(manifest, Mapping) and all(k in manifest for k in ("tasks", "methods", "seeds")):
        requests = [manifest]
    else:
        raise ConfigError(f"{MANIFEST_FILE}: expected a 'requests' list (or 'tasks', 'methods' and 'seeds')")
    for request in requests:
        if not (isinstance(request, Mapping) and all(isinstance(request.get(k), list)
                                                     for k in ("tasks", "methods", "seeds"))):
            raise ConfigError(f"{MANIFEST_FILE}: every request needs 'tasks', 'methods' and 'seeds' lists")
    return [{"tasks": list(r["tasks"]), "methods": list(r["methods"]), "seeds": list(r["seeds"])} for r in requests]


def add_request(manifest: Mapping[str, Any], request: dict[str, Any]) -> dict[str, Any]:
    """``manifest`` with ``request`` appended (once: an identical one is not
    added again).

    Raises:
        ConfigError: a method label of ``request`` names another method or
            other settings in an earlier request: both would train into the
            same run folders.
    """
    requests = requests_of(manifest)
    defined = {m["label"]: m for r in requests for m in r["methods"]}
    for method in request["methods"]:
        earlier = defined.get(method["label"])
        if earlier is not None and earlier != method:
            raise ConfigError(
                f"methods: {method['label']!r} was run in this folder as {earlier}, now asked as {method}; "
                "expected the same method and settings (or another --out folder)")
    if request not in requests:
        requests.append(request)
    return {"requests": requests}


def asked_runs(manifest: Mapping[str, Any]) -> list[tuple[str, dict[str, Any], int]]:
    """``(task, method entry, seed)`` of every run any request of the
    manifest asks for, each once: by task (in the order tasks were first
    asked), method (the paper's order, then other labels as first asked) and
    seed."""
    requests = requests_of(manifest)
    tasks = list(dict.fromkeys(t for r in requests for t in r["tasks"]))
    paper_order = [v.label for v in PAPER_VARIANTS]
    methods = sorted({m["label"]: m for r in requests for m in r["methods"]}.values(),
                     key=lambda m: paper_order.index(m["label"]) if m["label"] in paper_order else len(paper_order))
    runs = []
    for task in tasks:
        for method in methods:
            seeds = {int(s) for r in requests if task in r["tasks"] and method in r["methods"] for s in r["seeds"]}
            runs += [(task, method, seed) for seed in sorted(seeds)]
    return runs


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
        # dtype float: a distance results.json holds as null (not finite) is NaN here
        distance = np.array([[it["distance"] for it in r["iterations"][:length]] for r in self.results], dtype=float)
        return np.array([it["samples"] for it in rows]), distance


def read_runs(out_dir: str | Path) -> tuple[dict, dict[str, list[MethodRuns]]]:
    """The manifest and, per task, every variant's runs that finished an iteration."""
    from memgps.experiments.runner import load_results

    out = Path(out_dir)
    try:
        manifest = json.loads(_manifest_path(out).read_text())
    except ValueError as exc:
        raise ConfigError(f"{out / MANIFEST_FILE} is not JSON ({exc})") from None
    by_task: dict[str, list[MethodRuns]] = {}
    dirs: dict[str, dict[str, list[Path]]] = {}
    for task, entry, seed in asked_runs(manifest):
        dirs.setdefault(task, {}).setdefault(entry["label"], []).append(out / task / f"{entry['label']}-seed{seed}")
    for task, by_label in dirs.items():
        methods = []
        for label, run_dirs in by_label.items():
            found = [(d, load_results(d)) for d in run_dirs if (d / "results.json").is_file()]
            found = [(d, r) for d, r in found if r["iterations"]]
            if found:
                methods.append(MethodRuns(label, [d for d, _ in found], [r for _, r in found]))
        by_task[task] = methods
    return manifest, by_task


def _manifest_path(out: Path) -> Path:
    """``out/reproduction.json``; a ConfigError if there is none."""
    path = out / MANIFEST_FILE
    if not path.is_file():
        raise ConfigError(f"{path} does not exist: is {str(out)!r} a memgps reproduce folder?")
    return path


def missing_runs(out_dir: str | Path, manifest: dict, known: Sequence[dict] = ()) -> list[dict]:
    """Every run the manifest asks for that is not complete, from its folder:
    ``run_dir``, ``task``, ``method`` (the variant's label), ``seed``,
    ``status``, ``iterations`` (finished), ``expected_iterations`` (from its
    ``config.toml``; ``None`` without one) and ``error``.

    ``status`` is ``"not started"`` (no ``results.json``), ``"unreadable"``
    (a damaged one), or what its ``results.json`` says: ``"interrupted"``,
    ``"failed"``, or ``"running"`` (killed, or running now). ``known``: rows
    (``run_dir``, ``status``, ``error``) of runs just trained, which tell the
    status of a run that kept no files (one that failed in its first iteration).
    """
    from memgps.experiments.runner import load_results, load_run_config

    out = Path(out_dir)
    told = {str(r["run_dir"]): r for r in known}
    missing = []
    for task, entry, seed in asked_runs(manifest):
        run_dir = out / task / f"{entry['label']}-seed{seed}"
        status, error, iterations = "not started", None, 0
        if (run_dir / "results.json").is_file():
            try:
                results = load_results(run_dir)
            except RunFolderError as exc:
                status, error = "unreadable", str(exc)
            else:
                status, error = results.get("status"), results.get("error")
                iterations = len(results["iterations"])
        if status == "complete":
            continue
        if status == "not started" and str(run_dir) in told:
            status, error = told[str(run_dir)]["status"], told[str(run_dir)].get("error")
        try:
            expected = load_run_config(run_dir).iterations
        except (ConfigError, RunFolderError, OSError):
            expected = None
        missing.append({"run_dir": str(run_dir), "task": task, "method": entry["label"], "seed": seed,
                        "status": status, "iterations": iterations, "expected_iterations": expected,
                        "error": error})
    return missing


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
    return {"seeds": sorted({seed for _, _, seed in asked_runs(manifest)}), "tasks": tasks}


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
    missing = summary.get("missing_runs", [])
    if missing:
        lines += ["", "## Missing runs", "", f"{len(missing)} of {summary.get('expected_runs', '?')} runs are not "
                  "complete: the tables above leave out the ones without a finished iteration and show the "
                  "others at their last finished iteration.", "", "| run | status | iterations |", "|---|---|---|"]
        lines += [f"| {_run_name(run)} | {run['status']} | {_iterations(run)} |" for run in missing]
    for run in summary.get("failed_runs", []):
        if run.get("error"):
            lines.append(f"\n{run['run_dir']} {run['status']}: {run['error']}")
    return "\n".join(lines)


def _run_name(run: dict) -> str:
    return f"{run['task']}/{Path(run['run_dir']).name}"


def _iterations(run: dict) -> str:
    expected = run.get("expected_iterations")
    return f"{run['iterations']} of {expected}" if expected is not None else str(run["iterations"])


def format_missing(summary: dict) -> str:
    """A few lines for the terminal: which runs the summary misses, and how
    to train them (empty if none)."""
    missing = summary.get("missing_runs", [])
    if not missing:
        return ""
    lines = [f"memgps reproduce: {len(missing)} of {summary.get('expected_runs', '?')} runs are not complete "
             "(the summary leaves them out or shows their last finished iteration):"]
    lines += [f"  {_run_name(run)}: {run['status']}, {_iterations(run)} iterations" for run in missing]
    lines.append("run the reproduction again to train them (complete runs are reused, stopped ones resumed)")
    return "\n".join(lines)


def report(out_dir: str | Path, failed: list[dict] | None = None, *, notify: bool = True,
           plots: bool = True) -> dict[str, Any]:
    """Read the folder's runs; write ``summary.json``, ``summary.md`` and,
    if ``plots``, ``results_figure.png`` and ``traces.png``, with the folder
    locked. Returns the summary.

    Args:
        out_dir: a reproduction folder (with its ``reproduction.json``).
        failed: the runs that did not complete (``run_dir``, ``status``,
            ``error``), recorded in the summary as ``failed_runs``; ``None``
            (a report of the folder alone): every run the manifest asks for
            that is not complete, as its folder shows.
        notify: say on stderr which runs are not complete, if any.

    Raises:
        ConfigError: ``out_dir`` has no ``reproduction.json``.
        RunFolderError: another process is using ``out_dir``.
    """
    from memgps.experiments.sweep import lock_folder

    out = Path(out_dir)
    _manifest_path(out)
    with lock_folder(out, "reproduction folder"):
        return _write_report(out, failed, notify=notify, plots=plots)


def _write_report(out: Path, failed: list[dict] | None, *, notify: bool = True, plots: bool = True) -> dict[str, Any]:
    """:func:`report` in a folder this process has locked."""
    from memgps.experiments.plots import plot_reproduction_results, plot_reproduction_traces

    manifest, by_task = read_runs(out)
    missing = missing_runs(out, manifest, failed or ())
    if failed is None:
        failed = [{"run_dir": r["run_dir"], "status": r["status"], "error": r["error"]} for r in missing]
    expected = len(asked_runs(manifest))
    summary = {**summarize(manifest, by_task), "failed_runs": list(failed), "expected_runs": expected,
               "missing_runs": missing}
    from memgps.experiments.run_folder import strict_json

    (out / "summary.json").write_text(strict_json(summary))
    (out / "summary.md").write_text(format_summary(summary) + "\n")
    if plots and any(by_task.values()):
        plot_reproduction_results(by_task, out / "results_figure.png")
        plot_reproduction_traces(by_task, out / "traces.png")
    if notify and missing:
        print(format_missing(summary), file=sys.stderr)
    return summary
