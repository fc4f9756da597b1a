"""Rollouts per second of the peg_sort task.

Each rollout is one episode, ``T = 100`` control steps of 5 RK4 physics steps,
under random Gaussian torques (``std = scale * PR2_GAINS``, clipped to the torque
limits). Three ways of stepping are timed for each batch size ``B``:

* ``rollout``: :func:`memgps.tasks.base.rollout` on the peg_sort task -- what the
  algorithms pay (batched physics + state, observation, Jacobian extras, the
  controller call, the recording);
* ``physics``: the bare :class:`mujoco.batch.Batch` stepping loop (5 substeps per
  call, positions refreshed), i.e. the floor under ``rollout``;
* ``mjdata``: one plain :class:`mujoco.MjData` stepped copy after copy, the
  sequential baseline.

Usage::

    python benchmarks/bench_peg_rollouts.py [--batch-sizes 10 100] [--threads 1 2]
                                            [--repeats 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import mujoco
import mujoco.batch
import numpy as np

from memgps.tasks.base import rollout
from memgps.tasks.arm import PR2_GAINS, SUBSTEPS
from memgps.tasks.mujoco_physics import default_nthread
from memgps.tasks.mujoco_task import MujocoTask
from memgps.tasks.peg_sort import spec as peg_sort_spec


def time_round_robin(cases: dict[str, Callable[[], None]], repeats: int) -> dict[str, list[float]]:
    """Seconds per call of each case, the cases interleaved within each repeat,
    so that a slow spell of a shared machine hits all of them alike."""
    for fn in cases.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def rollout_case(B: int, nthread: int, scale: float) -> Callable[[], None]:
    """:func:`rollout` as the algorithms call it (a fresh system per call)."""
    task = MujocoTask(peg_sort_spec(), nthread=nthread)
    rng = np.random.default_rng(0)
    conditions = np.arange(B) % task.num_conditions  # 2 conditions x B/2 samples
    std = scale * PR2_GAINS

    def act(t: int, x: np.ndarray, o: np.ndarray) -> np.ndarray:
        return std * rng.standard_normal((B, task.action_dim))

    def run() -> None:
        rollout(task, conditions, act)

    return run


def physics_case(task: MujocoTask, B: int, nthread: int, scale: float) -> Callable[[], None]:
    """The bare batch stepping loop."""
    model = task.model
    batch = mujoco.batch.Batch(model, B, nthread=nthread)
    ctrl = batch.bind("ctrl")
    batch.bind("site_xpos")
    rng = np.random.default_rng(0)
    U = np.clip(scale * PR2_GAINS * rng.standard_normal((task.horizon, B, 7)), task.action_low, task.action_high)

    def run() -> None:
        batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
        batch.qpos[:] = task.initial_qpos[0]
        batch.forward(stage=mujoco.mjtStage.mjSTAGE_POS)
        for t in range(task.horizon - 1):
            ctrl[:] = U[t]
            batch.step(nstep=SUBSTEPS, stage=mujoco.mjtStage.mjSTAGE_POS)

    return run


def mjdata_case(task: MujocoTask, B: int, scale: float) -> Callable[[], None]:
    """One plain MjData, copy after copy."""
    model = task.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    U = np.clip(scale * PR2_GAINS * rng.standard_normal((B, task.horizon, 7)), task.action_low, task.action_high)

    def run() -> None:
        for b in range(B):
            mujoco.mj_resetData(model, data)
            data.qpos[:] = task.initial_qpos[0]
            for t in range(task.horizon - 1):
                data.ctrl[:] = U[b, t]
                mujoco.mj_step(model, data, nstep=SUBSTEPS)
                mujoco.mj_kinematics(model, data)

    return run


def calibrate(task: MujocoTask, n: int = 3000) -> float:
    """Microseconds per plain mj_step (RK4, no contact) right now: this machine's
    speed, to compare runs (shared or virtual CPUs drift by 1.5x and more)."""
    data = mujoco.MjData(task.model)
    data.qpos[:] = task.initial_qpos[0]
    mujoco.mj_step(task.model, data, nstep=100)
    t0 = time.perf_counter()
    mujoco.mj_step(task.model, data, nstep=n)
    return (time.perf_counter() - t0) / n * 1e6


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[10, 100])
    parser.add_argument("--threads", type=int, nargs="+", default=None, help="nthread values (default: 1 and 2)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--torque-scale", type=float, default=1.0, help="torque std in units of PR2_GAINS")
    parser.add_argument("--json", metavar="OUT", default=None, help="also write the results to OUT")
    args = parser.parse_args(argv)
    threads = args.threads or [1, 2]

    task = MujocoTask(peg_sort_spec())
    rows = []
    print(f"peg_sort: T={task.horizon}, {SUBSTEPS} RK4 substeps/step, torques ~ N(0, ({args.torque_scale} PR2_GAINS)^2)")
    step_us = calibrate(task)
    print(f"mujoco {mujoco.__version__}, {os.cpu_count()} CPUs, best / median of {args.repeats} (round-robin)")
    print(f"calibration: {step_us:.1f} us per plain mj_step (rerun if it differs a lot between runs)")
    print(f"{'B':>5} {'method':>8} {'nthread':>7} {'rollouts/s (best)':>18} {'(median)':>9} {'ms/batch':>9}")
    for B in args.batch_sizes:
        cases: dict[tuple[str, int], Callable[[], None]] = {}
        for n in threads:
            cases[("rollout", n)] = rollout_case(B, n, args.torque_scale)
        for n in threads:
            cases[("physics", n)] = physics_case(task, B, n, args.torque_scale)
        cases[("mjdata", 1)] = mjdata_case(task, B, args.torque_scale)
        times = time_round_robin(cases, args.repeats)
        for (method, n), ts in times.items():
            best, med = min(ts), statistics.median(ts)
            row = {
                "batch_size": B,
                "method": method,
                "nthread": n,
                "rollouts_per_s": B / best,
                "rollouts_per_s_median": B / med,
                "seconds_per_batch": best,
                "is_default_nthread": method == "rollout" and n == default_nthread(B),
            }
            rows.append(row)
            mark = " *" if row["is_default_nthread"] else ""
            print(f"{B:5d} {method:>8} {n:7d} {B / best:18.1f} {B / med:9.1f} {best * 1e3:9.1f}{mark}")
    print("* = the task's default nthread for this batch size")
    step_us_after = calibrate(task)
    print(f"calibration after: {step_us_after:.1f} us per plain mj_step")
    result = {
        "task": "peg_sort",
        "horizon": task.horizon,
        "substeps": SUBSTEPS,
        "torque_scale": args.torque_scale,
        "mujoco": mujoco.__version__,
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "repeats": args.repeats,
        "mj_step_us_before": step_us,
        "mj_step_us_after": step_us_after,
        "results": rows,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
