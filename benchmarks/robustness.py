"""The robustness protocol (``memgps.experiments.robustness``): success rates
on seeds and condition sets that were never used for tuning (issue 7).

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
| ``cubby_memory`` | cubby memory, the cue design's 4 conditions (not run by default) | seeds 100-104 | seeds 0-4 |
| ``cubby_memory_random`` | cubby memory, the cubby moved by up to 3 cm across the approach (not run by default) | sets 100-104 | sets 0-4 |
| ``cubby_feedforward`` | cubby feedforward (the control; not run by default) | seeds 100-104 | seeds 0-4 |
| ``cubby_touch_memory`` | cubby memory, the touch design (``cue = false``; not run by default) | seeds 100-109 | seeds 0-9 |
| ``cubby_touch_feedforward`` | cubby feedforward, the touch design (the control; not run by default) | seeds 100-109 | seeds 0-9 |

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
        [--split eval|tune] [--algorithm badmm|mdgps] [--workers 2] [--backend local|ray] [--runs DIR]
        [--set policy.train_iterations=1000 ...] [--markdown docs/results.md]
    python benchmarks/robustness.py --json OUT.json --from-json --markdown docs/results.md
    python benchmarks/robustness.py --compare BADMM=a.json MDGPS=b.json --markdown docs/results.md

``--markdown`` rewrites the generated block of docs/results.md (between its
``robustness:begin`` and ``robustness:end`` markers) from the report.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib

from memgps.experiments.robustness import (
    CASES,
    COMPARISON_BEGIN,
    COMPARISON_END,
    DEFAULT_CASES,
    benchmark_report,
    render_comparison,
    render_markdown,
    run_cases,
    write_results_section,
)
from memgps.settings import merge


def parse_set(items: list[str]) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (values are TOML)."""
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not key or not sep:
            raise SystemExit(f"--set expects KEY=VALUE; got {item!r}")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise SystemExit(f"--set {item!r}: the value is not TOML ({exc})") from exc
        layer: dict = value
        for part in reversed(key.split(".")):
            layer = {part: layer}
        out = merge(out, layer, whole=())  # one layer: items under task_options merge too
    return out


def add_set_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--set KEY=VALUE ...`` option of the benchmarks (read with
    :func:`parse_set`): repeatable, every occurrence kept."""
    parser.add_argument(
        "--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
        help="extra settings for every run (TOML values); repeat --set or give several after one",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="output file (input with --from-json)")
    parser.add_argument("--compare", nargs="+", metavar="LABEL=JSON",
                        help="do not run: a table of several reports of the same cases side by side "
                        "(e.g. BADMM=a.json MDGPS=b.json), into --markdown's algorithms block")
    parser.add_argument("--from-json", action="store_true", help="do not run: read --json and only print/render it")
    parser.add_argument("--markdown", help="write the report into the generated block of this file (docs/results.md)")
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=DEFAULT_CASES)
    parser.add_argument("--split", choices=["eval", "tune"], default="eval")
    parser.add_argument("--algorithm", choices=["badmm", "mdgps"], default="badmm",
                        help="the GPS variant the cases run (mdgps: mirror-descent GPS, the same policies)")
    parser.add_argument("--seeds", help="override the cases' seeds, e.g. 100-104 (memgps sweep syntax)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--backend", choices=["local", "ray"], default="local")
    parser.add_argument("--runs", default="runs/robustness", help="folder of the run folders")
    add_set_argument(parser)
    return parser


def main() -> None:
    args = build_parser().parse_args()

    from memgps.experiments.sweep import parse_seeds

    if args.compare:
        reports = {}
        for item in args.compare:
            label, sep, path = item.partition("=")
            if not sep:
                raise SystemExit(f"--compare expects LABEL=JSON; got {item!r}")
            with open(path) as f:
                reports[label] = json.load(f)
        table = render_comparison(reports)
        if args.markdown:
            write_results_section(args.markdown, table, COMPARISON_BEGIN, COMPARISON_END, "algorithms")
        print(table)
        return
    if not args.json:
        raise SystemExit("--json is required (the report to write, or to read with --from-json)")
    if args.from_json:
        with open(args.json) as f:
            report = json.load(f)
    else:
        overrides = parse_set(args.set)
        seeds = parse_seeds(args.seeds) if args.seeds else None
        start = time.perf_counter()
        cases = run_cases(args.cases, args.split, args.runs, overrides, seeds, workers=args.workers,
                          backend=args.backend, algorithm=args.algorithm)
        report = benchmark_report(cases, time.perf_counter() - start, split=args.split, algorithm=args.algorithm,
                                  settings=overrides, workers=args.workers, backend=args.backend)
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    if args.markdown:
        write_results_section(args.markdown, render_markdown(report))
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
