"""Issue 28: bad input is one line naming the setting, argument or file and
what is expected (rc 2 from the CLI, before anything runs), never a
traceback or an internal message; and nothing a user sets is dropped
without a word."""

import json
import os
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from test_validation import one_line_error

from memgps.core.memory import MemoryLayout
from memgps.core.state import load_tree
from memgps.errors import ConfigError, RunFolderError
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import resolve
from memgps.experiments.evaluation import TrainedPolicy, rollout_policy_in_env, run_folder_argument
from memgps.settings import read_toml

EXAMPLES = Path(__file__).parent.parent / "examples"


def task_file(tmp_path: Path, training: str = "", name: str = "cue.toml") -> Path:
    """examples/reacher_cue.toml with its [training] table replaced by ``training``."""
    text = (EXAMPLES / "reacher_cue.toml").read_text()
    head, _, _ = text.partition("\n[training]")
    path = tmp_path / name
    path.write_text(f"{head}\n[training]\niterations = 2\n{training}\n")
    return path


# --------------------------------------------------------------------------- #
# Item 10: values that overflow at run time are refused at load
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "toml, message",
    [
        ("[trajopt]\nkl_step = 1e308", "trajopt.kl_step must be at most 1e6"),
        ("[trajopt]\nmax_step_mult = 1e308", "trajopt.max_step_mult must be at most 1e6"),
        ("[policy]\nlearning_rate = 1e300", "policy.learning_rate must be at most 1 "),
        ("[policy]\ninit_weight_std = 1e10", "policy.init_weight_std must be at most 1 "),
        ("[policy]\nmemory_input_scale = 1e10", "policy.memory_input_scale must be at most 1000 "),
        ("[sampling]\nsmooth_noise_sigma = 1e10", "sampling.smooth_noise_sigma must be at most 1000"),
        ("[memory]\ninitial_action_var = 1e100", "memory.initial_action_var must be at most 1e6"),
        ("[memory]\nnoise_var = 1e100", "memory.noise_var must be at most 1e6"),
        ("[dynamics]\nprior_strength = 1e308", "dynamics.prior_strength must be at most 1e6"),
        ("[dynamics]\ninitial_state_var = 1e308", "dynamics.initial_state_var must be at most 1e6"),
        ("[badmm]\npolicy_dual_rate = 1e308", "badmm.policy_dual_rate must be at most 1000 "),
        ("[badmm.policy_prior]\nstrength = 1e308", "badmm.policy_prior.strength must be at most 1e6"),
        ('method = "rwr"\n[rwr]\nvariance_floor = 10.0', "rwr.variance_floor must be at most 1 "),
        ('task = "pointmass"\n[task_options]\ndt = 1e10', "task 'pointmass': task_options.dt must be at most 1 "),
        ("[task_options]\ndt = 1e10", "task 'nav2d': task_options.dt must be at most 1 "),
    ],
)
def test_values_that_overflow_in_a_run_are_refused_at_load(capsys, toml_file, toml, message):
    err = one_line_error(capsys, ["config", "--config", str(toml_file(toml))])
    assert message in err and "; got " in err


def test_the_bounds_themselves_are_accepted():
    resolve({"trajopt": {"kl_step": 1e6, "max_step_mult": 1e6}, "sampling": {"smooth_noise_sigma": 1000.0},
             "memory": {"initial_action_var": 1e6, "noise_var": 1e6},
             "dynamics": {"prior_strength": 1e6, "initial_state_var": 1e6},
             "badmm": {"policy_dual_rate": 1e3, "policy_prior": {"strength": 1e6}},
             "policy": {"learning_rate": 1.0, "init_weight_std": 1.0, "memory_input_scale": 1e3}})
    resolve({"method": "rwr", "rwr": {"variance_floor": 1.0}, "task_options": {"dt": 1.0}})
    resolve({"task": "pointmass", "task_options": {"dt": 1.0}})


# --------------------------------------------------------------------------- #
# Item 12: settings that were dropped without a message
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("line", ['task = "nav2d"', 'task_options = { file = "other.toml" }'])
def test_a_task_files_training_table_cannot_set_the_task(capsys, tmp_path, line):
    err = one_line_error(capsys, ["config", "--task-file", str(task_file(tmp_path, line))])
    assert "cue.toml" in err and f"training.{line.split()[0]} cannot be set by a task file's [training] table" in err


