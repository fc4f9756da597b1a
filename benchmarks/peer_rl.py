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
seed; a finished entry already there is not rerun), so the script can be
stopped and started again.

Checkpoints (``ppo`` only). A long run (50,000 Reacher episodes take many
hours) can outlive a session or a restart of the machine::

    python benchmarks/peer_rl.py ppo --env reacher_cue --settings lr1e-3 --seeds 0 --budget 50000 \
        --json peer.json --checkpoint runs/peer/ppo-reacher_cue-lr1e-3-seed0

``--checkpoint DIR`` holds one run (one env, one setting, one seed). After
every evaluation (at the start of the next rollout, once PPO has trained on
everything collected so far) it saves the model (``model.save``), the
VecNormalize statistics (``VecNormalize.save``), the training episodes so far,
the next evaluation's episode count, the evaluation log, the elapsed time and
the seeds used, into ``DIR/checkpoint.json`` and the files it names. Every file
is written under a temporary name and moved in place with ``os.replace``, and
``checkpoint.json`` is replaced last, so a kill at any moment leaves the
previous checkpoint or the new one, never a mix. Saving took 0.01-0.13 s
(nav2d, Reacher) against about 20 s of training between two nav2d evaluations,
so it happens at every evaluation. At each checkpoint the entry is also written into the ``--json``
file with ``"complete": false`` and ``episodes_trained`` so far (``table``
shows it as "not finished (N episodes so far)"); the final entry replaces it
with ``"complete": true``. An unfinished entry is not skipped: it is resumed
from ``--checkpoint`` (or, without it, rerun from the start). Entries without
``"complete"`` (older files) are finished ones.

Starting again with the same ``DIR`` loads the checkpoint
(``RecurrentPPO.load(..., env=...)``, ``VecNormalize.load(..., venv)``) and
training continues from the saved episode count (``learn`` with
``reset_num_timesteps=False`` and the timesteps left of the budget), appending
to the saved log. A checkpoint of another env, setting, seed, budget,
``eval_every`` or hyperparameters is refused with an error naming the field.
A finished checkpoint is not trained further (its entry is reused).

A resumed run is not bit-identical to an uninterrupted one: the envs restart
from a reset (the episodes in progress at the checkpoint are dropped, uncounted;
their steps count against the timestep budget, as in an uninterrupted run),
the LSTM state starts from zero, and the random generators (torch, numpy, the
envs) are reseeded from the run's seed and the episode count (recorded under
``resumes`` in the entry), instead of continuing their streams. The episode
counts and the log carry on exactly.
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


class CheckpointError(ValueError):
    """A ``--checkpoint`` folder that cannot be used for this run."""


# What must agree between a checkpoint and the run that would resume it.
CHECKPOINT_FIELDS = ("method", "env", "setting", "seed", "budget", "eval_every", "params")
CHECKPOINT_FILE = "checkpoint.json"


