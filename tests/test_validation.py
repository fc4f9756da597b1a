"""Bad input gives one-line errors naming the setting, file or argument and
what is expected: settings at load (not in iteration 0), tasks,
environments, and misuse of the core."""

import math
import signal
from contextlib import contextmanager

import gymnasium as gym
import numpy as np
import pytest
from test_lqr import _problem

from memgps.algorithms.config import BADMMConfig, DynamicsConfig, MemoryConfig, TrajOptConfig
from memgps.algorithms.local_models import kl_step
from memgps.core.dynamics import LinearGaussianDynamics, fit_dynamics
from memgps.core.gmm import fit_gmm
from memgps.core.lqr import solve_kl_constrained
from memgps.experiments.cli import main as cli_main
from memgps.experiments.config import ConfigError, resolve
from memgps.policies import PolicyConfig
from memgps.tasks.nav2d import Nav2DTask
from memgps.tasks.pointmass import PointMassTask


@contextmanager
def no_hang(seconds: int = 20):
    """Fail instead of hanging (the NaN warm start used to loop forever)."""

    def timeout(signum, frame):
        raise AssertionError(f"did not return within {seconds} s")

    previous = signal.signal(signal.SIGALRM, timeout)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def one_line_error(capsys, argv) -> str:
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


# --------------------------------------------------------------------------- #
# Settings, at load
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "toml, message",
    [
        ("[memory]\naction_cost = nan", "memory.action_cost must be a finite number; got nan"),
        ("[memory]\naction_cost = -1.0", "memory.action_cost must be a finite number >= 0; got -1.0"),
        ("[memory]\ninitial_action_var = inf", "memory.initial_action_var must be a finite number; got inf"),
        ("[dynamics]\nregularization = nan", "dynamics.regularization must be a finite number; got nan"),
        ("[dynamics]\nregularization = -inf", "dynamics.regularization must be a finite number; got -inf"),
        ("[policy]\nlearning_rate = nan", "policy.learning_rate must be a finite number; got nan"),
        ("[policy]\nlearning_rate = 0.0", "policy.learning_rate must be a finite number > 0; got 0.0"),
        ("[badmm]\nent_reg_schedule = [1e-3, nan]", "badmm.ent_reg_schedule[1] must be a finite number; got nan"),
        ("[badmm]\npolicy_dual_rate = inf", "badmm.policy_dual_rate must be a finite number; got inf"),
        ("[badmm]\npolicy_dual_rate = nan", "badmm.policy_dual_rate must be a finite number; got nan"),
        ("[trajopt]\nkl_step = inf", "trajopt.kl_step must be a finite number; got inf"),
        ("[trajopt]\neta_min = 1.0\neta_max = 0.5", "trajopt.eta_max must be > eta_min (1.0); got 0.5"),
        ("seed = -1", "seed must be an integer >= 0 and <= 4294967295; got -1"),
        ('task = "pointmass"\n[task_options]\nhorizon = 0', "task 'pointmass': task_options.horizon must be an integer >= 2; got 0"),
        ('task = "pointmass"\n[task_options]\nhorizon = 1', "task 'pointmass': task_options.horizon must be an integer >= 2; got 1"),
        ('task = "pointmass"\n[task_options]\ndt = -0.05', "task 'pointmass': task_options.dt must be a finite number > 0"),
        ("[task_options]\ndt = 0.0", "task 'nav2d': task_options.dt must be a finite number > 0; got 0.0"),
        ("[task_options]\ndt = -1.0", "task 'nav2d': task_options.dt must be a finite number > 0; got -1.0"),
        ("[task_options]\ndt = nan", "task 'nav2d': task_options.dt must be a finite number; got nan"),
    ],
)
def test_bad_settings_are_one_line_errors_at_load(capsys, toml_file, toml, message):
    err = one_line_error(capsys, ["config", "--config", str(toml_file(toml))])
    assert message in err


def test_negative_seed_flag(capsys):
    assert "seed must be an integer >= 0 and <= 4294967295; got -1" in one_line_error(capsys, ["train", "--seed", "-1", "--out", "unused"])


