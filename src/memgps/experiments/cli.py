"""The ``memgps`` command line.

::

    memgps train --task nav2d --method memory --seed 0          # one run
    memgps sweep --task nav2d --methods memory feedforward --seeds 0-4
    memgps reproduce --quick                                     # the paper's comparison, small
    memgps plot runs/nav2d-memory-seed0                          # redraw plots
    memgps diagnose runs/nav2d-memory-seed0                      # why a condition fails, what to try
    memgps config --task peg_sort --method memory                # the settings a run would use
    memgps tasks                                                 # what can be trained
    memgps methods                                               # how it can be trained
    memgps train --task-file examples/reacher_cue.toml           # a task declared in a TOML file
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any

from memgps.errors import RunFolderError
from memgps.algorithms.registry import METHODS
from memgps.experiments.config import ConfigError, resolve
from memgps.experiments.run_folder import RESULTS_FILE
from memgps.experiments.signals import exit_code, interrupt_behind, signals_interrupt, stops_held
from memgps.tasks.registry import FILE_TASK




def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    task_file = getattr(args, "task_file", None)
    if task_file is not None:
        if getattr(args, "task", None) not in (None, FILE_TASK):
            raise ConfigError(f"give --task or --task-file, not both (--task {args.task} --task-file {task_file})")
        path = Path(task_file).expanduser()
        if not path.is_file():
            what = "a folder, not a file" if path.is_dir() else "not a regular file" if path.exists() else "no such file"
            raise ConfigError(f"--task-file {task_file!r}: {what}")
        _check_config_has_no_task_options(getattr(args, "config", None))
        out["task"] = FILE_TASK
        out["task_options"] = {"file": str(path.resolve())}
    elif getattr(args, "task", None) is not None:
        out["task"] = args.task
    if getattr(args, "method", None) is not None:
        out["method"] = args.method
    if getattr(args, "seed", None) is not None:
        out["seed"] = args.seed
    if getattr(args, "iterations", None) is not None:
        out["iterations"] = args.iterations
    if getattr(args, "samples", None) is not None:
        out["sampling"] = {"samples_per_condition": args.samples}
    if getattr(args, "policy", None) is not None:
        out["rwr"] = {"policy": args.policy}
    if getattr(args, "train_conditions", None) is not None:
        out["train_conditions"] = args.train_conditions
    return out


def _check_config_has_no_task_options(config_file: str | None) -> None:
    """``--task-file`` gives the whole ``task_options`` (``{file = ...}``); a
    ``--config`` file's ``[task_options]`` would be dropped without a word."""
    if config_file is None:
        return
    from memgps.settings import read_toml

    options = read_toml(config_file, "config file").get("task_options")
    if options is not None:
        keys = ", ".join(options) if isinstance(options, dict) else repr(options)
        raise ConfigError(f"--task-file replaces the task_options of --config {config_file!r} ({keys}); "
                          "remove [task_options] from that file, or name the task file there as task_options.file")


def _check_policy_flag(args: argparse.Namespace, config) -> None:
    """``--policy`` chooses RWR's policy; with any other method it would be silently ignored."""
    if getattr(args, "policy", None) is not None and config.method != "rwr":
        raise ConfigError(f"--policy applies to --method rwr only (its linear or mlp policy); the method is {config.method!r}")


def _task_label(config) -> str:
    """The task's name in folder names: a task file's stem, else the task."""
    file = config.task_options.get("file") if config.task == FILE_TASK else None
    return Path(file).stem if file else config.task


def _default_out(task: str, method: str, seed: int) -> Path:
    from memgps.experiments.run_folder import RunFolder

    base = Path("runs") / f"{task}-{method}-seed{seed}"
    path, k = base, 1
    while RunFolder(path).holds_run():
        path = base.with_name(f"{base.name}-{k}")
        k += 1
    return path


