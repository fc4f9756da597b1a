"""Memory-state augmentation, controller initialization, and the core's imports."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from memgps.algorithms.config import MemoryConfig
from memgps.core.costs import ActionCost, StateCost, quadratize
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.initialization import double_integrator_guess, init_lqr, init_pd
from memgps.core.lingauss import LinearGaussianController, sample_noise
from memgps.core.lqr import forward_pass
from memgps.core.memory import MemoryLayout, augment_cost, augment_dynamics, memory_rollout, pad_controller
from memgps.errors import ConfigError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


CORE_TESTS = ("test_lqr.py", "test_costs.py", "test_dynamics.py", "test_core_equivalence.py")
"""The tests of the numeric core alone."""
NOT_AGAIN = "not test_fuzz_the_kl_constrained_solver and not test_the_compiled_recursions_are_bit_for_bit"
"""The two slowest core tests (2.5 s of the 6), left out of the run without
torch: they call the same core functions as the others, so they add no
import and no code path that the rest of the core's tests do not run."""

# One fresh interpreter for the two tests below (each start costs about a second): it imports the
# core and reports which of torch and mujoco came with it, then makes `import torch` fail and runs
# the core's tests. The core is imported before torch is blocked: when the first test passes, no
# torch came with it, so the second runs the core as an interpreter without torch would load it.
FRESH_INTERPRETER = """\
import sys
import memgps.core
print("imported with the core:", [m for m in ("torch", "mujoco") if m in sys.modules])
sys.stdout.flush()
sys.modules["torch"] = None
import pytest
sys.exit(pytest.main(["-q", "-p", "no:cacheprovider", *sys.argv[1:]]))
"""


@pytest.fixture(scope="module")
def fresh_interpreter():
    here = Path(__file__).parent
    return subprocess.run([sys.executable, "-c", FRESH_INTERPRETER, "-k", NOT_AGAIN, *[str(here / f) for f in CORE_TESTS]],
                          cwd=here.parent, capture_output=True, text=True, timeout=600)


def test_core_imports_neither_torch_nor_mujoco(fresh_interpreter):
    out = fresh_interpreter
    assert out.stdout.startswith("imported with the core: []\n"), out.stdout[:3000] + out.stderr[-2000:]


def test_the_core_tests_pass_without_torch(fresh_interpreter):
    """In a fresh interpreter where ``import torch`` fails, the core's tests
    run and pass: the core needs NumPy and SciPy only."""
    out = fresh_interpreter
    assert out.returncode == 0 and " passed" in out.stdout, out.stdout[-3000:] + out.stderr[-2000:]


def _physical(rng, dX=3, dU=2, T=6):
    Fm = 0.5 * rng.normal(size=(T, dX, dX + dU))
    fv = rng.normal(size=(T, dX))
    covar = np.broadcast_to(0.01 * np.eye(dX), (T, dX, dX)).copy()
    return LinearGaussianDynamics(Fm, fv, covar, rng.normal(size=dX), 0.01 * np.eye(dX))


def test_augmented_dynamics_move_memory_by_the_memory_action():
    rng = np.random.default_rng(0)
    layout = MemoryLayout(state_dim=3, obs_dim=2, action_dim=2, memory_dim=4)
    phys = _physical(rng)
    aug = augment_dynamics(phys, layout)
    x, h = rng.normal(size=3), rng.normal(size=4)
    u, a = rng.normal(size=2), rng.normal(size=4)
    y = np.concatenate([x, h, u, a])
    nxt = aug.Fm[2] @ y + aug.fv[2]
    np.testing.assert_allclose(nxt[:3], phys.Fm[2] @ np.concatenate([x, u]) + phys.fv[2])
    np.testing.assert_allclose(nxt[3:], h + a)
    np.testing.assert_allclose(aug.covar[2, 3:, 3:], 1e-6 * np.eye(4))
    np.testing.assert_allclose(aug.covar[2, :3, :3], phys.covar[2])
    np.testing.assert_allclose(aug.x0_mean[3:], 0.0)
    assert aug.Fm.shape == (6, 7, 13)


def test_padded_controller_keeps_the_physical_marginals():
    rng = np.random.default_rng(1)
    layout = MemoryLayout(state_dim=3, obs_dim=3, action_dim=2, memory_dim=2)
    phys_dyn = _physical(rng)
    ctrl = init_pd(np.zeros(3), 2, 6, init_var=0.5, pos_gains=0.3, num_positions=2)
    aug_ctrl = pad_controller(ctrl, layout, memory_action_var=0.1)
    m_phys = forward_pass(ctrl, phys_dyn)
    m_aug = forward_pass(aug_ctrl, augment_dynamics(phys_dyn, layout))
    idx = layout.y_physical_index()
    np.testing.assert_allclose(m_aug.mean[:, idx], m_phys.mean, atol=1e-12)
    np.testing.assert_allclose(m_aug.covar[:, idx[:, None], idx[None, :]], m_phys.covar, atol=1e-12)
    # Memory actions are noise of the requested variance.
    np.testing.assert_allclose(np.diagonal(aug_ctrl.covar[:, 2:, 2:], axis1=1, axis2=2), 0.1)