def test_non_utf8_config_file(capsys, tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('[policy]\n# r\xe9glage\nlearning_rate = 1e-3\n'.encode("latin-1"))
    err = one_line_error(capsys, ["config", "--config", str(path)])
    assert "latin1.toml" in err and "is not UTF-8 text" in err


def test_config_file_that_is_a_folder(capsys, tmp_path):
    assert "is a folder, not a file" in one_line_error(capsys, ["config", "--config", str(tmp_path)])


def test_the_config_files_task_wins_over_the_default_and_the_flag_over_both(capsys, toml_file):
    path = str(toml_file('task = "pointmass"\n'))
    assert cli_main(["config", "--config", path]) == 0
    assert 'task = "pointmass"' in capsys.readouterr().out
    assert cli_main(["config", "--config", path, "--task", "nav2d"]) == 0
    assert 'task = "nav2d"' in capsys.readouterr().out
    assert cli_main(["config"]) == 0
    assert 'task = "nav2d"' in capsys.readouterr().out  # the default without a file


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: MemoryConfig(action_cost=math.nan), "MemoryConfig.action_cost must be a finite number; got nan"),
        (lambda: DynamicsConfig(regularization=math.nan), "DynamicsConfig.regularization must be a finite number"),
        (lambda: BADMMConfig(policy_dual_rate=math.nan), "BADMMConfig.policy_dual_rate must be a finite number"),
        (lambda: BADMMConfig(ent_reg_schedule=(1e-3, math.inf)), "BADMMConfig.ent_reg_schedule must be a finite number"),
        (lambda: TrajOptConfig(kl_step=math.inf), "TrajOptConfig.kl_step must be a finite number"),
        (lambda: TrajOptConfig(eta_min=2.0, eta_max=1.0), r"TrajOptConfig.eta_max must be > eta_min \(2.0\); got 1.0"),
        (lambda: PolicyConfig(learning_rate=math.nan), "PolicyConfig.learning_rate must be a finite number; got nan"),
    ],
)
def test_settings_built_in_python_are_checked_too(build, name):
    with pytest.raises(ValueError, match=name):
        build()


# --------------------------------------------------------------------------- #
# Tasks and environments
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: PointMassTask(horizon=1), "horizon must be an integer >= 2; got 1"),
        (lambda: PointMassTask(horizon=2.5), "horizon must be an integer >= 2"),
        (lambda: PointMassTask(dt=-0.05), "dt must be a finite number > 0; got -0.05"),
        (lambda: PointMassTask(action_weight=math.nan), "action_weight must be a finite number >= 0"),
        (lambda: Nav2DTask(dt=0.0), "dt must be a finite number > 0; got 0.0"),
        (lambda: Nav2DTask(dt=math.nan), "dt must be a finite number > 0; got nan"),
        (lambda: Nav2DTask(horizon=7), "horizon must be an even number"),
    ],
)
def test_bad_task_settings(make, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        make()


@pytest.mark.parametrize("condition", [1.9, 1.0, True, -1, 4, "1"])
def test_reset_condition_must_be_an_integer_in_range(condition):
    env = gym.make("memgps/Nav2D-v0")
    with pytest.raises(ValueError, match=r"options\['condition'\] must be an integer in \[0, 4\)"):
        env.reset(options={"condition": condition})


def test_reset_condition_accepts_numpy_integers():
    env = gym.make("memgps/Nav2D-v0")
    _, info = env.reset(options={"condition": np.int64(2)})
    assert info["condition"] == 2


# --------------------------------------------------------------------------- #
# Core misuse
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"eta0": math.nan}, "eta0 must be finite and > 0"),
        ({"eta0": np.array([1.0, math.nan, 1.0])}, "eta0 must be finite and > 0 for every condition; got nan for condition 1"),
        ({"eta_min": 0.0}, "eta_min must be finite and > 0"),
        ({"eta_min": 1e3, "eta_max": 1.0}, "eta_min must be < eta_max"),
        ({"eta_max": math.inf}, "eta_max must be finite and > 0"),
        ({"kl_target": np.ones(2)}, r"kl_target must be a scalar or have one entry per condition, shape \(3,\); got shape \(2,\)"),
        ({"kl_target": math.inf}, "kl_target must be finite and > 0"),
        ({"kl_target": 0.0}, "kl_target must be finite and > 0"),
        ({"tol": math.nan}, "tol must be finite and > 0"),
        ({"max_iterations": 0}, "max_iterations must be >= 1"),
    ],
)
def test_kl_constrained_solver_rejects_bad_arguments_without_hanging(kwargs, message):
    dyn, cost, ref = _problem(20, B=3)
    args = {"kl_target": 1.0, **kwargs}
    with no_hang(), pytest.raises(ValueError, match=message):
        solve_kl_constrained(cost, dyn, ref, **args)


