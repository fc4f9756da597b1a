"""benchmarks/peer_rl.py's checkpoints: refusal of another run's checkpoint,
atomic writing, unfinished entries in the results file and the table, and a
tiny real RecurrentPPO run stopped after its first checkpoint and resumed."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def peer(monkeypatch):
    spec = importlib.util.spec_from_file_location("peer_rl_benchmark", ROOT / "benchmarks" / "peer_rl.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # the dataclass looks its module up
    spec.loader.exec_module(module)
    return module


class Saver:
    """Stands for the model and VecNormalize: ``save`` writes a few bytes."""

    def __init__(self, text):
        self.text = text

    def save(self, path):
        Path(path).write_text(self.text)


def test_a_checkpoint_of_another_run_is_refused_naming_the_field(peer, tmp_path):
    identity = peer.ppo_identity("nav2d", "lr1e-3", 0)
    assert peer.read_checkpoint(tmp_path, identity) is None
    peer.write_checkpoint(tmp_path, {"run": identity, "timesteps": 5, "episodes": 1}, Saver("m"), Saver("v"))
    assert peer.read_checkpoint(tmp_path, identity)["episodes"] == 1
    for other, field in (
        (peer.ppo_identity("nav2d", "lr1e-3", 1), "seed"),
        (peer.ppo_identity("nav2d", "base", 0), "setting"),
        (peer.ppo_identity("peg_sort", "lr1e-3", 0), "env"),
        ({**identity, "budget": identity["budget"] + 1}, "budget"),
    ):
        with pytest.raises(peer.CheckpointError, match=f"{field} = "):
            peer.read_checkpoint(tmp_path, other)


def test_write_checkpoint_replaces_the_files_and_leaves_no_temporaries(peer, tmp_path):
    identity = peer.ppo_identity("nav2d", "lr1e-3", 0)
    peer.write_checkpoint(tmp_path, {"run": identity, "timesteps": 5}, Saver("m5"), Saver("v5"))
    peer.write_checkpoint(tmp_path, {"run": identity, "timesteps": 9}, Saver("m9"), Saver("v9"))
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["checkpoint.json", "model-000000000009.zip", "vecnormalize-000000000009.pkl"]
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    assert (tmp_path / meta["files"]["model"]).read_text() == "m9"


def test_unfinished_entries_are_resumed_and_shown_as_not_finished(peer, tmp_path, monkeypatch):
    path = tmp_path / "peer.json"
    base = {"method": "recurrent_ppo", "env": "nav2d", "setting": "lr1e-3", "budget": 400, "solved_at": None,
            "best_conditions": 1, "conditions": 4, "wall_s": 10.0}
    old = {**base, "seed": 0, "episodes_trained": 400}  # an older file: no "complete", a finished entry
    unfinished = {**base, "seed": 1, "complete": False, "episodes_trained": 200}
    peer.save(path, {"entries": [old, unfinished]})
    table = peer.table(peer.load(path))
    assert "| not within budget (best 1/4) | not finished (200 episodes so far) | - |" in table

    ran = []

    def fake_run(env_name, setting, seed, checkpoint=None, on_checkpoint=None):
        ran.append(seed)
        return {**base, "seed": seed, "complete": True, "episodes_trained": 400, "solved_at": 400}

    monkeypatch.setattr(peer, "run_ppo", fake_run)
    monkeypatch.setitem(peer.ENVS, "nav2d", peer.ENVS["nav2d"])  # main's --budget replaces it
    peer.main(["ppo", "--env", "nav2d", "--settings", "lr1e-3", "--seeds", "0-1", "--budget", "400", "--json", str(path)])
    assert ran == [1]
    entries = peer.load(path)["entries"]
    assert [e["seed"] for e in entries] == [0, 1] and entries[1]["complete"] and entries[0] == old


@pytest.mark.slow
def test_a_tiny_run_stopped_after_its_first_checkpoint_resumes(peer, tmp_path, monkeypatch):
    """Real RecurrentPPO on nav2d (horizon 40), 8 envs of 16 steps a rollout:
    evaluations every 8 episodes, 24 in all; stopped just after the first
    checkpoint (8 episodes), then resumed to the end."""
    pytest.importorskip("sb3_contrib")
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))
    monkeypatch.setitem(peer.ENVS, "nav2d", peer.EnvCase("memgps/Nav2D-v0", budget=24, eval_every=8))
    monkeypatch.setitem(peer.SETTINGS, "tiny", dict(learning_rate=1e-3, n_steps=16, lstm=8))
    path, ck = tmp_path / "peer.json", tmp_path / "ck"
    args = ["ppo", "--env", "nav2d", "--settings", "tiny", "--seeds", "0", "--json", str(path), "--checkpoint", str(ck)]
    real_put = peer.put

    def put_then_stop(p, entry):
        real_put(p, entry)
        raise KeyboardInterrupt

    monkeypatch.setattr(peer, "put", put_then_stop)
    with pytest.raises(KeyboardInterrupt):
        peer.main(args)
    (partial,) = peer.load(path)["entries"]
    assert not partial["complete"] and partial["episodes_trained"] == 8
    assert [e["episodes"] for e in partial["log"]] == [8]

    monkeypatch.setattr(peer, "put", real_put)
    assert peer.main(args) == 0
    (entry,) = peer.load(path)["entries"]
    assert entry["complete"] and entry["episodes_trained"] == 24
    assert [e["episodes"] for e in entry["log"]] == [8, 16, 24]
    assert entry["log"][0] == partial["log"][0]
    assert [r["episodes"] for r in entry["resumes"]] == [8]
