"""Tests of the declarative MuJoCo task (task files): validation, shapes, the
Jacobians against mj_jacSite, the Gymnasium env, the CLI, a smoke run."""

from __future__ import annotations

from memgps.tasks import mujoco_task as mt  # first: it picks MUJOCO_GL before mujoco loads
from memgps.tasks import task_file  # noqa: E402

import re  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from memgps.errors import ConfigError  # noqa: E402
from memgps.experiments.cli import main  # noqa: E402
from memgps.experiments.config import resolve  # noqa: E402
from memgps.tasks.base import rollout  # noqa: E402

ENV_ID = "memgps/MujocoTask-v0"


def load(path) -> mt.MujocoTask:
    """The task of a task file (what the registered task ``mujoco`` builds)."""
    return task_file.build(task_file.TaskFileOptions(file=str(path)))

ROOT = Path(__file__).resolve().parents[1]
REACHER = ROOT / "examples" / "reacher_cue.toml"


@pytest.fixture(scope="module")
def task() -> mt.MujocoTask:
    return load(REACHER)


def variant(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    """A copy of the Reacher file with ``old`` replaced by ``new``."""
    text = REACHER.read_text()
    assert text.count(old) >= 1, old
    path = tmp_path / "task.toml"
    path.write_text(text.replace(old, new, count))
    return path


# --------------------------------------------------------------------------- #
# Errors name the key
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "old, new, message",
    [
        ("horizon = 40", "horizn = 40", r"time\.horizn is not a known key; did you mean 'horizon'"),
        ('sites = ["tip"]                    #', 'sites = ["tpi"]  #', r"state\.sites\[0\] names site 'tpi'.*did you mean 'tip'"),
        ('body = "fingertip"', 'body = "fingertop"', r"model\.sites\[0\]\.body names body 'fingertop'"),
        ('joints = ["joint0", "joint1"]      #', 'joints = ["joint0", "joint9"]  #', r"model\.joints\[1\] names joint 'joint9'"),
        ('env = "Reacher-v5"', 'env = "Reacher-v55"', r"model\.env is 'Reacher-v55', not a registered Gymnasium env; did you mean"),
        ("horizon = 40", "horizon = 1", r"time\.horizon must be an integer >= 2; got 1"),
        ("threshold = 0.02", "threshold = -1.0", r"metric\.threshold must be a finite number > 0; got -1.0"),
        ('site = "tip"\nthreshold', 'site = "elbow"\nthreshold', r"metric\.site is 'elbow', not one of state\.sites"),
        ("cue = [0.106, 0.106]", "cue = [0.106]", r"conditions\[\*\]\.cue must have the same length in every condition; got lengths \[1, 2, 2, 2\]"),
        ("qpos = [0.0, 0.0, 0.106, 0.106]", "qpos = [0.0, 0.106, 0.106]", r"conditions\[0\]\.qpos must have 4 entries"),
        ('cue = "first_step"', 'cue = "sometimes"', r"observation\.cue must be one of 'first_step', 'always'"),
        ('state = ["qpos"', 'state = ["qpso"', r"observation\.state\[0\] names state entry 'qpso'.*did you mean 'qpos'"),
        ('penalty = "logl2"', 'penalty = "log"', r"cost\.points\[0\]\.penalty must be one of"),
        ("targets = { tip = { body = \"target\" } }", "targets = { tip = { body = \"tagret\" } }",
         r"conditions\[0\]\.targets\.tip\.body names body 'tagret'.*did you mean 'target'"),
        ("targets = { tip = { body = \"target\" } }", "targets = { }", r"conditions\[0\]\.targets has no target for site 'tip'"),
        ('kind = "lqr"', 'kind = "ilqr"', r"teacher\.kind must be one of 'lqr', 'pd'"),
        ("weights = 0.05 ", "weights = [0.05] ", r"cost\.action\.weights must have 2 entries"),
        ("[render]", "[trainin]\niterations = 3\n[render]", r"trainin is not a known key; did you mean 'training'"),
        ('cue = "first_step"', 'cue = "first_step"\nsensors = ["tuoch"]', r"observation\.sensors\[0\] names sensor 'tuoch'"),
        ('cue = "first_step"', 'cue = "first_step"\nsensor_scale = 0.0', r"observation\.sensor_scale must be"),
        ("targets = { tip = { body = \"target\" } }", "targets = { tip = { body = \"target\" } }\n"
         "[[conditions.waypoints]]\nuntil = 40\ntargets = { tip = [0.0, 0.0, 0.0] }",
         r"conditions\[0\]\.waypoints\[0\]\.until must be a step in \(0, 40\)"),
        ("targets = { tip = { body = \"target\" } }", "targets = { tip = { body = \"target\" } }\n"
         "[[conditions.waypoints]]\nuntil = 10\ntargets = { tpi = [0.0, 0.0, 0.0] }",
         r"conditions\[0\]\.waypoints\[0\]\.targets\.tpi names no site"),
        ("targets = { tip = { body = \"target\" } }", "targets = { tip = { body = \"target\" } }\n"
         "[[conditions.waypoints]]\nuntil = 10\nhold_start = [\"qpso\"]",
         r"conditions\[0\]\.waypoints\[0\]\.hold_start\[0\] names state entry 'qpso'.*did you mean 'qpos'"),
    ],
)
def test_errors_name_the_key(tmp_path, old, new, message):
    with pytest.raises(ConfigError, match=message):
        load(variant(tmp_path, old, new))


