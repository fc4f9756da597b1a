"""KL-constrained LQR against oracles: SciPy's Riccati solution, Monte Carlo,
the KL target, and bad input."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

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


@pytest.mark.parametrize("target", [0.05, 1.0, 20.0])
def test_eta_search_reaches_the_kl_target(target):
    dyn, cost, ref = _problem(3)
    ctrl, reports = solve_kl_constrained(cost, dyn, ref, kl_target=target, eta0=1.0)
    kl = controller_kl(ctrl, ref, forward_pass(ctrl, dyn)).sum(axis=-1)
    for b, rep in enumerate(reports):
        if rep.status == SolveStatus.CONSTRAINT_INACTIVE:
            assert kl[b] <= target
            continue
        assert rep.status == SolveStatus.CONVERGED, rep
        assert abs(kl[b] - target) <= 0.1 * target, (kl[b], target)
        assert rep.kl == pytest.approx(kl[b], rel=1e-9)
        assert rep.backward_passes >= 1
    assert ctrl.is_finite()


def test_eta_search_reports_inactive_constraint_when_the_optimum_is_close():
    dyn, cost, ref = _problem(4, B=1)
    ctrl, reports = solve_kl_constrained(cost, dyn, ref, kl_target=1e6, eta0=1.0)
    assert reports[0].status == SolveStatus.CONSTRAINT_INACTIVE
    assert reports[0].kl < 1e6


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
    for b, rep in enumerate(reports):
        assert rep.status in (SolveStatus.CONVERGED, SolveStatus.CONSTRAINT_INACTIVE)
        if rep.status == SolveStatus.CONVERGED:
            assert abs(kl[b] - 2.0) <= 0.2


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
    assert reports[0].eta > 5.0 / 1.0 * 0.1  # must have risen to make Q_uu PD
    assert np.all(np.linalg.eigvalsh(ctrl.precision[0]) > 0)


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
    assert ctrl.is_finite()
    assert reports[0].status in set(SolveStatus)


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