def test_a_per_method_table_in_training_is_an_error_naming_the_file(capsys, tmp_path):
    err = one_line_error(capsys, ["config", "--task-file", str(task_file(tmp_path, "[training.methods.memroy]\niterations = 3"))])
    assert "cue.toml" in err and "training.methods is not a known key" in err and "no per-method tables" in err


@pytest.mark.parametrize(
    "training, message",
    [
        ("itrations = 3", "training.itrations is not a known key; did you mean 'iterations'?"),
        ("[training.memroy]\ndim = 3", "training.memroy is not a known key; did you mean 'memory'?"),
        ("[training.memory]\ndmi = 3", "training.memory.dmi is not a known key; did you mean 'dim'?"),
    ],
)
def test_a_typo_in_training_names_the_file_and_the_table(capsys, tmp_path, training, message):
    err = one_line_error(capsys, ["config", "--task-file", str(task_file(tmp_path, training))])
    assert "task file" in err and "cue.toml" in err and message in err


def test_task_file_flag_refuses_a_config_files_task_options(capsys, tmp_path, toml_file):
    config = toml_file("[task_options]\nconditions = []\n")
    err = one_line_error(capsys, ["config", "--task-file", str(task_file(tmp_path)), "--config", str(config)])
    assert "--task-file replaces the task_options of --config" in err and config.name in err


# --------------------------------------------------------------------------- #
# Item 14: tracebacks that are one line now
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "toml, message",
    [
        ("task_options = 3", "task_options must be a table"),
        ("task_options = [1, 2]", "task_options must be a table"),
        ('task_options = "s"', "task_options must be a table"),
        ('method = ["memory"]', "method must be a string"),
        ('task = ["nav2d"]', "task must be a string"),
        ('task = "peg_sort"\n[task_options]\ncost_config = {foo = 1}', "task 'peg_sort': task_options.cost_config.foo is not a known key"),
        ('task = "peg_sort"\n[task_options]\ncost_config = 3', "task 'peg_sort': task_options.cost_config must be a table; got 3"),
        ('[task_options]\nstarts = "abc"', "task 'nav2d': task_options.starts must be a list; got 'abc'"),
    ],
)
def test_wrong_types_at_the_top_of_a_config_file(capsys, toml_file, toml, message):
    assert message in one_line_error(capsys, ["config", "--config", str(toml_file(toml))])


FREE_JOINT_MODEL = """<mujoco>
  <worldbody>
    <body name="arm">
      <joint name="j0" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 0.1 0 0" size="0.01"/>
      <site name="tip" pos="0.1 0 0"/>
    </body>
    <body name="ball" pos="0.2 0 0"><freejoint name="ball_free"/><geom type="sphere" size="0.01"/></body>
  </worldbody>
  <actuator><motor joint="j0"/></actuator>
</mujoco>
"""

SMALL_TASK = """name = "small"
[model]
{model}
joints = ["j0"]
[time]
horizon = 10
[state]
sites = ["tip"]
[[conditions]]
qpos = [0.0]
targets = {{ tip = [0.1, 0.0, 0.0] }}
[[cost.points]]
sites = ["tip"]
[metric]
site = "tip"
threshold = 0.02
"""


def test_a_free_joint_is_refused_first_naming_it(capsys, tmp_path):
    (tmp_path / "free.xml").write_text(FREE_JOINT_MODEL)
    (tmp_path / "free.toml").write_text(SMALL_TASK.format(model='file = "free.xml"'))
    err = one_line_error(capsys, ["config", "--task-file", str(tmp_path / "free.toml")])
    assert "model has a free joint 'ball_free': free and ball joints are not supported" in err
    assert "qpos" not in err.split("supported")[0]


@pytest.mark.parametrize("env_id", ["CarRacing-v3", "LunarLander-v3", "memgps/MujocoTask-v0"])
def test_model_env_that_is_not_a_mujoco_env(capsys, tmp_path, env_id):
    (tmp_path / "env.toml").write_text(SMALL_TASK.format(model=f'env = "{env_id}"'))
    err = one_line_error(capsys, ["config", "--task-file", str(tmp_path / "env.toml")])
    assert f"model.env is '{env_id}', which is not a Gymnasium MuJoCo env" in err


