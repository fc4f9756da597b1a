"""Speed of whole training runs, this code against a baseline commit, side by side.

Measured in one invocation, for this tree's ``memgps`` (``new``) and for a
baseline source tree (``base``, default ``/tmp/base12/src``, a ``git worktree``
of commit bd0abdd), each run in a fresh subprocess with ``PYTHONPATH`` set to
that tree's ``src``, one BLAS/OpenMP/torch thread and one simulation thread
(``MEMGPS_SIM_THREADS=1``, what each of a 2-worker sweep's runs gets):

* **runs**: a full nav2d and a full peg_sort memory run (the tasks' default
  settings at 20 iterations, ``--iterations``; seed 0 and 1), two runs of the same code started together (2
  runs in parallel on the 2 cores, as a sweep runs them). Per run: the
  process's wall seconds (start-up and imports included), the run's own
  ``wall_s`` and its per-phase seconds from ``results.json``'s ``timing_s``
  (sampling, costs, dynamics fit, policy linearization, trajectory
  optimization, policy training, evaluation), the training calls and the
  seconds per call (a wrapper times every ``GaussianMLPPolicy.fit``), and
  the final success;
* **sweep**: ``memgps sweep --task nav2d --methods memory --seeds 0-9
  --workers 2``: wall seconds and runs per minute.

The two versions are interleaved (new, base, new, base, ...) ``--repeats``
times; figures are the minimum over repeats (and over the two parallel
runs), with the median alongside, and every ratio is ``base / new`` from the
same invocation. The machine's load average is recorded before and after.

Usage::

    python benchmarks/bench_training.py --json OUT.json [--repeats 1] [--base-src /tmp/base12/src]
        [--skip-peg] [--skip-sweep]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NEW_SRC = HERE.parent / "src"

# Runs inside the subprocess: time every training call, then run the CLI.
DRIVER = r"""
import json, sys, time
import memgps.policies.gaussian as g
calls = []
orig = g.GaussianMLPPolicy.fit
def fit(self, *a, **k):
    t0 = time.perf_counter()
    try:
        return orig(self, *a, **k)
    finally:
        calls.append(time.perf_counter() - t0)
g.GaussianMLPPolicy.fit = fit
from memgps.experiments.cli import main
try:
    code = main(sys.argv[2:])
finally:
    json.dump({"fit_s": calls}, open(sys.argv[1], "w"))