def test_augmented_cost_charges_memory_actions_only():
    rng = np.random.default_rng(2)
    layout = MemoryLayout(state_dim=2, obs_dim=2, action_dim=1, memory_dim=2)
    X, U = rng.normal(size=(3, 4, 2)), rng.normal(size=(3, 4, 1))
    cost = StateCost(indices=[0, 1], target=[1.0, 0.0]) + ActionCost(weights=0.5)
    q = augment_cost(quadratize(cost.evaluate(X, U), X, U), layout, memory_action_weight=0.01)
    assert q.C.shape == (4, 7, 7)
    np.testing.assert_allclose(np.diag(q.C[0])[[2, 3]], 0.0)  # memory states are free
    np.testing.assert_allclose(np.diag(q.C[0])[[5, 6]], 0.01)


def test_memory_rollout_integrates_actions():
    A = np.ones((2, 4, 3))
    H = memory_rollout(np.zeros((2, 3)), A)
    np.testing.assert_allclose(H[:, :, 0], [[0, 1, 2, 3]] * 2)


def test_init_lqr_holds_a_double_integrator_at_x0():
    dU, T, dt = 2, 50, 0.05
    x0 = np.array([0.3, -0.2, 0.0, 0.0])
    ctrl = init_lqr(x0, dU, T, dt, init_var=0.1, stiffness=10.0)
    Fm, fv = double_integrator_guess(4, dU, dt, T)
    dyn = LinearGaussianDynamics(Fm, fv, np.zeros((T, 4, 4)), x0 + np.array([0.1, 0.1, 0, 0]), np.zeros((4, 4)))
    m = forward_pass(ctrl, dyn)
    # Started 0.1 off, the LQR stabilizer pulls the positions back to x0.
    assert np.abs(m.mean[-1, :2] - x0[:2]).max() < 0.02
    assert np.linalg.eigvalsh(ctrl.covar).max() <= 0.1 + 1e-12


def test_init_pd_gains():
    ctrl = init_pd(np.array([1.0, 2.0, 0.0, 0.0]), 2, 3, init_var=2.0, pos_gains=5.0, vel_gains_mult=0.1)
    np.testing.assert_allclose(ctrl.K[0], [[-5, 0, -0.5, 0], [0, -5, 0, -0.5]])
    np.testing.assert_allclose(ctrl.act(0, np.array([[1.0, 2.0, 0.0, 0.0]])), [[0.0, 0.0]])
    np.testing.assert_allclose(ctrl.covar, 2.0 * np.broadcast_to(np.eye(2), (3, 2, 2)))


def test_smoothed_noise_is_unit_variance_and_correlated_in_time():
    rng = np.random.default_rng(3)
    n = sample_noise(rng, (200, 100, 2), smooth_sigma=2.0)
    np.testing.assert_allclose(n.std(axis=1), 1.0)  # each series renormalized over time
    lag1 = np.mean(n[:, 1:] * n[:, :-1])
    assert lag1 > 0.8
    white = sample_noise(np.random.default_rng(3), (200, 100, 2))
    assert abs(np.mean(white[:, 1:] * white[:, :-1])) < 0.02


def test_controller_factorizations_agree():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 3, 3))
    S = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    c = LinearGaussianController.from_covariance(np.zeros((5, 3, 2)), np.zeros((5, 3)), S)
    np.testing.assert_allclose(c.chol @ np.swapaxes(c.chol, 1, 2), S)
    np.testing.assert_allclose(c.precision @ S, np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-10)


def test_imports_flow_down_the_layers():
    """core < policies, tasks < sampling < algorithms < experiments: no module
    imports (even lazily) from a layer above its own, and the plots read run
    folders without the runner (the runner draws plots)."""
    import ast
    from pathlib import Path

    import memgps

    root = Path(memgps.__file__).parent
    above = {
        "core": ("memgps.policies", "memgps.tasks", "memgps.algorithms", "memgps.sampling", "memgps.experiments"),
        "policies": ("memgps.tasks", "memgps.algorithms", "memgps.sampling", "memgps.experiments"),
        "tasks": ("memgps.policies", "memgps.algorithms", "memgps.sampling", "memgps.experiments"),
        "sampling": ("memgps.algorithms", "memgps.experiments"),
        "algorithms": ("memgps.experiments",),
    }
    bad = []
    for path in root.rglob("*.py"):
        rel = path.relative_to(root)
        layer = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            for name in names:
                if layer in above and name.startswith(above[layer]):
                    bad.append(f"{rel} imports {name}")
                if rel.as_posix() == "experiments/plots.py" and name == "memgps.experiments.runner":
                    bad.append(f"{rel} imports {name}")
    assert not bad, bad