def _resume_conflicts(args: argparse.Namespace) -> list[str]:
    """Flags that make no sense with ``--resume`` (the run keeps its own config)."""
    flags = {"--task": args.task, "--task-file": args.task_file, "--method": args.method, "--seed": args.seed, "--iterations": args.iterations,
             "--samples": args.samples, "--config": args.config, "--out": args.out, "--overwrite": args.overwrite,
             "--policy": args.policy, "--train-conditions": args.train_conditions}
    return [flag for flag, value in flags.items() if value not in (None, False)]


def cmd_train(args: argparse.Namespace) -> int:
    with stops_held():  # a Ctrl-C during the imports of mujoco and torch lands after them
        from memgps.experiments import runner

    if args.resume is not None:
        conflicts = _resume_conflicts(args)
        if conflicts:
            print(f"error: --resume continues a run with its own config.toml; drop {', '.join(conflicts)}", file=sys.stderr)
            return 2
        out = Path(args.resume)
        config = runner.load_run_config(out)
        if _is_complete(out, config):
            print(f"memgps: {out} is complete ({config.iterations} iterations); nothing to resume")
            return 0
        mode = "resume"
    else:
        config = resolve(_overrides(args), args.config)
        _check_policy_flag(args, config)
        out = Path(args.out) if args.out else _default_out(_task_label(config), config.method, config.seed)
        mode = "overwrite" if args.overwrite else "new"
    verb = "resuming" if mode == "resume" else "training"
    run = None
    try:
        with runner.open_run(config, out, mode=mode, progress=not args.no_progress, plots=not args.no_plots) as run:
            print(f"memgps: {verb} {config.task}/{config.method} seed {config.seed} for {config.iterations} "
                  f"iterations -> {out}", flush=True)
            results = run.run()
    except KeyboardInterrupt as exc:
        print(f"\n{_stopped(out, run, config)}", file=sys.stderr)
        return exit_code(exc)
    except (RunFolderError, ConfigError):
        raise  # one line from main: the folder, or a setting, is wrong
    except Exception as exc:
        if run is None or os.environ.get("MEMGPS_DEBUG"):
            raise
        print(f"error: the run failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        print(_where_results_are(out, run, config), file=sys.stderr)
        return 1
    final = results["final"]
    print(
        "final distance per condition: "
        + " ".join(f"{d:.4f}" for d in final["distance"])
        + f"  (success {sum(final['success'])}/{len(final['success'])}, {results['wall_s']:.1f} s)"
    )
    if "generalization" in results:
        from memgps.experiments.generalization import format_report

        print(format_report({**results["generalization"], "task": config.task}))
    print(f"results: {out / RESULTS_FILE}")
    if not args.no_plots:
        print(f"plots: {out / 'distance_vs_samples.png'}, {out / 'cost_vs_samples.png'}, {out / 'trajectories.png'}")
    if not final["all_success"]:
        _print_diagnosis(run)
    return 0


def _print_diagnosis(run) -> None:
    """After a run that failed a condition: why, and what to try (``memgps diagnose``).
    The run is saved whatever happens here, so a diagnosis that fails says so and
    the command still succeeds."""
    from memgps.experiments.diagnose import diagnose_finished_run

    try:
        report = diagnose_finished_run(run)
    except Exception as exc:  # noqa: BLE001
        if os.environ.get("MEMGPS_DEBUG"):
            raise
        print(f"(no diagnosis: {type(exc).__name__}: {exc}; try memgps diagnose {run.folder.path})", file=sys.stderr)
        return
    print()
    print(report.text(), flush=True)


def _is_complete(out: Path, config) -> bool:
    from memgps.experiments.runner import load_results

    if not (out / RESULTS_FILE).is_file():
        return False
    results = load_results(out)
    return results.get("status") == "complete" and len(results["iterations"]) >= config.iterations


def _stopped(out: Path, run, config) -> str:
    """What a stopped ``memgps train`` left behind, in one line."""
    if run is None:
        return "interrupted before the run started; nothing was written"
    return "interrupted: " + _where_results_are(out, run, config)


def _where_results_are(out: Path, run, config) -> str:
    if run.restored:
        return f"the run stopped before its first iteration finished; the run it was replacing is back in {out}"
    if run.cleared:
        return (f"the run stopped before its first iteration finished and kept nothing in {out}; "
                "the same command starts it again")
    done = run.saved_iterations
    if done == 0:
        status = run.results.get("status")
        return (f"the run stopped before its first iteration finished ({out / RESULTS_FILE} marks it {status!r}); "
                f"start it again with: memgps train --resume {out}")
    return (
        f"{done} of {config.iterations} iterations are in {out / RESULTS_FILE}; "
        f"continue with: memgps train --resume {out}"
    )


def cmd_plot(args: argparse.Namespace) -> int:
    from memgps.experiments.plots import plot_run

    for path in plot_run(args.run_dir):  # errors (a damaged results.json, no iteration) name the file
        print(path)
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from memgps.experiments.diagnose import diagnose

    report = diagnose(args.run_dir)  # a bad folder is a one-line error naming it (rc 2)
    print(report.text())
    if args.json:
        from memgps.core.state import write_atomic
        from memgps.experiments.run_folder import strict_json

        write_atomic(args.json, strict_json(report.to_dict()))
        print(f"report: {args.json}")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from memgps.tasks.registry import TASKS

    for spec in TASKS.values():
        print(f"{spec.name:10s} {spec.description}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from memgps.experiments.generalization import evaluate_run, format_report, plot_generalization

    report = evaluate_run(args.run_dir, conditions=args.conditions, seed=args.seed)
    print(format_report(report))
    picture = Path(args.plot) if args.plot else Path(args.run_dir) / "generalization.png"
    print(f"picture: {plot_generalization(report, picture)}")
    if args.json:
        from memgps.core.state import write_atomic
        from memgps.experiments.run_folder import strict_json

        write_atomic(args.json, strict_json(report))
        print(f"report: {args.json}")
    return 0


def _integer_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum`` (argparse names the flag in its one-line error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}; got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}; got {value}")
        return value

    return parse


def cmd_methods(args: argparse.Namespace) -> int:
    width = max(len(name) for name in METHODS)
    for method in METHODS.values():
        print(f"{method.name:{width}s}  {method.description}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from memgps.experiments.sweep import default_sweep_methods, parse_seeds, run_sweep, sweep_task

    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        print(f"error: --seeds: {exc}", file=sys.stderr)
        return 2
    overrides = _overrides(args)
    task = sweep_task(overrides.get("task", args.task), overrides, args.config)
    label = Path(overrides["task_options"]["file"]).stem if args.task_file else task
    out = Path(args.out or f"runs/sweep-{label}")
    summary = run_sweep(
        task=task,
        methods=list(dict.fromkeys(args.methods or default_sweep_methods(task))),  # a method named twice runs once
        seeds=seeds,
        out_dir=out,
        overrides=overrides,
        config_file=args.config,
        workers=args.workers,
        backend=args.backend,
        random_conditions=args.random_conditions,
        condition_seed=args.condition_seed,
    )
    from memgps.experiments.sweep import format_summary

    print(format_summary(summary))
    print(f"summary: {out / 'summary.json'}, {out / 'summary.md'}, {out / 'comparison.png'}")
    return 0 if all(r["status"] == "complete" for r in summary) else 1


def cmd_reproduce(args: argparse.Namespace) -> int:
    from memgps.experiments.reproduce import QUICK_SEEDS, QUICK_TASKS, format_summary, report, run_reproduction, variants_named
    from memgps.experiments.sweep import parse_seeds
    from memgps.tasks.registry import get_task_entry, reproduction_tasks

    out = Path(args.out or ("runs/reproduce-quick" if args.quick else "runs/reproduce"))
    if args.report_only:
        summary = report(out, plots=not args.no_plots)
    else:
        try:
            seeds = parse_seeds(args.seeds) if args.seeds else list(QUICK_SEEDS if args.quick else range(5))
        except ValueError as exc:
            print(f"error: --seeds: {exc}", file=sys.stderr)
            return 2
        tasks = args.tasks or list(QUICK_TASKS if args.quick else reproduction_tasks())
        for task in tasks:
            get_task_entry(task)  # an unknown task is an error naming it, before anything runs
        summary = run_reproduction(
            tasks=tasks,
            variants=variants_named(args.methods),
            seeds=seeds,
            out_dir=out,
            overrides={"iterations": args.iterations} if args.iterations else None,
            config_file=args.config,
            workers=args.workers,
            backend=args.backend,
            plots=not args.no_plots,
        )
    print(format_summary(summary))
    figures = [] if args.no_plots else [out / "results_figure.png", out / "traces.png"]
    print("results: " + ", ".join(str(p) for p in [*figures, out / "summary.md", out / "summary.json"]))
    return 0 if not (summary.get("failed_runs") or summary.get("missing_runs")) else 1


def cmd_config(args: argparse.Namespace) -> int:
    from memgps.experiments.config import config_toml, describe_settings

    if args.describe:
        print(describe_settings())
        return 0
    config = resolve(_overrides(args), args.config)
    _check_policy_flag(args, config)
    print(config_toml(config), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="memgps", description="Guided policy search with memory states.")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--iterations", type=int, help="outer iterations (default: the task's)")
        p.add_argument("--train-conditions", type=int, default=None, metavar="K",
                       help="train on K conditions drawn from the task's distribution with the run's seed (train_conditions)")
        p.add_argument("--samples", type=int, help="samples per condition per iteration (default 5)")
        p.add_argument("--config", help="TOML file of settings (see docs/configuration.md)")
        p.add_argument(
            "--policy", choices=["linear", "mlp"], default=None,
            help="RWR's policy (rwr.policy): linear-Gaussian (default) or the Gaussian MLP",
        )

    task_help = "task name (memgps tasks lists them; default: the --config file's task, else nav2d)"
    file_help = "a task declared in a TOML file (see memgps.tasks.mujoco_task, examples/*.toml); instead of --task"
    train = sub.add_parser("train", help="train one method on one task")
    train.add_argument("--task", default=None, help=task_help)
    train.add_argument("--task-file", default=None, metavar="FILE", help=file_help)
    train.add_argument("--method", choices=list(METHODS), default=None,
                       help="default: the task's (memory, the paper's BADMM; mdgps for peg_region and a --task-file)")
    train.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    train.add_argument("--out", help="run folder (default runs/TASK-METHOD-seedN)")
    train.add_argument(
        "--overwrite", action="store_true",
        help="replace the run in --out (it is deleted once the new run has finished its first iteration)",
    )
    train.add_argument(
        "--resume", metavar="DIR", default=None,
        help="continue the stopped (interrupted, killed or failed) run in DIR from its last finished iteration",
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument("--no-plots", action="store_true", help="do not draw the plots")
    common(train)
    train.set_defaults(func=cmd_train)

    sweep = sub.add_parser("sweep", help="train several methods and seeds, in parallel, and compare")
    sweep.add_argument("--task", default=None, help=task_help)
    sweep.add_argument("--task-file", default=None, metavar="FILE", help=file_help)
    sweep.add_argument("--methods", nargs="+", choices=list(METHODS), default=None,
                       help="default: the task's method and its feedforward control (memory feedforward; "
                            "mdgps mdgps_feedforward for a --task-file)")
    sweep.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,7")
    sweep.add_argument("--workers", type=_integer_at_least(1), default=2, help="parallel runs (local backend)")
    sweep.add_argument("--backend", choices=["local", "ray"], default="local", help="process pool or Ray")
    sweep.add_argument("--out", help="sweep folder (default runs/sweep-TASK)")
    sweep.add_argument(
        "--random-conditions", type=_integer_at_least(0), default=0, metavar="K",
        help="run on K random condition sets instead of the task's (nav2d: 4 starts 0.5-1.5 from a random target; "
        "peg_sort: both holes moved by up to 5 cm; cubby: the cubby moved across the approach by up to 3 cm), every method and seed on each",
    )
    sweep.add_argument(
        "--condition-seed", type=_integer_at_least(0), default=100,
        help="condition set k is drawn from seed CONDITION_SEED + k (default 100)",
    )
    common(sweep)
    sweep.set_defaults(func=cmd_sweep)

    rep = sub.add_parser(
        "reproduce", help="the paper's comparison: tasks x methods x seeds, its results figure and summary"
    )
    rep.add_argument("--quick", action="store_true", help="nav2d only, seeds 0-1 (about 10 minutes on 2 cores)")
    rep.add_argument("--tasks", nargs="+", default=None,
                     help="default: every registered paper task (memgps tasks); --quick: nav2d")
    rep.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                     help="some of memory feedforward lstm hybrid rwr-5 rwr-25 (default: all)")
    rep.add_argument("--seeds", default=None, help="e.g. 0-4 (default), or 0,2,7; --quick: 0-1")
    rep.add_argument("--iterations", type=int, help="outer iterations of every run (default: each task's and method's)")
    rep.add_argument("--config", help="TOML file of settings applied to every run (below the methods' own)")
    rep.add_argument("--workers", type=_integer_at_least(1), default=2, help="parallel runs (local backend)")
    rep.add_argument("--backend", choices=["local", "ray"], default="local", help="process pool or Ray")
    rep.add_argument("--out", help="folder (default runs/reproduce, --quick: runs/reproduce-quick)")
    rep.add_argument("--report-only", action="store_true",
                     help="train nothing: redraw the figures and summaries from the run folders in --out")
    rep.add_argument("--no-plots", action="store_true",
                     help="write the summaries only, not results_figure.png and traces.png (a figure drawn before stays)")
    rep.set_defaults(func=cmd_reproduce)

    ev = sub.add_parser("evaluate", help="a run's policy on conditions drawn from its task's distribution, never trained on")
    ev.add_argument("run_dir")
    ev.add_argument("--conditions", type=int, default=200, help="unseen conditions to draw (default 200)")
    ev.add_argument("--seed", type=int, default=0, help="the draw's seed (default 0; a stream of its own, never the training draws')")
    ev.add_argument("--json", default=None, metavar="OUT", help="write the report (rates, interval, distances, coordinates) to OUT")
    ev.add_argument("--plot", default=None, metavar="PNG", help="the picture of success over the condition space (default RUN/generalization.png)")
    ev.set_defaults(func=cmd_evaluate)

    diag = sub.add_parser("diagnose", help="why a run fails a condition (teachers, imitation, memory, task) and what to try")
    diag.add_argument("run_dir")
    diag.add_argument("--json", default=None, metavar="OUT", help="also write the diagnosis (findings, numbers, suggestions) to OUT")
    diag.set_defaults(func=cmd_diagnose)

    plot = sub.add_parser("plot", help="redraw the plots of a run folder")
    plot.add_argument("run_dir")
    plot.set_defaults(func=cmd_plot)

    config = sub.add_parser("config", help="print the resolved configuration of a run as TOML")
    config.add_argument("--task", default=None, help=task_help)
    config.add_argument("--task-file", default=None, metavar="FILE", help=file_help)
    config.add_argument("--method", choices=list(METHODS), default=None)
    config.add_argument("--seed", type=int, default=None)
    config.add_argument("--describe", action="store_true", help="print the reference of every setting (markdown)")
    common(config)
    config.set_defaults(func=cmd_config)

    tasks = sub.add_parser("tasks", help="list the registered tasks")
    tasks.set_defaults(func=cmd_tasks)
    methods = sub.add_parser("methods", help="list the registered training methods")
    methods.set_defaults(func=cmd_methods)
    return parser


def main(argv: list[str] | None = None) -> int:
    import memgps

    try:
        if memgps._SIGINT_DEFERRED:  # a Ctrl-C during start-up is raised here, inside the handler
            memgps._SIGINT_DEFERRED = False
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        with signals_interrupt():
            args = build_parser().parse_args(argv)
            return int(args.func(args) or 0)
    except (ConfigError, RunFolderError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Exception) as exc:
        # A stop before or after a run (a run's own is handled in cmd_train),
        # or an error raised from one (an ImportError from a Ctrl-C during an import).
        stop = interrupt_behind(exc)
        if stop is None:
            raise
        print("\ninterrupted", file=sys.stderr)
        return exit_code(stop)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
