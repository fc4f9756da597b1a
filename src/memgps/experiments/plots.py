"""The paper's figures, drawn from a run folder's files only.

* ``distance_vs_samples.png``: the task metric of the policy (noise-free, one
  line per condition) against the training samples used, with the success
  threshold dashed, as in the paper's Fig. 4.
* ``cost_vs_samples.png``: the teachers' mean sample cost per condition.
* ``trajectories.png``: the latest evaluation traces per condition (for 3D
  traces a top and a side view), with the task's landmarks (targets, starts,
  holes).

``memgps plot RUN_DIR`` redraws both; :func:`plot_comparison` draws a sweep.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from memgps.errors import RunFolderError  # noqa: E402

COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def plot_run(run_dir: str | Path) -> list[Path]:
    """Draw both figures of ``run_dir``; returns their paths."""
    from memgps.experiments.evaluation import run_folder_argument
    from memgps.experiments.run_folder import RESULTS_FILE, ROLLOUTS_FILE, load_folder_config, load_results

    run_dir = run_folder_argument(run_dir)  # RUN/results.json: "give the run folder"
    results = load_results(run_dir)
    if not results["iterations"]:
        raise RunFolderError(f"{run_dir} has no finished iteration to plot (status {results.get('status')!r})")
    check_plotted_results(results, run_dir / RESULTS_FILE)
    paths = [
        plot_distance_vs_samples(results, run_dir / "distance_vs_samples.png"),
        plot_cost_vs_samples(results, run_dir / "cost_vs_samples.png"),
    ]
    rollouts = run_dir / ROLLOUTS_FILE
    if rollouts.is_file():
        from memgps.experiments.config import build_run_task

        task = build_run_task(load_folder_config(run_dir))
        traces, iteration = _read_rollouts(rollouts)
        if len(traces) != len(results["iterations"][-1]["distance"]):
            raise RunFolderError(f"{rollouts} holds the traces of {len(traces)} conditions and {run_dir / RESULTS_FILE} "
                                 f"the distances of {len(results['iterations'][-1]['distance'])}: one of them is damaged")
        landmarks = task.landmarks() if hasattr(task, "landmarks") else {}
        title = f"{results['task']} / {results['method']} / seed {results['seed']}: iteration {iteration}"
        paths.append(plot_trajectories(traces, landmarks, results, title, run_dir / "trajectories.png"))
    return paths


def _read_rollouts(path: Path) -> tuple[np.ndarray, int]:
    """``trace_points`` and ``iteration`` of a run's rollouts file (errors name it)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            traces, iteration = np.asarray(data["trace_points"], dtype=float), int(data["iteration"])
    except (OSError, ValueError, KeyError, TypeError, EOFError) as exc:
        from memgps.core.state import npz_refusal

        raise RunFolderError(f"{path} is not a memgps rollouts file, or is damaged ({npz_refusal(exc)})") from None
    if traces.ndim != 3 or traces.shape[-1] not in (2, 3):
        raise RunFolderError(f"{path}: trace_points must be (conditions, steps, 2 or 3); got shape {traces.shape} (the file is damaged)")
    return traces, iteration


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_plotted_results(results: dict, path: Path) -> None:
    """What the plots read of ``results.json`` (``path``), checked: a file
    that parses but is damaged (an entry missing, of the wrong type, of the
    wrong length) is a :class:`~memgps.errors.RunFolderError` naming the file
    and the entry, not a traceback. Numbers may be null (what is written for
    a non-finite number): they are drawn as gaps."""

    missing = object()

    def fail(where: str, expected: str, value) -> None:
        shown = repr(value)
        shown = "is missing" if value is missing else f"got {shown if len(shown) <= 60 else shown[:57] + '...'}"
        raise RunFolderError(f"{path}: {where} must be {expected}; {shown} (the file is damaged)")

    for key, ok, expected in (("task", str, "a string"), ("method", str, "a string"), ("seed", int, "an integer")):
        if not isinstance(results.get(key), ok) or isinstance(results.get(key), bool):
            fail(key, expected, results.get(key, missing))
    count = None
    for i, row in enumerate(results["iterations"]):
        if not isinstance(row, dict):
            fail(f"iterations[{i}]", "a table", row)
        if not _is_number(row.get("samples")):
            fail(f"iterations[{i}].samples", "a number", row.get("samples", missing))
        for key in ("distance", "sample_cost"):
            values = row.get(key, missing)
            count = len(values) if count is None and isinstance(values, list) else count
            if not (isinstance(values, list) and len(values) == count and count > 0
                    and all(v is None or _is_number(v) for v in values)):
                fail(f"iterations[{i}].{key}", f"a list of {count or 'one or more'} numbers, one per condition", values)
    final = results.get("final")
    if final is not None and not isinstance(final, dict):
        fail("final", "a table", final)
    success = (final or {}).get("success")
    if success is not None and not (isinstance(success, list) and len(success) == count
                                    and all(isinstance(v, bool) for v in success)):
        fail("final.success", f"a list of {count} true or false, one per condition", success)
    thresholds = results.get("thresholds", [])
    if not (isinstance(thresholds, list) and all(v is None or _is_number(v) for v in thresholds)):
        fail("thresholds", "a list of numbers", thresholds)
    names = results.get("conditions", [])
    if names is not None and not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        fail("conditions", "a list of condition names", names)