def test_condition_codes_are_centred_and_equally_far_apart():
    from memgps.core.memory import condition_codes

    codes = condition_codes(3, 4, 2.0)
    assert codes.shape == (3, 4)
    np.testing.assert_allclose(codes.mean(axis=0), 0.0, atol=1e-12)
    gaps = [np.linalg.norm(codes[a] - codes[b]) for a in range(3) for b in range(a + 1, 3)]
    np.testing.assert_allclose(gaps, 2.0 * np.sqrt(2.0))
    assert np.all(condition_codes(6, 4, 1.0)[4:] == 0.0)  # beyond dH: no code of their own
    assert np.all(condition_codes(3, 4, 0.0) == 0.0)


def test_initial_teachers_write_their_codes_at_step_zero_only():
    from memgps.algorithms.local_models import initial_teachers, layout_for
    from memgps.core.memory import condition_codes
    from memgps.tasks.registry import build_task

    task = build_task("nav2d")
    layout = layout_for(task, 4)
    plain = initial_teachers(task, layout, MemoryConfig(initial_action_var=0.01))
    coded = initial_teachers(task, layout, MemoryConfig(initial_action_var=0.01, initial_codes=2.0))
    dU = layout.action_dim
    np.testing.assert_array_equal(coded.k[:, 0, dU:], condition_codes(task.num_conditions, 4, 2.0))
    np.testing.assert_array_equal(coded.k[:, 1:], plain.k[:, 1:])
    np.testing.assert_array_equal(coded.k[:, 0, :dU], plain.k[:, 0, :dU])
    for name in ("K", "covar", "precision"):
        np.testing.assert_array_equal(getattr(coded, name), getattr(plain, name))


def test_observation_codes_are_a_linear_function_of_the_first_observation():
    from memgps.core.memory import observation_codes

    rng = np.random.default_rng(3)
    cues = rng.uniform(-1.0, 1.0, size=(16, 2))  # a 2-d cue drawn from a continuum
    obs = np.column_stack([cues, np.full(16, 0.5), 100.0 * cues[:, 0] + 3.0])  # a constant and a rescaled copy
    codes = observation_codes(obs, 4, 2.0)
    assert codes.shape == (16, 4)
    np.testing.assert_allclose(np.sqrt(np.mean(np.sum(codes**2, axis=1))), 2.0)  # RMS norm = scale
    np.testing.assert_allclose(codes.mean(axis=0), 0.0, atol=1e-12)
    # Affine in the cue: least squares on [cue, 1] leaves no residual, and the rank is the cue's (2).
    design = np.column_stack([cues, np.ones(16)])
    fit, *_ = np.linalg.lstsq(design, codes, rcond=None)
    np.testing.assert_allclose(design @ fit, codes, atol=1e-10)
    np.testing.assert_allclose(codes[:, 2:], 0.0, atol=1e-12)
    # Distinct cues get distinct codes; identical ones identical codes.
    twice = observation_codes(np.vstack([obs, obs[:1]]), 4, 2.0)
    np.testing.assert_allclose(twice[0], twice[-1])
    assert min(np.linalg.norm(codes[a] - codes[b]) for a in range(16) for b in range(a)) > 1e-3
    # Nothing varies, or no scale: no codes.
    assert np.all(observation_codes(np.ones((5, 3)), 4, 2.0) == 0.0)
    assert np.all(observation_codes(obs, 4, 0.0) == 0.0)
    with pytest.raises(ValueError, match=r"\(M, dO\)"):
        observation_codes(obs[0], 4, 2.0)


def test_first_observation_codes_reach_the_initial_teachers():
    from memgps.algorithms.local_models import first_observations, initial_teachers, layout_for
    from memgps.core.memory import observation_codes
    from memgps.tasks.registry import build_task

    task = build_task("mujoco", {"file": str(EXAMPLES / "reacher_cue.toml")})
    layout = layout_for(task, 4)
    memory = MemoryConfig(initial_action_var=0.01, initial_codes=2.0, code_basis="first_observation")
    coded = initial_teachers(task, layout, memory)
    expected = observation_codes(first_observations(task), 4, 2.0)
    np.testing.assert_array_equal(coded.k[:, 0, layout.action_dim:], expected)
    # The Reacher's 4 targets on a square: the cue spans 2 axes, the codes 2.
    assert np.linalg.matrix_rank(expected, tol=1e-9) == 2
    with pytest.raises(ConfigError, match="code_basis"):
        MemoryConfig(code_basis="cue")