def fake_run(folder: Path, **changes) -> Path:
    """A run folder with a small results.json (no rollouts: no task is built)."""
    folder.mkdir(exist_ok=True)
    rows = [{"iteration": i, "samples": 20 * (i + 1), "distance": [1.0 / (i + 1), None], "sample_cost": [3.0, 2.0],
             "success": [False, False]} for i in range(2)]
    results = {"task": "nav2d", "method": "memory", "seed": 0, "status": "complete", "conditions": ["a", "b"],
               "thresholds": [0.1, 0.1], "iterations": rows, "final": {"distance": [0.5, None], "success": [False, False]}}
    results.update(changes)
    (folder / "results.json").write_text(json.dumps(results))
    return folder


def test_plot_draws_null_numbers_as_gaps(capsys, tmp_path):
    assert cli_main(["plot", str(fake_run(tmp_path / "run"))]) == 0
    assert (tmp_path / "run" / "distance_vs_samples.png").is_file()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"iterations": [{"samples": 20, "sample_cost": [1.0, 2.0]}]}, "iterations[0].distance must be a list of one or more numbers, one per condition; is missing"),
        ({"iterations": [{"samples": 20, "distance": "far", "sample_cost": [1.0]}]}, "iterations[0].distance must be a list"),
        ({"iterations": [{"samples": 20, "distance": [1.0, 2.0], "sample_cost": [1.0]}]}, "iterations[0].sample_cost must be a list of 2 numbers"),
        ({"iterations": [{"distance": [1.0], "sample_cost": [1.0]}]}, "iterations[0].samples must be a number; is missing"),
        ({"iterations": [7]}, "iterations[0] must be a table; got 7"),
        ({"final": 3}, "final must be a table; got 3"),
        ({"thresholds": "abc"}, "thresholds must be a list of numbers"),
        ({"seed": "zero"}, "seed must be an integer"),
    ],
)
def test_plot_of_a_damaged_results_file(capsys, tmp_path, change, message):
    err = one_line_error(capsys, ["plot", str(fake_run(tmp_path / "run", **change))])
    assert "results.json" in err and message in err and "damaged" in err


def test_plot_into_a_folder_it_cannot_write(capsys, tmp_path):
    run = fake_run(tmp_path / "run")
    (run / "distance_vs_samples.png").mkdir()  # what a write that fails looks like, also to root
    err = one_line_error(capsys, ["plot", str(run)])
    assert "distance_vs_samples.png cannot be written" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_plot_in_a_read_only_folder(capsys, tmp_path):
    run = fake_run(tmp_path / "run")
    run.chmod(0o555)
    try:
        err = one_line_error(capsys, ["plot", str(run)])
    finally:
        run.chmod(0o755)
    assert "cannot be written" in err


# --------------------------------------------------------------------------- #
# Item 15: files that are not memgps files are never loaded unsafely
# --------------------------------------------------------------------------- #
def test_random_bytes_as_a_state_file(tmp_path):
    path = tmp_path / "checkpoint.npz"
    path.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(ValueError) as info:
        load_tree(path)
    text = str(info.value)
    assert "checkpoint.npz is not a memgps state file, or is damaged" in text and "must not be loaded unsafely" in text
    assert "allow_pickle" not in text


def test_an_object_array_in_a_state_file(tmp_path):
    path = tmp_path / "state.npz"
    np.savez(path, a=np.array([object()], dtype=object))
    with pytest.raises(ValueError, match="holds an object array.*must not be loaded unsafely") as info:
        load_tree(path)
    assert "allow_pickle" not in str(info.value)


