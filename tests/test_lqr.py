"""KL-constrained LQR against oracles: SciPy's Riccati solution, Monte Carlo,
the KL target, and bad input."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from memgps.core import compiled
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.initialization import constant_controller
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import (
    PolicyTerm,
    QuadraticTerm,
    SolveStatus,
    backward_pass,
    controller_kl,
    dynamics_batch,
    expected_cost,
    forward_pass,
    kl_penalty_term,
    solve_kl_constrained,
)


def random_system(rng, dX=4, dU=2, T=30, noise=1e-2, diagonal=1.0):
    A = diagonal * np.eye(dX) + 0.1 * rng.normal(size=(dX, dX))
    Bm = 0.3 * rng.normal(size=(dX, dU))
    Fm = np.broadcast_to(np.concatenate([A, Bm], axis=1), (T, dX, dX + dU)).copy()
    fv = np.broadcast_to(0.05 * rng.normal(size=dX), (T, dX)).copy()
    covar = np.broadcast_to(noise * np.eye(dX), (T, dX, dX)).copy()
    Fm[-1] = 0
    fv[-1] = 0
    covar[-1] = 0
    x0 = rng.normal(size=dX)
    return LinearGaussianDynamics(Fm, fv, covar, x0, 1e-2 * np.eye(dX)), A, Bm


def quadratic_cost(rng, dX, dU, T):
    Qx = np.diag(rng.uniform(0.5, 2.0, size=dX))
    R = np.diag(rng.uniform(0.1, 1.0, size=dU))
    C = np.zeros((T, dX + dU, dX + dU))
    C[:, :dX, :dX] = Qx
    C[:, dX:, dX:] = R
    c = np.zeros((T, dX + dU))
    c[:, :dX] = -Qx @ rng.normal(size=dX)
    return QuadraticTerm(C, c, np.zeros(T)), Qx, R


def test_backward_pass_with_vanishing_kl_matches_the_discrete_riccati_solution():
    rng = np.random.default_rng(0)
    dX, dU, T = 4, 2, 400
    dyn, A, Bm = random_system(rng, dX, dU, T)
    cost, Qx, R = quadratic_cost(rng, dX, dU, T)
    cost = QuadraticTerm(cost.C, np.zeros_like(cost.c))
    reference = constant_controller(dX, dU, T, variance=1.0)
    kl = kl_penalty_term(reference)
    eta = 1e-9  # the KL penalty vanishes against cost / eta
    ctrl, failed = backward_pass(dynamics_batch(dyn), (cost.C / eta + kl.C)[None], (cost.c / eta + kl.c)[None])
    assert not failed[0]
    P = solve_discrete_are(A, Bm, Qx, R)
    K_dare = -np.linalg.solve(R + Bm.T @ P @ Bm, Bm.T @ P @ A)
    np.testing.assert_allclose(ctrl.K[0, 0], K_dare, atol=1e-6)
    # Covariance is Q_uu^{-1}: eta * (R + B^T P B)^{-1} for the unscaled problem.
    np.testing.assert_allclose(ctrl.precision[0, 0] * eta, R + Bm.T @ P @ Bm, rtol=1e-5)


def test_forward_pass_expected_cost_matches_monte_carlo():
    rng = np.random.default_rng(1)
    dX, dU, T = 3, 2, 20
    dyn, _, _ = random_system(rng, dX, dU, T, noise=5e-2)
    cost, _, _ = quadratic_cost(rng, dX, dU, T)
    ctrl = LinearGaussianController.from_covariance(
        -0.2 * rng.normal(size=(T, dU, dX)),
        0.3 * rng.normal(size=(T, dU)),
        np.broadcast_to(0.2 * np.eye(dU), (T, dU, dU)),
    )
    predicted = expected_cost(cost, forward_pass(ctrl, dyn)).sum()
    # Monte Carlo on the same linear-Gaussian system.
    N = 20000
    x = dyn.x0_mean + rng.normal(size=(N, dX)) @ np.linalg.cholesky(dyn.x0_covar).T
    total = np.zeros(N)
    for t in range(T):
        u = ctrl.act(t, x, rng.normal(size=(N, dU)))
        y = np.concatenate([x, u], axis=1)
        total += 0.5 * np.einsum("ni,ij,nj->n", y, cost.C[t], y) + y @ cost.c[t]
        if t + 1 < T:
            x = y @ dyn.Fm[t].T + dyn.fv[t] + rng.normal(size=(N, dX)) @ np.linalg.cholesky(dyn.covar[t]).T
    stderr = total.std() / np.sqrt(N)
    assert abs(total.mean() - predicted) < 3 * stderr, (total.mean(), predicted, stderr)


def test_trajectory_kl_matches_monte_carlo():
    rng = np.random.default_rng(2)
    dX, dU, T = 3, 2, 10
    dyn, _, _ = random_system(rng, dX, dU, T)

    def rand_ctrl():
        return LinearGaussianController.from_covariance(
            0.3 * rng.normal(size=(T, dU, dX)),
            rng.normal(size=(T, dU)),
            np.broadcast_to(np.diag(rng.uniform(0.2, 1.0, dU)), (T, dU, dU)),
        )

    p, q = rand_ctrl(), rand_ctrl()
    kl = controller_kl(p, q, forward_pass(p, dyn)).sum()
    N = 20000
    x = dyn.x0_mean + rng.normal(size=(N, dX)) @ np.linalg.cholesky(dyn.x0_covar).T
    logratio = np.zeros(N)

    def logpdf(c, t, x, u):
        d = u - (x @ c.K[t].T + c.k[t])
        return -0.5 * np.einsum("ni,ij,nj->n", d, c.precision[t], d) - np.log(np.diag(c.chol[t])).sum()

    for t in range(T):
        u = p.act(t, x, rng.normal(size=(N, dU)))
        logratio += logpdf(p, t, x, u) - logpdf(q, t, x, u)
        if t + 1 < T:
            y = np.concatenate([x, u], axis=1)
            x = y @ dyn.Fm[t].T + dyn.fv[t] + rng.normal(size=(N, dX)) @ np.linalg.cholesky(dyn.covar[t]).T
    assert abs(logratio.mean() - kl) < 3 * logratio.std() / np.sqrt(N)


def _problem(seed, dX=4, dU=2, T=30, B=3, diagonal=1.0):
    rng = np.random.default_rng(seed)
    dyns, costs = [], []
    for _ in range(B):
        d, _, _ = random_system(rng, dX, dU, T, diagonal=diagonal)
        c, _, _ = quadratic_cost(rng, dX, dU, T)
        dyns.append(d)
        costs.append(c)
    dyn = LinearGaussianDynamics.stack(dyns)
    cost = QuadraticTerm(np.stack([c.C for c in costs]), np.stack([c.c for c in costs]))
    ref = LinearGaussianController.stack([constant_controller(dX, dU, T, variance=1.0) for _ in range(B)])
    return dyn, cost, ref


def assert_valid_solution(ctrl, reports, reference, dynamics, targets, tol=0.1):
    """What the solver promises for any well-formed input: a finite controller
    and, per condition, a status whose claim holds."""
    assert ctrl.is_finite()
    assert len(reports) == reference.K.shape[0]
    kl = None
    with np.errstate(all="ignore"):
        kl = controller_kl(ctrl, reference, forward_pass(ctrl, dynamics)).sum(axis=-1)
    for b, (rep, target) in enumerate(zip(reports, np.broadcast_to(targets, (len(reports),)))):
        assert isinstance(rep.status, SolveStatus) and rep.kl_target == target
        assert np.isfinite(rep.eta) and rep.eta > 0 and rep.backward_passes >= 1
        returned_reference = all(
            np.array_equal(getattr(ctrl, f)[b], getattr(reference, f)[b]) for f in ("K", "k", "covar")
        )
        if rep.status == SolveStatus.NOT_POSITIVE_DEFINITE:
            assert returned_reference and not rep.ok and rep.kl == 0.0
        elif rep.status == SolveStatus.CONVERGED:
            assert abs(rep.kl - target) <= tol * target, rep
        elif rep.status == SolveStatus.CONSTRAINT_INACTIVE:
            assert rep.kl < target, rep
        else:  # MAX_ITERATIONS: the best feasible controller, or the reference
            assert rep.kl <= (1 + tol) * target or returned_reference, rep
        if np.isfinite(kl[b]) and not returned_reference:
            assert rep.kl == pytest.approx(kl[b], rel=1e-6, abs=1e-9 * target)


@pytest.mark.parametrize("target", [0.05, 1.0, 20.0])
def test_eta_search_reaches_the_kl_target(target):
    dyn, cost, ref = _problem(3)
    ctrl, reports = solve_kl_constrained(cost, dyn, ref, kl_target=target, eta0=1.0)
    assert [r.status for r in reports] == [SolveStatus.CONVERGED] * 3
    kl = controller_kl(ctrl, ref, forward_pass(ctrl, dyn)).sum(axis=-1)
    for b, rep in enumerate(reports):
        assert abs(kl[b] - target) <= 0.1 * target, (kl[b], target)
        assert rep.kl == pytest.approx(kl[b], rel=1e-9)
    assert_valid_solution(ctrl, reports, ref, dyn, target)


def test_eta_search_reports_inactive_constraint_when_the_optimum_is_close():
    dyn, cost, ref = _problem(4, B=1)
    ctrl, reports = solve_kl_constrained(cost, dyn, ref, kl_target=1e6, eta0=1.0, eta_min=1e-6)
    rep = reports[0]
    assert rep.status == SolveStatus.CONSTRAINT_INACTIVE
    # Inactive means: even at the smallest eta allowed the KL stays below the target.
    assert rep.eta == pytest.approx(1e-6, rel=1e-9)
    kl = controller_kl(ctrl, ref, forward_pass(ctrl, dyn)).sum()
    assert kl < 1e6 and rep.kl == pytest.approx(kl, rel=1e-9)
    # And it is (nearly) the unconstrained optimum: a larger budget changes nothing.
    again, _ = solve_kl_constrained(cost, dyn, ref, kl_target=1e9, eta0=1.0, eta_min=1e-6)
    np.testing.assert_allclose(again.K, ctrl.K)


def test_eta_search_with_a_policy_term_converges():
    dyn, cost, ref = _problem(5, B=2)
    rng = np.random.default_rng(0)
    B, T, dU, dX = ref.K.shape
    pol = LinearGaussianController.from_covariance(
        0.1 * rng.normal(size=(B, T, dU, dX)), rng.normal(size=(B, T, dU)), np.broadcast_to(0.5 * np.eye(dU), (B, T, dU, dU))
    )
    nu = np.full((B, T), 0.1)
    nu[:, T // 2 :] = 1.0
    ctrl, reports = solve_kl_constrained(cost, dyn, ref, kl_target=2.0, policy_term=PolicyTerm(pol, nu))
    kl = controller_kl(ctrl, ref, forward_pass(ctrl, dyn)).sum(axis=-1)
    assert [r.status for r in reports] == [SolveStatus.CONVERGED] * 2
    for b, rep in enumerate(reports):
        assert abs(kl[b] - 2.0) <= 0.2
    assert_valid_solution(ctrl, reports, ref, dyn, 2.0)


def test_policy_term_pulls_the_solution_towards_the_policy():
    dyn, cost, ref = _problem(6, B=1, diagonal=0.7)  # stable, so costs stay bounded
    B, T, dU, dX = ref.K.shape
    pol = LinearGaussianController.from_covariance(
        np.zeros((B, T, dU, dX)), np.full((B, T, dU), 2.0), np.broadcast_to(0.1 * np.eye(dU), (B, T, dU, dU))
    )
    dists = []
    for nu in (1e-6, 1e2):
        ctrl, _ = solve_kl_constrained(
            cost, dyn, ref, kl_target=1e3, policy_term=PolicyTerm(pol, np.full((B, T), nu))
        )
        dists.append(controller_kl(ctrl, pol, forward_pass(ctrl, dyn)).sum())
    assert dists[1] < 0.1 * dists[0]


def test_non_positive_definite_cost_is_repaired_by_raising_eta():
    dyn, cost, ref = _problem(7, B=2)
    C = cost.C.copy()
    dX = ref.dX
    C[0, :, dX:, dX:] = -5.0 * np.eye(ref.dU)  # concave in u for condition 0
    ctrl, reports = solve_kl_constrained(QuadraticTerm(C, cost.c), dyn, ref, kl_target=0.5, eta0=1e-3)
    assert ctrl.is_finite()
    assert reports[0].status == SolveStatus.CONVERGED
    # At the last step (no value function yet) Q_uu = C_uu / eta + P_ref = (1 - 5 / eta) I
    # (reference variance 1): positive definite only for eta > 5.
    assert reports[0].eta > 5.0
    assert np.all(np.linalg.eigvalsh(ctrl.precision[0]) > 0)
    assert_valid_solution(ctrl, reports, ref, dyn, 0.5)


def test_hopeless_cost_returns_the_reference_with_a_status_not_an_exception():
    dyn, cost, ref = _problem(8, B=1)
    C = cost.C.copy()
    C[:, :, ref.dX :, ref.dX :] = -1e30 * np.eye(ref.dU)
    ctrl, reports = solve_kl_constrained(QuadraticTerm(C, cost.c), dyn, ref, kl_target=0.5)
    assert reports[0].status == SolveStatus.NOT_POSITIVE_DEFINITE
    assert not reports[0].ok
    assert ctrl.is_finite()
    np.testing.assert_array_equal(ctrl.K, ref.K)


def test_ill_conditioned_dynamics_do_not_crash():
    dyn, cost, ref = _problem(9, B=1)
    Fm = dyn.Fm.copy()
    Fm[..., :-1, :, :] *= 1e6  # wildly unstable fitted model
    bad = LinearGaussianDynamics(Fm, dyn.fv, dyn.covar, dyn.x0_mean, dyn.x0_covar)
    ctrl, reports = solve_kl_constrained(cost, bad, ref, kl_target=1.0)
    assert reports[0].status == SolveStatus.NOT_POSITIVE_DEFINITE  # the sweeps overflow at every eta
    assert_valid_solution(ctrl, reports, ref, bad, 1.0)


@pytest.mark.parametrize("field", ["Fm", "fv", "x0_mean"])
def test_nan_dynamics_raise_a_clear_error(field):
    dyn, cost, ref = _problem(10, B=1)
    arrays = {f: getattr(dyn, f).copy() for f in ("Fm", "fv", "covar", "x0_mean", "x0_covar")}
    arrays[field].flat[3] = np.nan
    with pytest.raises(ValueError, match=f"dynamics.{field}"):
        solve_kl_constrained(cost, LinearGaussianDynamics(**arrays), ref, kl_target=1.0)


def test_nan_cost_raises_a_clear_error():
    dyn, cost, ref = _problem(11, B=1)
    c = cost.c.copy()
    c[0, 2, 1] = np.inf
    with pytest.raises(ValueError, match="cost.c"):
        solve_kl_constrained(QuadraticTerm(cost.C, c), dyn, ref, kl_target=1.0)


def test_unbatched_inputs_are_returned_unbatched():
    dyn, cost, ref = _problem(12, B=1)
    ctrl, reports = solve_kl_constrained(QuadraticTerm(cost.C[0], cost.c[0]), dyn[0], ref[0], kl_target=1.0)
    assert ctrl.K.shape == ref.K.shape[1:]
    assert len(reports) == 1


# --------------------------------------------------------------------------- #
# Fuzz: random ill-conditioned, non-PD, huge and tiny problems, and NaN input
# --------------------------------------------------------------------------- #
def _random_spd(rng, shape, n, log_scale, log_condition, allow_singular=True):
    """Random symmetric PSD matrices ``shape + (n, n)`` with eigenvalues spread
    over ``10**log_condition`` around ``10**log_scale`` (sometimes one zero)."""
    Q, _ = np.linalg.qr(rng.normal(size=shape + (n, n)))
    eig = 10.0 ** (log_scale + rng.uniform(-log_condition / 2, log_condition / 2, size=shape + (n,)))
    if allow_singular and rng.random() < 0.2:
        eig[..., 0] = 0.0
    return _sym_matrix(Q @ (eig[..., None] * np.swapaxes(Q, -1, -2)))


def _sym_matrix(a):
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _fuzz_problem(rng):
    B, T, dX, dU = int(rng.integers(1, 4)), int(rng.integers(2, 16)), int(rng.integers(1, 6)), int(rng.integers(1, 4))
    D = dX + dU
    gain = 10.0 ** rng.uniform(-1, 3) if rng.random() < 0.3 else 1.0  # sometimes wildly unstable
    Fm = gain * rng.normal(size=(B, T, dX, D)) / np.sqrt(D)
    Fm[:, -1] = 0.0
    covar = _random_spd(rng, (B, T), dX, rng.uniform(-8, 1), rng.uniform(0, 12))
    dyn = LinearGaussianDynamics(
        Fm, rng.normal(size=(B, T, dX)), covar, rng.normal(size=(B, dX)),
        _random_spd(rng, (B,), dX, rng.uniform(-8, 0), rng.uniform(0, 8)),
    )
    scale = 10.0 ** rng.uniform(-8, 8)  # huge and tiny costs
    C = _sym_matrix(rng.normal(size=(B, T, D, D)))
    if rng.random() < 0.5:  # make it PSD, possibly ill-conditioned; else leave it indefinite
        C = _random_spd(rng, (B, T), D, 0.0, rng.uniform(0, 12))
    cost = QuadraticTerm(scale * C, scale * rng.normal(size=(B, T, D)))
    ref_cov = _random_spd(rng, (B, T), dU, rng.uniform(-6, 6), rng.uniform(0, 8), allow_singular=False)
    reference = LinearGaussianController.from_covariance(rng.normal(size=(B, T, dU, dX)), rng.normal(size=(B, T, dU)), ref_cov)
    policy_term = None
    if rng.random() < 0.4:
        policy = LinearGaussianController.from_covariance(
            rng.normal(size=(B, T, dU, dX)), rng.normal(size=(B, T, dU)), np.broadcast_to(np.eye(dU), (B, T, dU, dU))
        )
        nu = 10.0 ** rng.uniform(-6, 3, size=(B, T)) * (rng.random((B, T)) < 0.8)  # some exactly 0
        policy_term = PolicyTerm(policy, nu)
    target = 10.0 ** rng.uniform(-4, 4, size=B)
    eta0 = 10.0 ** rng.uniform(-6, 6, size=B)
    return cost, dyn, reference, policy_term, target, eta0


def test_fuzz_the_kl_constrained_solver():
    import signal
    import warnings

    def hung(signum, frame):
        raise AssertionError("the solver did not return within 120 s")

    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(120)
    rng = np.random.default_rng(2024)
    statuses = set()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # overflow in deliberately absurd problems
            for _ in range(150):
                cost, dyn, ref, policy_term, target, eta0 = _fuzz_problem(rng)
                ctrl, reports = solve_kl_constrained(cost, dyn, ref, target, eta0, policy_term=policy_term)
                assert_valid_solution(ctrl, reports, ref, dyn, target)
                statuses |= {r.status for r in reports}
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert statuses == set(SolveStatus)  # the fuzz reaches every outcome



def _solve_both_ways(monkeypatch, *args, **kwargs):
    """``solve_kl_constrained`` with the compiled recursions and with the NumPy loops."""
    out = []
    for enabled in (True, False):
        monkeypatch.setattr(compiled, "numba_enabled", lambda enabled=enabled: enabled)
        out.append(solve_kl_constrained(*args, **kwargs))
    return out


def test_the_compiled_recursions_are_bit_for_bit_the_numpy_loops(monkeypatch):
    """memgps.core.compiled makes NumPy's BLAS and LAPACK calls on NumPy's
    operands: the fuzz problems (non-PD sweeps, overflow, huge and tiny
    costs) and one of the peg task's size give the same controllers, etas
    and reports either way, bit for bit."""
    import warnings

    rng = np.random.default_rng(99)
    problems = [_fuzz_problem(rng) for _ in range(40)]
    # The peg task's size with memory: dX = 33, dU = 14, T = 100, B = 2.
    dyn, cost, ref = _problem(5, dX=33, dU=14, T=100, B=2)
    problems.append((cost, dyn, ref, None, np.array([0.5, 2.0]), np.array([1.0, 10.0])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for cost, dyn, ref, policy_term, target, eta0 in problems:
            (fast, fast_rep), (slow, slow_rep) = _solve_both_ways(
                monkeypatch, cost, dyn, ref, target, eta0, policy_term=policy_term
            )
            for field in ("K", "k", "covar", "chol", "precision"):
                np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))
            assert fast_rep == slow_rep
            marginals = []
            for enabled in (True, False):
                monkeypatch.setattr(compiled, "numba_enabled", lambda enabled=enabled: enabled)
                marginals.append(forward_pass(fast, dyn))
            np.testing.assert_array_equal(marginals[0].mean, marginals[1].mean)
            np.testing.assert_array_equal(marginals[0].covar, marginals[1].covar)


def test_the_compiled_recursions_run_by_default():
    """Numba is a dependency: the core's recursions run compiled unless
    ``MEMGPS_NUMBA=0`` (the speed of docs/benchmarks.md)."""
    import os

    assert compiled.numba_enabled() == (os.environ.get("MEMGPS_NUMBA", "1") != "0")

NAN_FIELDS = [
    ("cost.C", lambda p: p[0].C), ("cost.c", lambda p: p[0].c),
    ("dynamics.Fm", lambda p: p[1].Fm), ("dynamics.fv", lambda p: p[1].fv),
    ("dynamics.covar", lambda p: p[1].covar), ("dynamics.x0_mean", lambda p: p[1].x0_mean),
    ("reference.K", lambda p: p[2].K), ("reference.k", lambda p: p[2].k),
]


@pytest.mark.parametrize("name, array", NAN_FIELDS, ids=[n for n, _ in NAN_FIELDS])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_is_a_value_error_naming_the_array(name, array, bad):
    problem = _fuzz_problem(np.random.default_rng(7))
    a = array(problem)
    a.flat[int(np.random.default_rng(8).integers(a.size))] = bad
    cost, dyn, ref, policy_term, target, eta0 = problem
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        solve_kl_constrained(cost, dyn, ref, target, eta0, policy_term=policy_term)


def test_check_problem_false_skips_only_the_problem_checks():
    dyn, cost, ref = _problem(13, B=2)
    checked, checked_reports = solve_kl_constrained(cost, dyn, ref, kl_target=1.0)
    unchecked, unchecked_reports = solve_kl_constrained(cost, dyn, ref, kl_target=1.0, check_problem=False)
    np.testing.assert_array_equal(unchecked.K, checked.K)  # the same solve, bit for bit
    np.testing.assert_array_equal(unchecked.covar, checked.covar)
    assert [r.eta for r in unchecked_reports] == [r.eta for r in checked_reports]
    covar = dyn.covar.copy()
    covar[1, 4] = -np.eye(covar.shape[-1])  # not positive semi-definite
    bad = LinearGaussianDynamics(dyn.Fm, dyn.fv, covar, dyn.x0_mean, dyn.x0_covar)
    with pytest.raises(ValueError, match="dynamics.covar"):
        solve_kl_constrained(cost, bad, ref, kl_target=1.0)
    solve_kl_constrained(cost, bad, ref, kl_target=1.0, check_problem=False)  # skipped: the caller vouches
    c = cost.c.copy()
    c[0, 2, 1] = np.nan
    with pytest.raises(ValueError, match="cost.c"):  # cost.c is checked either way (BADMM's lambda changes it)
        solve_kl_constrained(QuadraticTerm(cost.C, c), dyn, ref, kl_target=1.0, check_problem=False)