def ppo_identity(env_name: str, setting: str, seed: int) -> dict:
    """The fields naming one RecurrentPPO run (those of its JSON entry)."""
    case, s = ENVS[env_name], SETTINGS[setting]
    return {
        "method": "recurrent_ppo",
        "env": env_name,
        "setting": setting,
        "seed": seed,
        "params": {**s, "n_envs": N_ENVS, "batch_size": s["n_steps"] * N_ENVS // 4, "vecnormalize": True},
        "budget": case.budget,
        "eval_every": case.eval_every,
    }


def resume_seed(seed: int, episodes: int) -> int:
    """The seed of the generators when a run resumes after ``episodes`` episodes."""
    return int(np.random.SeedSequence([seed, episodes]).generate_state(1)[0]) % 2**31


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_checkpoint(folder: Path, identity: dict) -> dict | None:
    """The checkpoint in ``folder`` (None if there is none); CheckpointError
    if it belongs to another run."""
    path = folder / CHECKPOINT_FILE
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
        run = meta["run"]
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{path} is not a peer_rl.py checkpoint ({exc})") from None
    for k in CHECKPOINT_FIELDS:
        if run.get(k) != identity[k]:
            raise CheckpointError(
                f"the checkpoint in {folder} is of another run: {k} = {run.get(k)!r} there, {identity[k]!r} here; "
                f"give another --checkpoint folder (or delete this one to start over)"
            )
    for name in meta.get("files", {}).values():
        if not (folder / name).is_file():
            raise CheckpointError(f"the checkpoint in {folder} names {name}, which is missing")
    return meta


def write_checkpoint(folder: Path, meta: dict, model, venv) -> None:
    """Save ``model``, ``venv``'s statistics and ``meta`` into ``folder`` atomically:
    new files under new names, then ``checkpoint.json`` (the commit) replaced,
    then the files it no longer names removed."""
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{meta['timesteps']:012d}"
    files = {"model": f"model-{tag}.zip", "vecnormalize": f"vecnormalize-{tag}.pkl"}
    for key, save in (("model", model.save), ("vecnormalize", venv.save)):
        tmp = folder / f".tmp-{files[key]}"  # keeps the suffix, so model.save adds none
        save(str(tmp))
        _fsync(tmp)
        os.replace(tmp, folder / files[key])
    meta = {**meta, "files": files}
    tmp = folder / f".tmp-{CHECKPOINT_FILE}"
    tmp.write_text(json.dumps(meta, indent=1))
    _fsync(tmp)
    os.replace(tmp, folder / CHECKPOINT_FILE)
    _fsync(folder)
    for p in folder.iterdir():
        if p.name.startswith(("model-", "vecnormalize-", ".tmp-")) and p.name not in files.values():
            p.unlink()


def ppo_entry(identity: dict, episodes: int, log: list[dict], wall_s: float, complete: bool, resumes: list[dict]) -> dict:
    solved = next((e["episodes"] for e in log if all(e["success"])), None)
    entry = {
        **identity,
        "complete": complete,
        "episodes_trained": episodes,
        "solved_at": solved,
        "best_conditions": max((sum(e["success"]) for e in log), default=0),
        "conditions": len(log[0]["success"]) if log else None,
        "log": log,
        "wall_s": round(wall_s, 1),
    }
    if resumes:
        entry["resumes"] = resumes
    return entry


def run_ppo(env_name: str, setting: str, seed: int, checkpoint: Path | None = None, on_checkpoint=None) -> dict:
    """Train RecurrentPPO to its first all-condition success or the budget; its entry.

    With ``checkpoint`` (a folder), resume from the checkpoint there if any,
    and save one after every evaluation, then pass the unfinished entry to
    ``on_checkpoint`` (if given).
    """
    import gymnasium as gym
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import memgps  # noqa: F401  (registers the envs)

    torch.set_num_threads(1)
    case, s = ENVS[env_name], SETTINGS[setting]
    identity = ppo_identity(env_name, setting, seed)
    meta = read_checkpoint(checkpoint, identity) if checkpoint is not None else None
    if meta is not None and meta.get("complete"):
        print(f"  {env_name} {setting} seed {seed}: finished checkpoint in {checkpoint} "
              f"({meta['episodes']} episodes), not trained further", flush=True)
        return meta["entry"]
    T = gym.make(case.env_id, **case.kwargs).unwrapped.task.horizon
    if meta is None:
        venv = VecNormalize(make_vec_env(case.env_id, n_envs=N_ENVS, seed=seed, env_kwargs=case.kwargs), gamma=0.99)
        model = RecurrentPPO(
            "MlpLstmPolicy",
            venv,
            learning_rate=s["learning_rate"],
            n_steps=s["n_steps"],
            batch_size=identity["params"]["batch_size"],
            policy_kwargs={"lstm_hidden_size": s["lstm"]},
            seed=seed,
            device="cpu",
            verbose=0,
        )
        episodes, next_eval, log, wall_before, resumes = 0, case.eval_every, [], 0.0, []
        if checkpoint is not None:
            print(f"  {env_name} {setting} seed {seed}: no checkpoint in {checkpoint} yet, starting", flush=True)
    else:
        episodes, next_eval, log, wall_before = meta["episodes"], meta["next_eval"], meta["log"], meta["wall_s"]
        seed_now = resume_seed(seed, episodes)
        venv = make_vec_env(case.env_id, n_envs=N_ENVS, seed=seed_now, env_kwargs=case.kwargs)
        venv = VecNormalize.load(str(checkpoint / meta["files"]["vecnormalize"]), venv)
        model = RecurrentPPO.load(str(checkpoint / meta["files"]["model"]), env=venv, device="cpu")
        model.set_random_seed(seed_now)  # load reseeds with the run's seed: take a fresh stream instead
        if model.num_timesteps != meta["timesteps"]:
            raise CheckpointError(f"the model in {checkpoint} has {model.num_timesteps} timesteps, "
                                  f"{CHECKPOINT_FILE} says {meta['timesteps']}")
        resumes = [*meta["resumes"], {"episodes": episodes, "timesteps": model.num_timesteps, "seed": seed_now}]
        print(f"  {env_name} {setting} seed {seed}: resuming from {checkpoint} at {episodes} episodes "
              f"({model.num_timesteps} timesteps, {len(log)} evaluations)", flush=True)
    t0 = time.perf_counter()

    def save_checkpoint(complete: bool, entry: dict | None = None) -> float:
        t = time.perf_counter()
        state = {
            "run": identity,
            "complete": complete,
            "episodes": callback.episodes,
            "next_eval": callback.next_eval,
            "timesteps": model.num_timesteps,
            "log": log,
            "wall_s": round(wall_before + time.perf_counter() - t0, 1),
            "resumes": resumes,
            "saved_at": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        if entry is not None:
            state["entry"] = entry
        write_checkpoint(checkpoint, state, model, venv)
        return time.perf_counter() - t

    class Evaluate(BaseCallback):
        """Count finished episodes; evaluate every ``eval_every``; stop at the
        first all-condition success; checkpoint after each evaluation."""

        def __init__(self):
            super().__init__()
            self.episodes = episodes
            self.next_eval = next_eval
            self.unsaved = False  # an evaluation since the last checkpoint

        def _on_rollout_start(self) -> None:
            # Here PPO has trained on every step collected so far: the model,
            # the statistics and the episode count agree.
            if checkpoint is None or not self.unsaved:
                return
            self.unsaved = False
            took = save_checkpoint(complete=False)
            print(f"  {env_name} {setting} seed {seed}: checkpoint at {self.episodes} episodes "
                  f"({self.model.num_timesteps} timesteps, {took:.2f} s)", flush=True)
            if on_checkpoint is not None:
                on_checkpoint(ppo_entry(identity, self.episodes, log, wall_before + time.perf_counter() - t0,
                                        False, resumes))

        def _on_step(self) -> bool:
            self.episodes += int(np.sum(self.locals["dones"]))
            if self.episodes < self.next_eval:
                return True
            self.next_eval += case.eval_every
            ok, dist = evaluate_ppo(self.model, case.env_id, case.kwargs, venv)
            log.append({"episodes": self.episodes, "success": ok, "distance": dist})
            self.unsaved = True
            print(f"  {env_name} {setting} seed {seed}: {self.episodes} episodes, {sum(ok)}/{len(ok)}, "
                  f"distances {dist}", flush=True)
            return not all(ok)

    callback = Evaluate()
    # The budget is budget * T timesteps in all; a resumed model counts those done.
    left = case.budget * T - model.num_timesteps
    if left > 0 and not any(all(e["success"]) for e in log):
        model.learn(total_timesteps=left, callback=callback, reset_num_timesteps=meta is None)
    entry = ppo_entry(identity, callback.episodes, log, wall_before + time.perf_counter() - t0, True, resumes)
    if checkpoint is not None:
        save_checkpoint(complete=True, entry=entry)
    return entry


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
            elif not e.get("complete", True):
                cells.append(f"not finished ({e['episodes_trained']} episodes so far)")
            elif e["solved_at"] is None:
                M = e.get("conditions") or (len(e["log"][0]["success"]) if e.get("log") else "?")
                cells.append(f"not within budget (best {e.get('best_conditions', e.get('final_success'))}/{M})")
            elif e.get("stable_from") is not None and e["stable_from"] != e["solved_at"]:
                cells.append(f"{e['solved_at']} (all later: {e['stable_from']})")
            else:
                cells.append(str(e["solved_at"]))
        walls = [e["wall_s"] for e in entries if e.get("wall_s") is not None and e.get("complete", True)]
        wall = f"{np.mean(walls):.0f}" if walls else "-"
        lines.append(f"| {env} | {method} | {setting} | {entries[0]['budget']} | " + " | ".join(cells) + f" | {wall} |")
    return "\n".join(lines)


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def put(path: Path, entry: dict) -> None:
    """Write ``entry`` into the results file, in place of the entry of the same run."""
    data = load(path)
    key = {k: entry[k] for k in ("method", "env", "setting", "seed")}
    old = find(data, **key)
    if old is None:
        data["entries"].append(entry)
    else:
        data["entries"][data["entries"].index(old)] = entry
    save(path, data)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["ppo", "memgps", "table"])
    parser.add_argument("--env", choices=sorted(ENVS), action="append", default=None)
    parser.add_argument("--settings", nargs="+", default=["base"], choices=sorted(SETTINGS))
    parser.add_argument("--seeds", default="0-2")
    parser.add_argument("--budget", type=int, default=None, help="override the env's episode budget")
    parser.add_argument("--runs", default="runs/peer", help="memgps run folders")
    parser.add_argument("--json", default="peer_rl.json")
    parser.add_argument("--checkpoint", metavar="DIR", default=None,
                        help="ppo: checkpoint folder of the run (one env, setting and seed); resumes from it")
    args = parser.parse_args(argv)
    path = Path(args.json)
    data = load(path)
    if args.what == "table":
        print(table(data))
        return 0
    envs = args.env or sorted(ENVS)
    seeds = parse_seeds(args.seeds)
    checkpoint = Path(args.checkpoint) if args.checkpoint else None
    if checkpoint is not None:
        if args.what != "ppo":
            parser.error("--checkpoint is for ppo")
        if len(envs) * len(args.settings) * len(seeds) != 1:
            parser.error("--checkpoint DIR holds one run: give one --env, one --settings and one --seeds")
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
                old = find(data, method="recurrent_ppo", env=env_name, setting=setting, seed=seed)
                if old is not None and old.get("complete", True):
                    continue
                if old is not None:
                    how = f"--checkpoint {checkpoint}" if checkpoint is not None else "rerun from the start (no --checkpoint)"
                    print(f"{env_name} {setting} seed {seed}: unfinished entry in {path} "
                          f"({old.get('episodes_trained')} episodes), {how}", flush=True)

                def partial(entry: dict) -> None:
                    put(path, {**entry, "checkpoint": str(checkpoint)})

                try:
                    entry = run_ppo(env_name, setting, seed, checkpoint=checkpoint, on_checkpoint=partial)
                except CheckpointError as exc:
                    print(f"error: {exc}", file=sys.stderr)
                    return 2
                if checkpoint is not None:
                    entry = {**entry, "checkpoint": str(checkpoint)}
                print(f"{env_name} {setting} seed {seed}: solved at {entry['solved_at']} ({entry['wall_s']} s)", flush=True)
                put(path, entry)
    return 0


if __name__ == "__main__":
    sys.exit(main())