def test_missing_sections_and_files(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text('name = "x"\n')
    with pytest.raises(ConfigError, match=r"model is missing"):
        load(path)
    with pytest.raises(ConfigError, match=r"does not exist"):
        load(tmp_path / "nope.toml")
    bad = variant(tmp_path, 'env = "Reacher-v5"', 'file = "missing.xml"')
    with pytest.raises(ConfigError, match=r"model\.file is 'missing\.xml'; no such file"):
        load(bad)


def test_cli_error_is_clear(tmp_path, capsys):
    bad = variant(tmp_path, "substeps = 2", "substep = 2")
    assert main(["train", "--task-file", str(bad), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "time.substep is not a known key; did you mean 'substeps'?" in err
    assert main(["train", "--task", "nav2d", "--task-file", str(REACHER)]) == 2
    assert "not both" in capsys.readouterr().err


# --------------------------------------------------------------------------- #
# Shapes, layout, physics
# --------------------------------------------------------------------------- #
def test_shapes_and_layout(task):
    assert (task.state_dim, task.action_dim, task.obs_dim, task.num_conditions, task.horizon) == (10, 2, 12, 4, 40)
    assert task.dt == pytest.approx(0.02)
    np.testing.assert_allclose(task.initial_state(0)[4:7], [0.21, 0.0, 0.01], atol=1e-12)
    np.testing.assert_allclose(task.targets[:, :2], [[0.106, 0.106], [-0.106, 0.106], [-0.106, -0.106], [0.106, -0.106]])
    assert task.state_layout["pos:tip"].tolist() == [4, 5, 6]
    assert task.condition_names()[0] == "north-east"
    np.testing.assert_array_equal(task.action_low, [-1, -1])


def test_rollout_cue_first_step_only_and_frozen_first_action(task):
    B = task.num_conditions
    r = rollout(task, np.arange(B), lambda t, x, o: np.ones((B, 2)))
    assert r.states.shape == (B, 40, 10) and r.observations.shape == (B, 40, 12)
    np.testing.assert_allclose(r.observations[:, 0, 10:], task.cues)
    assert not np.any(r.observations[:, 1:, 10:])
    # The first action has no effect: x_1 is x_0 in every condition.
    np.testing.assert_allclose(r.states[:, 1], r.states[:, 0])
    assert np.all(r.states[:, 2, 2:4] != 0)
    # The conditions differ only by the cue (and the target, not in the state).
    np.testing.assert_allclose(r.states[0], r.states[3])
    assert r.extras["points"].shape == (B, 40, 3) and r.extras["points_jacobian"].shape == (B, 40, 3, 10)


def test_jacobians_match_mj_jacsite(task):
    system = task.make_system(2)
    system.reset(np.array([0, 2]))
    rng = np.random.default_rng(0)
    for t in range(6):
        system.step(t, rng.uniform(-0.5, 0.5, (2, 2)))
    jac = system.extras()["points_jacobian"]
    model, data = task.model, mujoco.MjData(task.model)
    for b in range(2):
        data.qpos[:] = system.physics.qpos[b]
        data.qvel[:] = system.physics.qvel[b]
        mujoco.mj_forward(model, data)
        jp = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jp, None, model.site("tip").id)
        np.testing.assert_allclose(jac[b][:, :2], jp[:, :2], atol=1e-12)
        assert not np.any(jac[b][:, 2:])


def test_cost_and_metric(task):
    B = task.num_conditions
    r = rollout(task, np.arange(B), lambda t, x, o: np.zeros((B, 2)))
    d = task.distance(r.states, r.conditions)
    np.testing.assert_allclose(d, np.linalg.norm(r.states[:, -1, 4:7] - task.targets, axis=-1))
    assert not np.any(task.success(r.states, r.conditions))
    for m in range(B):
        sl = {k: v[m: m + 1] for k, v in r.extras.items()}
        e = task.cost(m).evaluate(r.states[m: m + 1], r.actions[m: m + 1], sl)
        np.testing.assert_allclose(task.cost(m).value(r.states[m: m + 1], r.actions[m: m + 1], sl), e.l)
        assert e.lx.shape == (1, 40, 10) and np.all(np.isfinite(e.lxx))
    k = task.initial_controller(0)
    assert k.K.shape == (40, 2, 10)


def test_observation_selection_and_cue_always(tmp_path):
    path = variant(tmp_path, 'state = ["qpos", "qvel", "pos:tip", "vel:tip"]\ncue = "first_step"',
                   'state = ["pos:tip", "qvel:joint1"]\ncue = "always"')
    task = load(path)
    assert task.obs_dim == 4 + 2
    r = rollout(task, np.arange(4), lambda t, x, o: np.full((4, 2), 0.2))
    np.testing.assert_allclose(r.observations[:, :, :3], r.states[:, :, 4:7])
    np.testing.assert_allclose(r.observations[:, :, 3], r.states[:, :, 3])
    np.testing.assert_allclose(r.observations[:, 5, 4:], task.cues)


def test_waypoints_set_the_cost_targets_before_their_step(tmp_path):
    """Condition 0's cost pulls the tip to a waypoint for t < 10, to where it
    started for 10 <= t < 20, to its target afterwards; the other conditions
    and the metric are unchanged."""
    path = variant(tmp_path, "targets = { tip = { body = \"target\" } }",
                   "targets = { tip = { body = \"target\" } }\n"
                   "[[conditions.waypoints]]\nuntil = 10\ntargets = { tip = [0.05, -0.02, 0.01] }\n"
                   "[[conditions.waypoints]]\nuntil = 20\ntargets = { tip = { site = \"tip\" } }")
    task, plain = load(path), load(REACHER)
    P = task.target_paths
    assert P.shape == (4, 40, 3)
    np.testing.assert_allclose(P[0, :10], np.broadcast_to([0.05, -0.02, 0.01], (10, 3)))
    np.testing.assert_allclose(P[0, 10:20], np.broadcast_to(task.initial_state(0)[4:7], (10, 3)))
    np.testing.assert_allclose(P[0, 20:], np.broadcast_to(task.targets[0], (20, 3)))
    np.testing.assert_allclose(P[1:], np.broadcast_to(task.targets[1:, None], (3, 40, 3)))
    np.testing.assert_allclose(task.targets, plain.targets)
    r = rollout(task, np.arange(4), lambda t, x, o: np.full((4, 2), 0.1))
    for m in range(4):
        sl = {k: v[m: m + 1] for k, v in r.extras.items()}
        with_waypoints = task.cost(m).value(r.states[m: m + 1], r.actions[m: m + 1], sl)[0]
        without = plain.cost(m).value(r.states[m: m + 1], r.actions[m: m + 1], sl)[0]
        if m == 0:  # the point terms differ where the waypoints hold, only there
            assert np.all(with_waypoints[1:20] != without[1:20])
            np.testing.assert_allclose(with_waypoints[20:], without[20:])
        else:
            np.testing.assert_allclose(with_waypoints, without)


def test_model_edits_per_condition(tmp_path):
    """A per-condition body edit makes one model variant per condition."""
    path = variant(tmp_path, "targets = { tip = { body = \"target\" } }",
                   "body_pos = { target = [0.2, 0.0, 0.01] }\ntargets = { tip = { body = \"target\", offset = [0.0, 0.0, 0.0] } }")
    task = load(path)
    assert len(task.models) == 4
    np.testing.assert_allclose(task.models[0].body("target").pos, [0.2, 0.0, 0.01])
    # target = body pos + slide displacement (qpos - ref): (0.2 + 0.106 - 0.1, 0 + 0.106 + 0.1)
    np.testing.assert_allclose(task.targets[0], [0.206, 0.206, 0.01], atol=1e-12)
    np.testing.assert_allclose(task.targets[1], [-0.106, 0.106, 0.01], atol=1e-12)


# --------------------------------------------------------------------------- #
# Gymnasium env, rendering, config
# --------------------------------------------------------------------------- #
def test_gymnasium_env(task):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID, file=str(REACHER))
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0, options={"condition": 2})
    assert obs.shape == (12,) and info["condition"] == 2
    np.testing.assert_allclose(obs[10:], task.cues[2])
    for t in range(task.horizon):
        obs, reward, term, trunc, info = env.step(np.zeros(2))
    assert trunc and not term and "success" in info and info["distance"] > 0.02
    env.close()