def _save(fig, path: Path, dpi: int) -> Path:
    """``fig`` written to ``path`` and closed; a folder that cannot be written
    is a :class:`~memgps.errors.RunFolderError` naming the file."""
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        raise RunFolderError(f"{path} cannot be written ({exc.strerror or exc}); is its folder read-only?") from None
    finally:
        plt.close(fig)
    return path


def _per_condition_lines(results: dict, key: str, ylabel: str, title: str, path: Path, extra=None) -> Path:
    """One line per condition of ``results["iterations"][*][key]`` against samples."""
    rows = results["iterations"]
    samples = [r["samples"] for r in rows]
    values = np.array([[np.nan if v is None else v for v in r[key]] for r in rows], dtype=float)  # null: not finite
    names = _condition_names(results, values.shape[1])
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in range(values.shape[1]):
        ax.plot(samples, values[:, m], marker="o", ms=3, color=COLORS[m % len(COLORS)], label=names[m])
    if extra is not None:
        extra(ax)
    if np.all(values > 0):
        ax.set_yscale("log")
    ax.set_xlabel("training samples")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path, dpi=120)


def _condition_names(results: dict, count: int) -> list[str]:
    names = results.get("conditions") or []
    return list(names) if len(names) == count else [f"condition {m}" for m in range(count)]


def _run_title(results: dict) -> str:
    return f"{results['task']} / {results['method']} / seed {results['seed']}"


def plot_distance_vs_samples(results: dict, path: Path) -> Path:
    """The policy's distance per condition against samples, the threshold dashed."""
    thresholds = np.array([np.nan if v is None else v for v in results.get("thresholds") or []], dtype=float)
    thresholds = thresholds[np.isfinite(thresholds)]

    def draw_thresholds(ax):
        if thresholds.size:
            for value in np.unique(np.round(thresholds, 12)):
                ax.axhline(value, color="k", ls="--", lw=1)
            ax.plot([], [], color="k", ls="--", lw=1, label="success threshold")

    final = results.get("final") or {}
    n_ok, n = sum(final.get("success", [])), len(final.get("success", []))
    title = f"{_run_title(results)}: {n_ok}/{n} succeed ({results.get('status', '')})"
    return _per_condition_lines(results, "distance", "distance to target", title, path, draw_thresholds)


def plot_cost_vs_samples(results: dict, path: Path) -> Path:
    """Mean total cost of the iteration's samples per condition against samples
    used: the teachers' samples, or (RWR, which has none) the policy's own."""
    who = "policy samples" if results.get("method") == "rwr" else "teachers"
    return _per_condition_lines(results, "sample_cost", f"mean sample cost ({who})", _run_title(results), path)


def plot_trajectories(traces: np.ndarray, landmarks: dict, results: dict, title: str, path: Path) -> Path:
    """``traces (M, T, 2 or 3)``; ``landmarks`` maps a label to points ``(n, 2 or 3)``."""
    dims = traces.shape[-1]
    views = [(0, 1, "x", "y")] if dims == 2 else [(0, 1, "x (top view)", "y"), (1, 2, "y (side view)", "z")]
    fig, axes = plt.subplots(1, len(views), figsize=(5 * len(views), 4.5), squeeze=False)
    final = results.get("final") or {}
    success = final.get("success", [None] * len(traces))
    names = _condition_names(results, len(traces))
    for ax, (i, j, xl, yl) in zip(axes[0], views):
        for m, tr in enumerate(traces):
            color = COLORS[m % len(COLORS)]
            mark = "" if success[m] is None else (" ok" if success[m] else " FAIL")
            ax.plot(tr[:, i], tr[:, j], color=color, lw=1.5, label=f"{names[m]}{mark}")
            ax.plot(tr[0, i], tr[0, j], "o", color=color, ms=5)
            ax.plot(tr[-1, i], tr[-1, j], "x", color=color, ms=7)
        for k, (label, pts) in enumerate(landmarks.items()):
            pts = np.atleast_2d(np.asarray(pts, dtype=float))
            ax.scatter(pts[:, i], pts[:, j], marker="*^sD"[k % 4], s=90, edgecolor="k", facecolor="none", label=label, zorder=5)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title + "  (o start, x end)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi=120)


