"""The task-file suite (``memgps.experiments.task_suite``, issue 25): every
file of ``examples/task_suite/`` and the Reacher cue task, trained with the
task-file defaults (no ``[training]`` table), memory and the feedforward
control, on seeds 100-104 (``--split eval``, the default) or 0-4
(``--split tune``, where settings may be chosen).

Usage::

    python benchmarks/task_suite.py --json OUT.json [--tasks pusher_reach puck_goals ...]
        [--split eval|tune] [--seeds 105-109] [--methods memory feedforward] [--algorithm mdgps|badmm]
        [--workers 2] [--backend local|ray]
        [--runs DIR] [--set KEY=VALUE ...] [--markdown docs/results.md]
    python benchmarks/task_suite.py --json OUT.json --from-json --markdown docs/results.md

The JSON holds per case (``FILE/METHOD``) the all-success and stable rates
and per run the conditions succeeding at every iteration; run folders go to
``--runs`` and are reused when complete, so an interrupted benchmark resumes.
``--methods`` names roles: the memory policy and the feedforward control,
trained by ``--algorithm`` (default mdgps, the task files' recommended
method: ``mdgps`` and ``mdgps_feedforward``; badmm: ``memory`` and
``feedforward``). ``--set`` layers settings above the task-file defaults for every run (a
setting to try, on tuning seeds: e.g. ``--split tune --seeds 50-69 --methods
memory --set badmm.max_policy_weight=0.05``); the report records them under
``settings``. ``--markdown`` rewrites the generated block of docs/results.md
(between its ``task-suite:begin`` and ``task-suite:end`` markers).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from memgps.errors import ConfigError
from memgps.experiments.robustness import ALGORITHMS, benchmark_report, write_results_section
from memgps.experiments.task_suite import (
    ALGORITHM, CHECKING, METHODS, SECTION_BEGIN, SECTION_END, SPLITS, SUITE, render_markdown, suite_jobs, train_suite, verdict,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robustness import add_set_argument, parse_set  # noqa: E402  (the robustness benchmark's --set)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="output file (input with --from-json)")
    parser.add_argument("--from-json", action="store_true", help="do not run: read --json and only print/render it")
    parser.add_argument("--markdown", help="write the report into the generated block of this file (docs/results.md)")
    parser.add_argument("--tasks", nargs="+", choices=[*SUITE, *CHECKING], default=None)
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--algorithm", choices=sorted(ALGORITHMS), default=ALGORITHM,
                        help=f"what trains the two roles (default {ALGORITHM})")
    parser.add_argument("--split", choices=sorted(SPLITS), default="eval")
    parser.add_argument("--seeds", help="override the split's seeds, e.g. 105-109 (memgps sweep syntax)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--runs", default="runs/task_suite", help="folder of the run folders")
    add_set_argument(parser)
    args = parser.parse_args()
    if args.from_json:
        with open(args.json) as f:
            report = json.load(f)
    else:
        from memgps.experiments.sweep import parse_seeds

        seeds = parse_seeds(args.seeds) if args.seeds else list(SPLITS[args.split])
        overrides = parse_set(args.set)
        try:  # bad settings stop here, with the setting named, before any run starts
            jobs = suite_jobs(args.tasks, args.split, args.runs, args.methods, seeds, overrides, args.algorithm)
        except ConfigError as exc:
            raise SystemExit(f"--set: {exc}") from exc
        start = time.perf_counter()
        cases = train_suite(jobs, workers=args.workers, backend=args.backend)
        contiguous = seeds == list(range(min(seeds), max(seeds) + 1))
        report = benchmark_report(cases, time.perf_counter() - start, split=args.split,
                                  seeds=f"{min(seeds)}-{max(seeds)}" if contiguous else seeds,
                                  workers=args.workers, backend=args.backend, settings=overrides,
                                  algorithm=args.algorithm)
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    if args.markdown:
        write_results_section(args.markdown, render_markdown(report), SECTION_BEGIN, SECTION_END, "task-suite")
    for case, summary in report["cases"].items():
        met = "met" if verdict(case, summary) else "NOT MET"
        print(f"{case:28s} all_success {summary['all_success_rate']:.2f}  stable {summary['stable_rate']:.2f}  "
              f"bar {met if report['split'] == 'eval' else '-'}")
        for run in summary["per_run"]:
            print(f"    seed {run['seed']:4d} " + "".join(map(str, run["success_per_iteration"])))


if __name__ == "__main__":
    main()