def test_render(tmp_path):
    env = gym.make(ENV_ID, file=str(REACHER), render_mode="rgb_array")
    env.reset(seed=0, options={"condition": 0})
    try:
        image = env.render()
    except RuntimeError as exc:  # no GL backend on this machine
        pytest.skip(str(exc))
    assert image.shape == (480, 480, 3) and image.dtype == np.uint8 and image.std() > 0
    env.close()


def test_config_reads_training_table(tmp_path):
    from memgps.tasks.registry import FILE_TASK_DEFAULTS

    config = resolve({"task": "mujoco", "task_options": {"file": str(REACHER)}, "method": "memory"})
    assert config.iterations == FILE_TASK_DEFAULTS["iterations"]  # no [training] table: the task-file defaults
    assert config.trajopt.min_step_mult == FILE_TASK_DEFAULTS["trajopt"]["min_step_mult"]
    path = tmp_path / "reacher.toml"
    path.write_text(REACHER.read_text() + "\n[training]\niterations = 12\nbadmm = { max_policy_weight = 1.0 }\n")
    config = resolve({"task": "mujoco", "task_options": {"file": str(path)}, "method": "memory"})
    assert config.iterations == 12 and config.badmm.max_policy_weight == 1.0 and config.memory.action_cost == 0.1
    config = resolve({"task": "mujoco", "task_options": {"file": str(path)}, "iterations": 3})
    assert config.iterations == 3


