"""memgps side by side with a model-free recurrent peer: sb3-contrib's RecurrentPPO.

For each env (``nav2d``, ``peg_sort``, ``reacher_cue``: the registered
Gymnasium envs ``memgps/Nav2D-v0``, ``memgps/PegSort-v0`` and the Reacher cue
file task on ``memgps/MujocoTask-v0``), RecurrentPPO (``MlpLstmPolicy``) trains
on episodes whose condition is drawn at random by the env at every reset, with
the env's reward (minus the task cost). Every ``eval_every`` training episodes
its policy runs deterministically (LSTM state carried, observations normalized
with the training statistics) once from every condition, and the task's
success metric (``info["success"]`` at the last step) is recorded. The figure
reported is the number of training episodes at the first evaluation where
every condition succeeds, or "not within budget".

memgps's figure is the number of training samples (one sample = one episode
of one condition) at its first iteration where every condition succeeds, read
from run folders that ``memgps sweep`` writes (complete runs are reused).

Usage (needs ``pip install -e ".[peers]"``)::

    python benchmarks/peer_rl.py ppo --env nav2d --settings base lr1e-3 --seeds 0 --json peer.json
    python benchmarks/peer_rl.py memgps --env nav2d --seeds 0-2 --runs runs/peer --json peer.json   # reuses complete runs
    python benchmarks/peer_rl.py table --json peer.json          # the markdown table

Results accumulate in the JSON file (one entry per method, env, setting and
seed; an entry already there is not rerun), so the script can be stopped and
started again.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class EnvCase:
    """One env of the comparison.

    Attributes:
        env_id: the Gymnasium id.
        kwargs: ``gym.make`` keyword arguments.
        budget: RecurrentPPO's training episodes at most.
        eval_every: training episodes between evaluations.
        memgps_args: what selects the task on the ``memgps`` command line.
    """

    env_id: str
    kwargs: dict = field(default_factory=dict)
    budget: int = 5000
    eval_every: int = 100
    memgps_args: tuple[str, ...] = ()


REACHER_FILE = str(ROOT / "examples" / "reacher_cue.toml")

ENVS = {
    "nav2d": EnvCase("memgps/Nav2D-v0", budget=10000, eval_every=200, memgps_args=("--task", "nav2d")),
    "peg_sort": EnvCase("memgps/PegSort-v0", budget=3000, eval_every=100, memgps_args=("--task", "peg_sort")),
    "reacher_cue": EnvCase(
        "memgps/MujocoTask-v0",
        kwargs={"file": REACHER_FILE},
        budget=6000,
        eval_every=200,
        memgps_args=("--task-file", REACHER_FILE),
    ),
}

# RecurrentPPO settings tried. "base" is sb3-contrib's defaults (learning rate
# 3e-4, n_steps 128 per env: with 8 envs 1024 steps a rollout, LSTM 64); every
# setting adds observation/reward normalization (VecNormalize, as the RL zoo
# does on MuJoCo) and 4 minibatches per rollout.
SETTINGS = {
    "base": dict(learning_rate=3e-4, n_steps=128, lstm=64),
    "lr1e-3": dict(learning_rate=1e-3, n_steps=128, lstm=64),
    "lr1e-4": dict(learning_rate=1e-4, n_steps=128, lstm=64),
    "steps512": dict(learning_rate=3e-4, n_steps=512, lstm=64),
    "lstm128": dict(learning_rate=3e-4, n_steps=128, lstm=128),
    "lstm32": dict(learning_rate=3e-4, n_steps=128, lstm=32),
}
N_ENVS = 8


# --------------------------------------------------------------------------- #
# Results file
# --------------------------------------------------------------------------- #
def load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {"entries": []}


def save(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def find(data: dict, **key) -> dict | None:
    for e in data["entries"]:
        if all(e.get(k) == v for k, v in key.items()):
            return e
    return None


# --------------------------------------------------------------------------- #
# RecurrentPPO
# --------------------------------------------------------------------------- #
def evaluate_ppo(model, env_id: str, kwargs: dict, vecnorm) -> tuple[list[bool], list[float]]:
    """Success and distance (the task metric) of the deterministic policy from every condition."""
    import gymnasium as gym

    env = gym.make(env_id, **kwargs)
    successes, distances = [], []
    for m in range(env.unwrapped.task.num_conditions):
        obs, _ = env.reset(seed=0, options={"condition": m})
        state, start, done, info = None, np.ones((1,), dtype=bool), False, {}
        while not done:
            o = vecnorm.normalize_obs(obs[None].astype(np.float32))
            action, state = model.predict(o, state=state, episode_start=start, deterministic=True)
            obs, _, term, trunc, info = env.step(action[0])
            start = np.zeros((1,), dtype=bool)
            done = term or trunc
        successes.append(bool(info["success"]))
        distances.append(round(float(info["distance"]), 4))
    env.close()
    return successes, distances


def run_ppo(env_name: str, setting: str, seed: int) -> dict:
    import gymnasium as gym
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import memgps  # noqa: F401  (registers the envs)

    torch.set_num_threads(1)
    case, s = ENVS[env_name], SETTINGS[setting]
    T = gym.make(case.env_id, **case.kwargs).unwrapped.task.horizon
    venv = VecNormalize(make_vec_env(case.env_id, n_envs=N_ENVS, seed=seed, env_kwargs=case.kwargs), gamma=0.99)
    model = RecurrentPPO(
        "MlpLstmPolicy",
        venv,
        learning_rate=s["learning_rate"],
        n_steps=s["n_steps"],
        batch_size=s["n_steps"] * N_ENVS // 4,
        policy_kwargs={"lstm_hidden_size": s["lstm"]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    log: list[dict] = []

    class Evaluate(BaseCallback):
        """Count finished episodes; evaluate every ``eval_every``; stop at the
        first all-condition success."""

        def __init__(self):
            super().__init__()
            self.episodes = 0
            self.next_eval = case.eval_every

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals["dones"]))
            if self.episodes < self.next_eval:
                return True
            self.next_eval += case.eval_every
            ok, dist = evaluate_ppo(self.model, case.env_id, case.kwargs, venv)
            log.append({"episodes": self.episodes, "success": ok, "distance": dist})
            print(f"  {env_name} {setting} seed {seed}: {self.episodes} episodes, {sum(ok)}/{len(ok)}, "
                  f"distances {dist}", flush=True)
            return not all(ok)

    t0 = time.perf_counter()
    callback = Evaluate()
    model.learn(total_timesteps=case.budget * T, callback=callback)
    solved = next((e["episodes"] for e in log if all(e["success"])), None)
    return {
        "method": "recurrent_ppo",
        "env": env_name,
        "setting": setting,
        "seed": seed,
        "params": {**s, "n_envs": N_ENVS, "batch_size": s["n_steps"] * N_ENVS // 4, "vecnormalize": True},
        "budget": case.budget,
        "eval_every": case.eval_every,
        "episodes_trained": callback.episodes,
        "solved_at": solved,
        "best_conditions": max((sum(e["success"]) for e in log), default=0),
        "conditions": len(log[0]["success"]) if log else None,
        "log": log,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


# --------------------------------------------------------------------------- #
# memgps
# --------------------------------------------------------------------------- #
def run_memgps(env_name: str, seeds: list[int], runs: Path) -> list[dict]:
    """Train (or reuse) ``memgps`` memory runs, and read when each first solved every condition."""
    case = ENVS[env_name]
    out = runs / env_name
    seed_arg = ",".join(map(str, seeds))
    cmd = ["memgps", "sweep", *case.memgps_args, "--methods", "memory", "--seeds", seed_arg, "--workers", "1", "--out", str(out)]
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=False)
    entries = []
    for seed in seeds:
        folder = out / f"memory-seed{seed}"  # memgps sweep's folder name
        results = json.loads((folder / "results.json").read_text())
        its = results["iterations"]
        solved = next((it["samples"] for it in its if all(it["success"])), None)
        stable = next((its[k]["samples"] for k in range(len(its)) if all(all(it["success"]) for it in its[k:])), None)
        entries.append(
            {
                "method": "memgps",
                "env": env_name,
                "setting": "memory",
                "seed": seed,
                "budget": its[-1]["samples"],
                "solved_at": solved,
                "stable_from": stable,
                "final_success": sum(its[-1]["success"]),
                "conditions": len(its[-1]["success"]),
                "wall_s": results.get("wall_s"),
                "run": str(folder),
            }
        )
    return entries


# --------------------------------------------------------------------------- #
# Table
# --------------------------------------------------------------------------- #
def table(data: dict) -> str:
    lines = [
        "| env | method | setting | budget (episodes) | seed 0 | seed 1 | seed 2 | wall s per run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for e in data["entries"]:
        groups.setdefault((e["env"], e["method"], e["setting"]), []).append(e)
    for (env, method, setting), entries in sorted(groups.items()):
        by_seed = {e["seed"]: e for e in entries}
        cells = []
        for seed in (0, 1, 2):
            e = by_seed.get(seed)
            if e is None:
                cells.append("-")
            elif e["solved_at"] is None:
                M = e.get("conditions") or (len(e["log"][0]["success"]) if e.get("log") else "?")
                cells.append(f"not within budget (best {e.get('best_conditions', e.get('final_success'))}/{M})")
            elif e.get("stable_from") is not None and e["stable_from"] != e["solved_at"]:
                cells.append(f"{e['solved_at']} (all later: {e['stable_from']})")
            else:
                cells.append(str(e["solved_at"]))
        walls = [e["wall_s"] for e in entries if e.get("wall_s") is not None]
        wall = f"{np.mean(walls):.0f}" if walls else "-"
        lines.append(f"| {env} | {method} | {setting} | {entries[0]['budget']} | " + " | ".join(cells) + f" | {wall} |")
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["ppo", "memgps", "table"])
    parser.add_argument("--env", choices=sorted(ENVS), action="append", default=None)
    parser.add_argument("--settings", nargs="+", default=["base"], choices=sorted(SETTINGS))
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--budget", type=int, default=None, help="override the env's episode budget")
    parser.add_argument("--runs", default="runs/peer", help="memgps run folders")
    parser.add_argument("--json", default="peer_rl.json")
    args = parser.parse_args(argv)
    path = Path(args.json)
    data = load(path)
    if args.what == "table":
        print(table(data))
        return 0
    envs = args.env or sorted(ENVS)
    seeds = parse_seeds(args.seeds)
    for env_name in envs:
        if args.budget is not None:
            ENVS[env_name] = EnvCase(**{**ENVS[env_name].__dict__, "budget": args.budget})
        if args.what == "memgps":
            for entry in run_memgps(env_name, seeds, Path(args.runs)):
                old = find(data, method="memgps", env=env_name, seed=entry["seed"])
                if old is not None:
                    data["entries"].remove(old)
                data["entries"].append(entry)
            save(path, data)
            continue
        for setting in args.settings:
            for seed in seeds:
                if find(data, method="recurrent_ppo", env=env_name, setting=setting, seed=seed) is not None:
                    continue
                entry = run_ppo(env_name, setting, seed)
                print(f"{env_name} {setting} seed {seed}: solved at {entry['solved_at']} ({entry['wall_s']} s)", flush=True)
                data = load(path)
                data["entries"].append(entry)
                save(path, data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