def test_nan_eta_through_the_algorithms_kl_step():
    dyn, cost, ref = _problem(21, B=2)
    with no_hang(), pytest.raises(ValueError, match="eta0 must be finite"):
        kl_step(TrajOptConfig(), cost, dyn, ref, np.ones(2), np.array([1.0, math.nan]))


@pytest.mark.parametrize("which", ["negative", "indefinite", "asymmetric", "x0"])
def test_dynamics_covariance_must_be_positive_semi_definite(which):
    dyn, cost, ref = _problem(22, B=1)
    covar, x0_covar = dyn.covar.copy(), dyn.x0_covar.copy()
    if which == "negative":
        covar[0, 3] = -covar[0, 3]
    elif which == "indefinite":
        covar[0, 3, 0, 1] = covar[0, 3, 1, 0] = 1.0  # diagonal 1e-2: eigenvalues of +-1
    elif which == "asymmetric":
        covar[0, 3, 0, 1] = 1e-3
    else:
        x0_covar[0] = -x0_covar[0]
    bad = LinearGaussianDynamics(dyn.Fm, dyn.fv, covar, dyn.x0_mean, x0_covar)
    field = "x0_covar" if which == "x0" else "covar"
    expected = "symmetric" if which == "asymmetric" else "positive semi-definite"
    with pytest.raises(ValueError, match=f"dynamics.{field} must be {expected}"):
        solve_kl_constrained(cost, bad, ref, kl_target=1.0)


@pytest.mark.parametrize(
    "Z, kwargs, message",
    [
        (np.zeros((0, 3)), {}, r"at least one point and one dimension; got shape \(0, 3\)"),
        (np.zeros((10, 0)), {}, r"at least one point and one dimension; got shape \(10, 0\)"),
        (np.zeros(5), {}, r"must be \(N, D\)"),
        (np.ones((10, 2)), {"reg": -1.0}, "reg must be finite and >= 0; got -1.0"),
        (np.ones((10, 2)), {"reg": math.nan}, "reg must be finite and >= 0"),
    ],
)
def test_fit_gmm_rejects_bad_input(Z, kwargs, message):
    with pytest.raises(ValueError, match=message):
        fit_gmm(Z, 2, np.random.default_rng(0), **kwargs)


def test_fit_gmm_with_zero_reg_still_gives_positive_definite_factors():
    Z = np.repeat(np.random.default_rng(0).normal(size=(3, 2)), 10, axis=0)  # three repeated points
    gmm = fit_gmm(Z, 3, np.random.default_rng(0), reg=0.0)
    assert np.all(np.linalg.eigvalsh(gmm.covars) >= 0)
    assert np.all(np.isfinite(gmm.chol))


def test_fit_dynamics_on_identical_samples_needs_regularization():
    rng = np.random.default_rng(0)
    X = np.repeat(rng.normal(size=(1, 6, 3)), 4, axis=0)
    U = np.repeat(rng.normal(size=(1, 6, 2)), 4, axis=0)
    with pytest.raises(ValueError, match=r"singular \(regularization=0.0, without a prior\).*use regularization > 0"):
        fit_dynamics(X, U, regularization=0.0)
    assert np.all(np.isfinite(fit_dynamics(X, U, regularization=1e-6).Fm))
    with pytest.raises(ValueError, match="regularization must be finite and >= 0"):
        fit_dynamics(X, U, regularization=-1.0)


def test_config_errors_are_config_errors():
    with pytest.raises(ConfigError):
        resolve({"trajopt": {"kl_step": math.inf}})