def test_resume_from_random_bytes(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    assert cli_main(["config", "--iterations", "2"]) == 0
    (run / "config.toml").write_text(capsys.readouterr().out)
    (run / "checkpoint.npz").write_bytes(np.random.default_rng(1).bytes(300))
    err = one_line_error(capsys, ["train", "--resume", str(run), "--no-progress", "--no-plots"])
    assert "checkpoint.npz is not a memgps state file" in err and "allow_pickle" not in err


class _Payload:
    def __reduce__(self):
        return (os.system, ("true",))


@pytest.mark.parametrize("content", ["module", "code"])
def test_a_blocked_pickle_in_a_legacy_policy_file(tmp_path, content):
    torch = pytest.importorskip("torch")
    from memgps.policies.files import load_policy_file

    path = tmp_path / "policy.pt"
    torch.save({"net": torch.nn.Linear(2, 2)} if content == "module" else {"x": _Payload()}, path)
    with pytest.raises(ValueError) as info:
        load_policy_file(path)
    text = str(info.value)
    assert "policy.pt is not a memgps policy file, or is damaged" in text and "must not be loaded unsafely" in text
    assert "weights_only" not in text and "trust" not in text and "\n" not in text
    assert ("Unsupported global" if content == "module" else "posix.system") in text


# --------------------------------------------------------------------------- #
# Item 16: small messages
# --------------------------------------------------------------------------- #
def test_a_config_file_with_a_byte_order_mark(capsys, tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbfseed = 3\n")
    assert cli_main(["config", "--config", str(path)]) == 0
    assert "seed = 3" in capsys.readouterr().out


def test_a_pipe_as_config_file_or_task_file(capsys, tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    assert "is not a regular file" in one_line_error(capsys, ["config", "--config", str(fifo)])
    assert "--task-file" in one_line_error(capsys, ["config", "--task-file", str(fifo)])
    with pytest.raises(ConfigError, match="is not a regular file"):
        read_toml(fifo, "task file")


def test_task_mujoco_without_a_file(capsys):
    err = one_line_error(capsys, ["config", "--task", "mujoco"])
    assert "--task mujoco needs task_options.file" in err and "--task-file FILE" in err


def test_a_file_where_a_run_folder_is_expected(capsys, tmp_path):
    run = fake_run(tmp_path / "run")
    (run / "policy.npz").write_bytes(b"")
    with pytest.raises(RunFolderError, match=r"policy.npz' is a file: give the run folder \(.*run'\)"):
        run_folder_argument(run / "policy.npz")
    assert run_folder_argument(run) == run
    assert "is a file: give the run folder" in one_line_error(capsys, ["plot", str(run / "results.json")])


def test_an_action_of_the_wrong_shape(capsys):
    env = gym.make("memgps/Nav2D-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape("action must have shape (2,) (this task has 2 action dimensions); got shape (3,)")):
        env.step([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="action must be 2 numbers"):
        env.step(["left", "right"])


class _ZeroNetwork:
    """A stand-in for a trained network: zero actions."""

    variance = np.ones(2)

    def __init__(self, layout):
        self.layout = layout

    def initial_state(self, batch):
        return None

    def step(self, obs, hidden):
        return np.zeros((len(obs), self.layout.aug_action_dim)), hidden


def _policy(task_name: str, obs_dim: int) -> TrainedPolicy:
    layout = MemoryLayout(4, obs_dim, 2, 0)
    return TrainedPolicy(_ZeroNetwork(layout), layout, task_name)


def test_a_policy_in_another_tasks_env():
    env = gym.make("memgps/Nav2D-v0")
    assert np.isfinite(rollout_policy_in_env(_policy("nav2d", 3), env, condition=0).distance)
    with pytest.raises(ValueError, match="runs task 'nav2d', but this policy was trained on task 'pointmass'.*memgps/PointMass-v0"):
        rollout_policy_in_env(_policy("pointmass", 3), env, condition=0)


def test_a_policy_in_an_env_that_is_not_a_memgps_env():
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="env 'CartPole-v1' is not a memgps env.*memgps/Nav2D-v0"):
        rollout_policy_in_env(_policy("nav2d", 3), env, condition=0)





def test_a_task_file_policy_in_the_env_of_another_task_file(tmp_path):
    reacher = Path(__file__).resolve().parents[1] / "examples" / "reacher_cue.toml"
    renamed = tmp_path / "other.toml"
    renamed.write_text(reacher.read_text().replace('name = "reacher_cue"', 'name = "other_reach"', 1))
    env = gym.make("memgps/MujocoTask-v0", file=str(reacher))
    task = env.unwrapped.task
    layout = MemoryLayout(task.state_dim, task.obs_dim, task.action_dim, 0)
    policy = TrainedPolicy(_ZeroNetwork(layout), layout, "mujoco", "reacher_cue")
    assert np.isfinite(rollout_policy_in_env(policy, env, condition=0).distance)
    other = gym.make("memgps/MujocoTask-v0", file=str(renamed))  # the same shapes, another task
    with pytest.raises(ValueError, match="runs the task file 'other_reach', but this policy was trained on "
                                         "the task file 'reacher_cue'"):
        rollout_policy_in_env(policy, other, condition=0)
