"""Wall time of a cubby memory run with the task's default settings (issue 10).

Trains ``memgps train --task cubby --method memory`` (20 iterations x 4
conditions x 5 samples, the defaults) for each ``--seeds`` one after the
other, in this process, and reports each run's wall time, its success per
condition and whether every condition succeeded at each of the last 3
iterations. The issue's bar is at most 10 minutes per run on 2 cores.

Usage::

    python benchmarks/cubby.py [--seeds 0] [--method memory] [--runs DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from memgps.experiments import runner
from memgps.experiments.config import resolve
from memgps.experiments.sweep import parse_seeds

BAR_S = 600.0
"""The issue's bar: a memory run takes at most 10 minutes on 2 cores."""


def time_run(method: str, seed: int, out_dir: Path) -> dict:
    """Train one cubby run into ``out_dir`` and return its figures."""
    config = resolve({"task": "cubby", "method": method, "seed": seed})
    start = time.perf_counter()
    results = runner.train(config, out_dir, progress=False, plots=False)
    wall = time.perf_counter() - start
    last3 = [row["success"] for row in results["iterations"][-3:]]
    return {
        "method": method,
        "seed": seed,
        "wall_s": round(wall, 1),
        "iterations": len(results["iterations"]),
        "samples": results["iterations"][-1]["samples"],
        "final_distance": [round(d, 4) for d in results["final"]["distance"]],
        "success": results["final"]["success"],
        "stable": all(all(s) for s in last3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="0", help="e.g. 0 or 0-4 (memgps sweep syntax)")
    parser.add_argument("--method", default="memory")
    parser.add_argument("--runs", help="folder for the run folders (default: a temporary one, deleted)")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.runs) if args.runs else Path(tmp)
        for seed in parse_seeds(args.seeds):
            row = time_run(args.method, seed, base / f"cubby-{args.method}-seed{seed}")
            rows.append(row)
            mark = "stable" if row["stable"] else ("final" if all(row["success"]) else "FAIL")
            verdict = "within" if row["wall_s"] <= BAR_S else "OVER"
            print(
                f"cubby {args.method} seed {seed}: {row['wall_s']:.1f} s ({verdict} the {BAR_S:.0f} s bar), "
                f"{row['samples']} samples, final distances {row['final_distance']}, {mark}"
            )
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus = os.cpu_count()
    report = {
        "machine": platform.platform(),
        "cpus": cpus,
        "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "bar_s": BAR_S,
        "runs": rows,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