def plot_comparison(summary: Sequence[dict], path: Path) -> Path:
    """Final distance per condition for every (method, seed) of a sweep.

    ``summary`` rows: ``{"method", "seed", "distance": [...], "thresholds": [...]}``.
    """
    methods = sorted({r["method"] for r in summary})
    M = max(len(r["distance"]) for r in summary)
    fig, axes = plt.subplots(1, M, figsize=(3.2 * M, 3.6), squeeze=False, sharey=True)
    for m in range(M):
        ax = axes[0][m]
        for k, method in enumerate(methods):
            vals = [r["distance"][m] for r in summary if r["method"] == method and m < len(r["distance"])]
            ax.scatter(np.full(len(vals), k) + np.linspace(-0.15, 0.15, len(vals)), vals, color=COLORS[k % len(COLORS)])
        thr = [r["thresholds"][m] for r in summary if m < len(r.get("thresholds", []))]
        if thr:
            ax.axhline(thr[0], color="k", ls="--", lw=1)
        ax.set_xticks(range(len(methods)), methods, rotation=20)
        ax.set_yscale("log")
        ax.set_title(f"condition {m}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("final distance (dashed: success threshold)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- #
# memgps reproduce: the paper's Fig. 4 and its trace rows
# --------------------------------------------------------------------------- #
def plot_reproduction_results(by_task: dict, path: Path) -> Path:
    """One row per task, one panel per condition: distance against samples,
    one line per method (median over seeds, band min-max), threshold dashed.

    ``by_task``: task -> list of :class:`~memgps.experiments.reproduce.MethodRuns`.
    """
    tasks = [t for t, runs in by_task.items() if runs]
    cols = max(len(runs[0].results[0]["iterations"][-1]["distance"]) for t, runs in by_task.items() if runs)
    fig, axes = plt.subplots(len(tasks), cols, figsize=(3.3 * cols, 2.9 * len(tasks)), squeeze=False)
    for row, task in enumerate(tasks):
        methods = by_task[task]
        first = methods[0].results[0]
        M = len(first["iterations"][-1]["distance"])
        names = _condition_names(first, M)
        thresholds = first.get("thresholds") or []
        for m in range(cols):
            ax = axes[row][m]
            if m >= M:
                ax.axis("off")
                continue
            for k, runs in enumerate(methods):
                samples, distance = runs.curves()
                d = np.maximum(distance[:, :, m], 1e-6)  # log axis
                color = COLORS[k % len(COLORS)]
                # Markers: a run of one iteration is a single point.
                ax.plot(samples, np.median(d, axis=0), color=color, lw=1.5, marker="o", ms=2, label=runs.label)
                if len(d) > 1:
                    ax.fill_between(samples, d.min(axis=0), d.max(axis=0), color=color, alpha=0.15, lw=0)
            if m < len(thresholds):
                ax.axhline(thresholds[m], color="k", ls="--", lw=1)
            ax.set_yscale("log")
            ax.set_title(f"{task}: {names[m]}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            ax.set_xlabel("training samples", fontsize=8)
            if m == 0:
                ax.set_ylabel("distance (dashed: threshold)", fontsize=8)
        axes[row][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_reproduction_traces(by_task: dict, path: Path) -> Path:
    """One row per task, one panel per method: the first seed's noise-free
    traces of every condition at its last iteration (3D traces in the y-z
    side view), with the task's landmarks."""
    from memgps.experiments.config import build_run_task
    from memgps.experiments.run_folder import ROLLOUTS_FILE, load_folder_config

    tasks = [t for t, runs in by_task.items() if runs]
    cols = max(len(by_task[t]) for t in tasks)
    fig, axes = plt.subplots(len(tasks), cols, figsize=(2.8 * cols, 2.8 * len(tasks)), squeeze=False)
    for row, task in enumerate(tasks):
        for col in range(cols):
            ax = axes[row][col]
            if col >= len(by_task[task]):
                ax.axis("off")
                continue
            runs = by_task[task][col]
            rollouts = runs.run_dirs[0] / ROLLOUTS_FILE
            if not rollouts.is_file():
                ax.axis("off")
                continue
            with np.load(rollouts) as data:
                traces = data["trace_points"]
            config = load_folder_config(runs.run_dirs[0])
            landmarks = build_run_task(config).landmarks()
            _draw_traces(ax, traces, landmarks, runs.results[0])
            ax.set_title(f"{task}: {runs.label} (seed {runs.results[0]['seed']})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_traces(ax, traces: np.ndarray, landmarks: dict, results: dict) -> None:
    i, j = (0, 1) if traces.shape[-1] == 2 else (1, 2)
    success = (results.get("final") or {}).get("success", [None] * len(traces))
    for m, tr in enumerate(traces):
        color = COLORS[m % len(COLORS)]
        ax.plot(tr[:, i], tr[:, j], color=color, lw=1.2, ls="-" if success[m] else ":")
        ax.plot(tr[0, i], tr[0, j], "o", color=color, ms=3)
    for k, pts in enumerate(landmarks.values()):
        pts = np.atleast_2d(np.asarray(pts, dtype=float))
        ax.scatter(pts[:, i], pts[:, j], marker="*^sD"[k % 4], s=50, edgecolor="k", facecolor="none", zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.tick_params(labelsize=6)
    ax.grid(True, alpha=0.3)