sys.exit(code)
"""

PHASES = ("sampling", "costs", "dynamics", "policy_linearization", "trajopt", "policy_training", "evaluation")


def _env(src: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(src)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    # The two runs of a pair share the 2 cores as two sweep workers do, and a
    # sweep gives each worker one simulation thread (bd0abdd ignores this).
    env["MEMGPS_SIM_THREADS"] = "1"
    return env


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


ITERATIONS = 20
"""Default outer iterations of every measured run (``--iterations``): the task
defaults when issue 12 set its bars (nav2d and peg_sort now default to 30,
docs/robustness.md), so both versions run the same work."""


def _start_run(src: Path, task: str, seed: int, workdir: Path, iterations: int):
    out = workdir / f"{task}-{seed}"
    calls = workdir / f"{task}-{seed}-calls.json"
    cmd = [sys.executable, "-c", DRIVER, str(calls), "train", "--task", task, "--method", "memory",
           "--seed", str(seed), "--out", str(out), "--no-progress", "--no-plots", "--iterations", str(iterations)]
    proc = subprocess.Popen(cmd, env=_env(src), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, out, calls, time.perf_counter()


def _finish_run(proc, out: Path, calls: Path, t0: float) -> dict:
    _, err = proc.communicate()
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"run {out} failed:\n{err[-2000:]}")
    results = json.loads((out / "results.json").read_text())
    fit_s = json.loads(calls.read_text())["fit_s"]
    timing = results.get("timing_s", {})
    return {
        "process_s": round(process_s, 3),
        "wall_s": results["wall_s"],
        "phases_s": {k: timing.get(k, 0.0) for k in PHASES},
        "training_calls": len(fit_s),
        "training_s_per_call": round(sum(fit_s) / max(len(fit_s), 1), 5),
        "success": results["final"]["success"],
    }


def measure_pair(src: Path, task: str, iterations: int) -> list[dict]:
    """Two runs of ``task`` (seeds 0 and 1) started together."""
    with tempfile.TemporaryDirectory(prefix="bench_training_") as tmp:
        started = [_start_run(src, task, seed, Path(tmp), iterations) for seed in (0, 1)]
        return [_finish_run(*s) for s in started]


def measure_sweep(src: Path, seeds: str, workers: int, iterations: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        cmd = [sys.executable, "-m", "memgps.experiments.cli", "sweep", "--task", "nav2d", "--methods", "memory",
               "--seeds", seeds, "--workers", str(workers), "--out", str(Path(tmp) / "sweep"),
               "--iterations", str(iterations)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=_env(src), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"sweep failed:\n{proc.stderr[-2000:]}")
        runs = sorted((Path(tmp) / "sweep").rglob("results.json"))
        n = sum(1 for r in runs if json.loads(r.read_text()).get("status") == "complete")
    return {"wall_s": round(wall, 2), "runs": n, "runs_per_minute": round(60.0 * n / wall, 2)}


def _summary(values: list[float]) -> dict:
    return {"min": round(min(values), 4), "median": round(statistics.median(values), 4)}


def _summarize_runs(runs: list[dict]) -> dict:
    out = {
        "process_s": _summary([r["process_s"] for r in runs]),
        "wall_s": _summary([r["wall_s"] for r in runs]),
        "training_s_per_call": _summary([r["training_s_per_call"] for r in runs]),
        "training_calls": runs[0]["training_calls"],
        "phases_s": {k: _summary([r["phases_s"][k] for r in runs]) for k in PHASES},
        "success": [r["success"] for r in runs],
    }
    return out


def _ratio(base: dict, new: dict, key: str = "min") -> float | None:
    return round(base[key] / new[key], 2) if new[key] > 0 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", required=True, help="write the results here")
    parser.add_argument("--repeats", type=int, default=1, help="interleaved repeats of every measurement")
    parser.add_argument("--base-src", default="/tmp/base12/src", help="the baseline's src folder (commit bd0abdd)")
    parser.add_argument("--skip-peg", action="store_true")
    parser.add_argument("--skip-sweep", action="store_true")
    parser.add_argument("--sweep-seeds", default="0-9")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=ITERATIONS,
                        help="outer iterations of every run (default 20, issue 12's setting)")
    args = parser.parse_args()
    versions = {"new": NEW_SRC, "base": Path(args.base_src)}
    report: dict = {
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "load_before": _load(),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "repeats": args.repeats,
        "iterations": args.iterations,
        "base_src": str(versions["base"]),
    }
    tasks = ["nav2d"] + ([] if args.skip_peg else ["peg_sort"])
    raw: dict = {task: {v: [] for v in versions} for task in tasks}
    sweeps: dict = {v: [] for v in versions}
    for rep in range(args.repeats):
        for task in tasks:
            for name, src in versions.items():
                print(f"[{rep}] {task} {name} (2 runs in parallel) ...", file=sys.stderr, flush=True)
                raw[task][name] += measure_pair(src, task, args.iterations)
        if not args.skip_sweep:
            for name, src in versions.items():
                print(f"[{rep}] sweep {name} ...", file=sys.stderr, flush=True)
                sweeps[name].append(measure_sweep(src, args.sweep_seeds, args.workers, args.iterations))
    for task in tasks:
        summ = {name: _summarize_runs(raw[task][name]) for name in versions}
        new, base = summ["new"], summ["base"]
        summ["ratio_base_over_new"] = {
            "process_s": _ratio(base["process_s"], new["process_s"]),
            "wall_s": _ratio(base["wall_s"], new["wall_s"]),
            "training_s_per_call": _ratio(base["training_s_per_call"], new["training_s_per_call"]),
            "phases_s": {k: _ratio(base["phases_s"][k], new["phases_s"][k]) for k in PHASES},
        }
        summ["raw"] = raw[task]
        report[task] = summ
    if not args.skip_sweep:
        s = {name: {"wall_s": min(x["wall_s"] for x in sweeps[name]),
                    "runs_per_minute": max(x["runs_per_minute"] for x in sweeps[name]),
                    "runs": sweeps[name][0]["runs"]} for name in versions}
        s["ratio_new_over_base_runs_per_minute"] = round(s["new"]["runs_per_minute"] / s["base"]["runs_per_minute"], 2)
        s["seeds"], s["workers"], s["raw"] = args.sweep_seeds, args.workers, sweeps
        report["sweep_nav2d"] = s
    report["load_after"] = _load()
    report["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    Path(args.json).write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items() if k not in tasks + ["sweep_nav2d"]}, indent=1))
    for task in tasks:
        r = report[task]
        print(f"{task}: wall new {r['new']['wall_s']} base {r['base']['wall_s']} ratio {r['ratio_base_over_new']}")
    if "sweep_nav2d" in report:
        print("sweep:", {k: v for k, v in report["sweep_nav2d"].items() if k != "raw"})


if __name__ == "__main__":
    main()
