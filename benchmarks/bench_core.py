"""Speed of the numeric core at the paper's peg-task size with memory.

Problem: augmented ``dX = 33`` (26 physical + 7 memory), ``dU = 14`` (7 + 7),
``T = 100``, ``N = 5`` samples per condition, ``M = 2`` and ``M = 4``
conditions; dynamics GMM prior with at most 20 clusters, 40 points per
cluster and 20 trajectories of history (the buffer is full before timing).
The samples are real peg-sort rollouts (MuJoCo) of noisy initial teachers,
generated once before timing; the memory part is a random walk. The policy
of the BADMM linearization is a fixed random tanh network in NumPy (the
neural network's training is not part of this benchmark).

Timed (median of ``--repeats`` runs after a warm-up; each run consumes a fresh
batch of samples, so the GMMs warm-start as in training):

* ``dynamics_s``: prior update + fit of every condition's dynamics;
* ``trajopt_per_condition_s``: one KL-constrained LQR step, all conditions
  solved together, divided by ``M`` (with the backward passes used);
* ``trajopt_iteration_s``: one iteration of trajectory optimization alone
  (costs, dynamics, step-size rule, LQR step);
* ``badmm_nonneural_iteration_s``: costs, dynamics, one policy linearization
  (its own GMM prior refit and the per-step fit), the step-size rule and 4
  inner teacher updates;
* ``badmm_full_nonneural_iteration_s``: the algorithm's actual iteration minus
  the network training (it relinearizes after each of the 3 policy updates).

Usage::

    python benchmarks/bench_core.py --json OUT.json [--repeats 7] [--blas-threads 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from memgps.algorithms.badmm import BADMMAlgorithm
from memgps.algorithms.config import BADMMConfig, DynamicsConfig, PolicyPriorConfig, TrajOptConfig
from memgps.algorithms.local_models import evaluate_costs, kl_targets, layout_for
from memgps.algorithms.trajopt import TrajOptAlgorithm
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import kl_penalty_term, solve_kl_constrained
from memgps.core.memory import pad_controller
from memgps.sampling import SampleBatch, sample_teachers
from memgps.tasks.mujoco_task import MujocoTask
from memgps.tasks.registry import build_task

MEMORY_DIM = 7
N = 5
HISTORY_ITERATIONS = 4  # 4 x 5 = 20 trajectories: the prior's buffer is full


class RandomTanhPolicy:
    """A fixed random network standing in for the trained policy."""

    def __init__(self, obs_dim: int, action_dim: int, seed: int = 0, hidden: int = 40):
        rng = np.random.default_rng(seed)
        self.W1 = rng.normal(scale=1.0 / np.sqrt(obs_dim), size=(obs_dim, hidden))
        self.W2 = rng.normal(scale=1.0 / np.sqrt(hidden), size=(hidden, action_dim))
        self.variance = np.full(action_dim, 0.1)

    def mean(self, obs: np.ndarray) -> np.ndarray:
        return np.tanh(obs @ self.W1) @ self.W2

    def fit(self, *args, **kwargs):
        return SimpleNamespace(loss_start=0.0, loss_end=0.0)  # no training: this benchmark is the non-neural part


@dataclass
class Problem:
    task: MujocoTask
    teachers: LinearGaussianController
    batches: list[SampleBatch]


def make_problem(M: int, total_batches: int, seed: int) -> Problem:
    task = build_task("peg_sort")
    layout = layout_for(task, MEMORY_DIM)
    conds = [m % task.num_conditions for m in range(M)]
    teachers = LinearGaussianController.stack(
        [pad_controller(task.initial_controller(c), layout, 0.1) for c in conds]
    )
    rng = np.random.default_rng(seed)
    batches = []
    for _ in range(total_batches):
        s = sample_teachers(task, teachers[: task.num_conditions], layout, N, rng)
        # Conditions beyond the task's two reuse its samples (same sizes, same work).
        idx = np.array(conds)
        batches.append(
            SampleBatch(
                states=s.states[idx], actions=s.actions[idx], observations=s.observations[idx],
                layout=layout, extras={k: v[idx] for k, v in s.extras.items()},
            )
        )
    return Problem(task, teachers, batches)


class _MTask:
    """The peg task seen with M conditions (conditions m >= 2 reuse m % 2)."""

    def __init__(self, task: MujocoTask, M: int):
        self._task, self.num_conditions, self.horizon = task, M, task.horizon

    def cost(self, m: int):
        return self._task.cost(m % self._task.num_conditions)


def _median(fn, batches_iter, repeats: int) -> tuple[float, list]:
    times, outs = [], []
    for _ in range(repeats):
        batch = next(batches_iter)
        t = time.perf_counter()
        outs.append(fn(batch))
        times.append(time.perf_counter() - t)
    return statistics.median(times), outs


def bench(M: int, repeats: int, seed: int) -> dict:
    total = HISTORY_ITERATIONS + 1 + repeats * 4
    prob = make_problem(M, total, seed)
    mtask = _MTask(prob.task, M)
    dyn_cfg = DynamicsConfig()  # 20 trajectories, 40 per cluster, 20 clusters
    traj_cfg = TrajOptConfig(kl_step=1.0)
    out: dict = {}

    # ---------------- trajectory optimization alone
    algo = TrajOptAlgorithm(mtask, prob.teachers, memory_action_cost=1e-3, trajopt=traj_cfg, dynamics=dyn_cfg, seed=seed)
    it = iter(prob.batches)
    for _ in range(HISTORY_ITERATIONS + 1):  # fill the buffer, and warm up
        algo.iteration(next(it))
    out["trajopt_iteration_s"], infos = _median(algo.iteration, it, repeats)
    out["trajopt_backward_passes"] = int(np.median([sum(r.backward_passes for r in i["trajopt"]) for i in infos]))

    # Components, on the same warmed-up state.
    def dynamics_only(batch):
        return algo.dynamics_models.fit(batch)

    out["dynamics_s"], _ = _median(dynamics_only, it, repeats)
    gmm_iters = [p.gmm.gmm.iterations for p in algo.dynamics_models.priors]

    def trajopt_only(batch):
        cost, _ = evaluate_costs(mtask, batch, 1e-3)
        dynamics = algo.dynamics_models.fit(batch)
        t = time.perf_counter()
        _, reports = solve_kl_constrained(
            cost, dynamics, algo.controllers, kl_targets(traj_cfg, algo.step_mult, mtask.horizon), algo.eta
        )
        return time.perf_counter() - t, reports

    res = [trajopt_only(next(it)) for _ in range(repeats)]
    out["trajopt_per_condition_s"] = statistics.median(r[0] for r in res) / M
    out["trajopt_backward_passes_per_condition"] = float(np.median([np.mean([x.backward_passes for x in r[1]]) for r in res]))

    # ---------------- BADMM, non-neural part
    layout = layout_for(prob.task, MEMORY_DIM)
    policy = RandomTanhPolicy(layout.aug_obs_dim, layout.aug_action_dim, seed)
    badmm = BADMMAlgorithm(
        mtask, policy, prob.teachers, memory_action_cost=1e-3,
        # No averaged copy of the network: there is no network here (and bd0abdd had none).
        config=BADMMConfig(policy_prior=PolicyPriorConfig(mode="replace"), policy_averaging=0.0),
        trajopt=traj_cfg, dynamics=dyn_cfg, iterations=20, seed=seed,
    )
    it = iter(prob.batches)
    for _ in range(HISTORY_ITERATIONS + 1):
        badmm.iteration(next(it))

    def badmm_nonneural(batch):
        cost, _ = evaluate_costs(mtask, batch, 1e-3)
        dynamics = badmm.dynamics_models.fit(batch)
        for m, lin in enumerate(badmm.linearizations):
            lin.add_samples(batch.states[m], batch.observations[m])
        policy_lin = badmm.linearize_policy(batch)
        badmm.adapt_step_size(cost, dynamics, policy_lin)
        sampled = badmm.controllers
        sampled_term = kl_penalty_term(sampled)
        passes = 0
        for inner in range(4):
            _, reports = badmm.optimize_teachers(
                cost, dynamics, sampled, policy_lin, sampled_term, check_problem=inner == 0
            )
            passes += sum(r.backward_passes for r in reports)
        return passes

    out["badmm_nonneural_iteration_s"], passes = _median(badmm_nonneural, it, repeats)
    out["badmm_backward_passes"] = int(np.median(passes))
    out["badmm_full_nonneural_iteration_s"], _ = _median(badmm.iteration, it, repeats)
    out["dynamics_gmm_em_iterations_last"] = gmm_iters
    return out


def calibration_ms() -> float:
    """Median time of a fixed NumPy workload (ms): these VMs' speed drifts by up
    to 1.5x, so compare runs only together with this figure."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(48, 48))
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(2000):
            a = np.tanh(a @ a.T * 1e-2)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per figure (median)")
    parser.add_argument("--blas-threads", type=int, default=1, help="BLAS threads (memgps runs use 1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.repeats < 5:
        parser.error("--repeats must be >= 5")
    with threadpool_limits(limits=args.blas_threads, user_api="blas"):
        blas = [
            {k: p.get(k) for k in ("internal_api", "version", "num_threads")}
            for p in threadpool_info() if p.get("user_api") == "blas"
        ]
        before = calibration_ms()
        results = {f"M{M}": bench(M, args.repeats, args.seed) for M in (2, 4)}
        after = calibration_ms()
    summary = {
        "trajopt_iteration_s": {k: round(v["trajopt_iteration_s"], 4) for k, v in results.items()},
        "badmm_nonneural_iteration_s": {k: round(v["badmm_nonneural_iteration_s"], 4) for k, v in results.items()},
        "details": results,
        "blas": blas,
        "blas_threads": args.blas_threads,
        "repeats": args.repeats,
        "calibration_ms": {"before": round(before, 1), "after": round(after, 1)},
        "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version(), "numpy": np.__version__},
    }
    text = json.dumps(summary, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