def test_smoke_train(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["train", "--task-file", str(REACHER), "--method", "memory", "--iterations", "1", "--samples", "2",
                 "--out", str(out), "--no-progress", "--no-plots"])
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert re.search(r"training mujoco/memory seed 0 for 1 iterations", text)
    assert (out / "results.json").is_file()


# --------------------------------------------------------------------------- #
# peg_sort as a file
# --------------------------------------------------------------------------- #
PEG_FILE = ROOT / "examples" / "peg_sort.toml"


def test_peg_sort_file_is_the_python_task():
    """Bit for bit: x_0, targets, teachers, rollouts, cost expansions, metric."""
    from memgps.tasks.registry import build_task

    a, b = build_task("peg_sort"), load(PEG_FILE)
    assert (b.state_dim, b.obs_dim, b.action_dim, b.horizon, b.dt) == (a.state_dim, a.obs_dim, a.action_dim, a.horizon, a.dt)
    np.testing.assert_array_equal(a.action_low, b.action_low)
    rng = np.random.default_rng(0)
    U = 5.0 * rng.standard_normal((a.horizon, 2, 7))
    ra = rollout(a, np.arange(2), lambda t, x, o: U[t])
    rb = rollout(b, np.arange(2), lambda t, x, o: U[t])
    np.testing.assert_array_equal(ra.states, rb.states)
    np.testing.assert_array_equal(ra.observations, rb.observations)
    np.testing.assert_array_equal(ra.extras["points_jacobian"], rb.extras["points_jacobian"])
    np.testing.assert_array_equal(a.distance(ra.states, ra.conditions), b.distance(rb.states, rb.conditions))
    assert a.success_threshold == b.success_threshold
    for m in range(2):
        np.testing.assert_array_equal(a.initial_state(m), b.initial_state(m))
        np.testing.assert_array_equal(a.targets[m], b.targets[m])
        ka, kb = a.initial_controller(m), b.initial_controller(m)
        np.testing.assert_array_equal(ka.K, kb.K)
        np.testing.assert_array_equal(ka.k, kb.k)
        ea = a.cost(m).evaluate(ra.states[m: m + 1], ra.actions[m: m + 1], {k: v[m: m + 1] for k, v in ra.extras.items()})
        eb = b.cost(m).evaluate(rb.states[m: m + 1], rb.actions[m: m + 1], {k: v[m: m + 1] for k, v in rb.extras.items()})
        for f in ("l", "lx", "lu", "lxx", "luu", "lux"):
            np.testing.assert_array_equal(getattr(ea, f), getattr(eb, f))


def test_peg_sort_file_resolves_to_the_same_run_settings():
    from memgps.experiments.config import to_dict

    a = to_dict(resolve({"task": "peg_sort", "method": "memory"}))
    b = to_dict(resolve({"task": "mujoco", "task_options": {"file": str(PEG_FILE)}, "method": "memory"}))
    for d in (a, b):
        d.pop("task"), d.pop("task_options")
    assert a == b


@pytest.mark.slow
def test_peg_sort_file_trains_like_the_python_task(tmp_path):
    """The same results.json numbers (3 iterations, memory, seed 0)."""
    import json

    runs = {}
    for name, flags in (("py", ["--task", "peg_sort"]), ("file", ["--task-file", str(PEG_FILE)])):
        out = tmp_path / name
        assert main(["train", *flags, "--method", "memory", "--iterations", "3", "--out", str(out),
                     "--no-progress", "--no-plots"]) == 0
        runs[name] = json.loads((out / "results.json").read_text())["iterations"]
    for ra, rb in zip(runs["py"], runs["file"]):
        for key in ("distance", "success", "sample_cost", "samples"):
            assert ra[key] == rb[key], key
