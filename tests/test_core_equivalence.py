"""The optimized recursions of the numeric core against straightforward
implementations of the same formulas, on random problems: they must agree to
round-off (~1e-12 relative), not merely solve the problem."""

import numpy as np
import pytest

import memgps.core.lqr as lqr
from memgps.core.dynamics import LinearGaussianDynamics
from memgps.core.lingauss import LinearGaussianController
from memgps.core.lqr import Marginals, QuadraticTerm

RTOL = 1e-12


# --------------------------------------------------------------------------- #
# Straightforward versions: one time step at a time, one matrix per operation
# --------------------------------------------------------------------------- #
def plain_forward(ctrl: LinearGaussianController, dyn: LinearGaussianDynamics) -> Marginals:
    """``y_t = [x_t; K x_t + k]``, ``x_{t+1} = Fm y_t + fv``, covariances alongside."""
    B, T, dU, dX = ctrl.K.shape
    mean = np.zeros((B, T, dX + dU))
    covar = np.zeros((B, T, dX + dU, dX + dU))
    for b in range(B):
        mx, Sx = dyn.x0_mean[b].copy(), dyn.x0_covar[b].copy()
        for t in range(T):
            K, k, Sig = ctrl.K[b, t], ctrl.k[b, t], ctrl.covar[b, t]
            mean[b, t, :dX] = mx
            mean[b, t, dX:] = K @ mx + k
            covar[b, t, :dX, :dX] = Sx
            covar[b, t, :dX, dX:] = Sx @ K.T
            covar[b, t, dX:, :dX] = K @ Sx
            covar[b, t, dX:, dX:] = K @ Sx @ K.T + Sig
            if t + 1 < T:
                F = dyn.Fm[b, t]
                mx = F @ mean[b, t] + dyn.fv[b, t]
                Sx = F @ covar[b, t] @ F.T + dyn.covar[b, t]
                Sx = 0.5 * (Sx + Sx.T)
    return Marginals(mean, covar)


def plain_backward(dyn: LinearGaussianDynamics, C, c, value_scale=None):
    """The textbook sweep: ``Q = C + s F^T V F``, ``q = c + s F^T (v + V f)``,
    ``K = -Q_uu^{-1} Q_ux``, ``k = -Q_uu^{-1} q_u``, ``V = Q_xx + Q_xu K``,
    ``v = q_x + Q_xu k``, covariance ``Q_uu^{-1}``."""
    B, T, dX, D = dyn.Fm.shape
    dU = D - dX
    out = {f: np.zeros((B, T, dU, dU)) for f in ("covar", "chol", "precision")}
    out["K"] = np.zeros((B, T, dU, dX))
    out["k"] = np.zeros((B, T, dU))
    for b in range(B):
        V, v = np.zeros((dX, dX)), np.zeros(dX)
        for t in range(T - 1, -1, -1):
            s = 1.0 if value_scale is None else value_scale[b, t]
            F, f = dyn.Fm[b, t], dyn.fv[b, t]
            Q = C[b, t] + s * F.T @ V @ F
            q = c[b, t] + s * F.T @ (v + V @ f)
            Quu_inv = np.linalg.inv(Q[dX:, dX:])
            K = -Quu_inv @ Q[dX:, :dX]
            k = -Quu_inv @ q[dX:]
            V = Q[:dX, :dX] + Q[:dX, dX:] @ K
            V = 0.5 * (V + V.T)
            v = q[:dX] + Q[:dX, dX:] @ k
            covar = 0.5 * (Quu_inv + Quu_inv.T)
            out["K"][b, t], out["k"][b, t], out["covar"][b, t] = K, k, covar
            out["chol"][b, t] = np.linalg.cholesky(covar)
            out["precision"][b, t] = 0.5 * (Q[dX:, dX:] + Q[dX:, dX:].T)
    return LinearGaussianController(**out)


def plain_kl(new: LinearGaussianController, ref: LinearGaussianController, marg: Marginals) -> np.ndarray:
    """``E_x[KL(new(u|x) || ref(u|x))]`` per step, by the Gaussian KL of each step's
    conditional at the mean plus the feedback term under the state covariance."""
    B, T, dU, dX = new.K.shape
    kl = np.zeros((B, T))
    for b in range(B):
        for t in range(T):
            P = np.linalg.inv(ref.covar[b, t])
            mx, S = marg.mean[b, t, :dX], marg.covar[b, t, :dX, :dX]
            dK = new.K[b, t] - ref.K[b, t]
            dk = dK @ mx + new.k[b, t] - ref.k[b, t]
            _, ld_ref = np.linalg.slogdet(ref.covar[b, t])
            _, ld_new = np.linalg.slogdet(new.covar[b, t])
            kl[b, t] = 0.5 * (
                np.trace(P @ new.covar[b, t]) - dU + ld_ref - ld_new + dk @ P @ dk + np.trace(dK.T @ P @ dK @ S)
            )
    return np.maximum(kl, 0.0)


# --------------------------------------------------------------------------- #
# Random problems
# --------------------------------------------------------------------------- #
def random_spd(rng, shape, n, floor=0.1):
    A = rng.normal(size=shape + (n, n)) / np.sqrt(n)
    return A @ np.swapaxes(A, -1, -2) + floor * np.eye(n)


def random_problem(seed, B=3, T=25, dX=5, dU=3):
    rng = np.random.default_rng(seed)
    D = dX + dU
    Fm = np.concatenate(
        [np.eye(dX) + 0.2 * rng.normal(size=(B, T, dX, dX)), 0.5 * rng.normal(size=(B, T, dX, dU))], axis=-1
    )
    Fm[:, -1] = 0.0
    dyn = LinearGaussianDynamics(
        Fm=Fm,
        fv=0.1 * rng.normal(size=(B, T, dX)),
        covar=random_spd(rng, (B, T), dX, 1e-3) * 1e-2,
        x0_mean=rng.normal(size=(B, dX)),
        x0_covar=random_spd(rng, (B,), dX, 1e-2) * 1e-2,
    )
    C = random_spd(rng, (B, T), D, 0.5)
    c = rng.normal(size=(B, T, D))
    ctrl = LinearGaussianController.from_covariance(
        0.3 * rng.normal(size=(B, T, dU, dX)), rng.normal(size=(B, T, dU)), random_spd(rng, (B, T), dU, 0.2)
    )
    return dyn, QuadraticTerm(C, c), ctrl, rng


def assert_close(actual, expected, rtol=RTOL):
    scale = max(np.abs(expected).max(), 1e-300)
    assert np.abs(actual - expected).max() <= rtol * scale, np.abs(actual - expected).max() / scale


@pytest.mark.parametrize("seed", range(5))
def test_forward_pass_equals_the_step_by_step_propagation(seed):
    dyn, _, ctrl, _ = random_problem(seed)
    got, want = lqr.forward_pass(ctrl, dyn), plain_forward(ctrl, dyn)
    assert_close(got.mean, want.mean)
    assert_close(got.covar, want.covar)


def test_forward_pass_broadcasts_unbatched_dynamics_and_accepts_unbatched_inputs():
    dyn, _, ctrl, _ = random_problem(0, B=2)
    one = dyn[0]
    got = lqr.forward_pass(ctrl, one)
    want = plain_forward(ctrl, LinearGaussianDynamics.stack([one, one]))
    assert_close(got.covar, want.covar)
    single = lqr.forward_pass(ctrl[1], one)
    assert single.covar.shape == want.covar.shape[1:]
    assert_close(single.mean, want.mean[1])


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("scaled", [False, True])
def test_backward_pass_equals_the_textbook_sweep(seed, scaled):
    dyn, cost, _, rng = random_problem(seed)
    scale = rng.uniform(0.5, 2.0, size=cost.c.shape[:2]) if scaled else None
    got, failed = lqr.backward_pass(dyn, cost.C, cost.c, scale)
    want = plain_backward(dyn, cost.C, cost.c, scale)
    assert not failed.any()
    for f in ("K", "k", "covar", "chol", "precision"):
        assert_close(getattr(got, f), getattr(want, f))


def test_backward_pass_marks_only_the_indefinite_condition():
    dyn, cost, _, _ = random_problem(1)
    C = cost.C.copy()
    C[1, 7, -1, -1] = -50.0  # Q_uu indefinite at one step of condition 1
    got, failed = lqr.backward_pass(dyn, C, cost.c)
    assert failed.tolist() == [False, True, False]
    want = plain_backward(dyn[np.array([0, 2])], C[[0, 2]], cost.c[[0, 2]])
    assert_close(got.K[[0, 2]], want.K)
    np.testing.assert_array_equal(got.covar[1], np.broadcast_to(np.eye(3), got.covar[1].shape))
    assert got.is_finite()


@pytest.mark.parametrize("seed", range(3))
def test_controller_kl_equals_the_per_step_formula(seed):
    dyn, _, ctrl, rng = random_problem(seed)
    other = LinearGaussianController.from_covariance(
        ctrl.K + 0.1 * rng.normal(size=ctrl.K.shape), ctrl.k + 0.1, random_spd(rng, ctrl.K.shape[:2], 3, 0.3)
    )
    marg = lqr.forward_pass(ctrl, dyn)
    assert_close(lqr.controller_kl(ctrl, other, marg), plain_kl(ctrl, other, marg), rtol=1e-10)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("with_policy", [False, True])
def test_kl_constrained_solve_equals_the_solve_built_from_the_plain_sweeps(seed, with_policy, monkeypatch):
    """The whole eta search, once with the optimized recursions and once with
    the textbook ones in their place: same etas, same number of passes, same
    controllers to round-off."""
    dyn, cost, ref, rng = random_problem(seed, T=20)
    B, T = cost.c.shape[:2]
    policy_term = None
    if with_policy:
        pol = LinearGaussianController.from_covariance(
            ref.K + 0.2 * rng.normal(size=ref.K.shape), ref.k, random_spd(rng, (B, T), 3, 0.5)
        )
        policy_term = lqr.PolicyTerm(pol, rng.uniform(0.01, 0.1, size=(B, T)))
    args = (cost, dyn, ref, np.array([2.0, 5.0, 10.0]), 1.0)
    fast, fast_reports = lqr.solve_kl_constrained(*args, policy_term=policy_term)

    def plain_homogeneous(F, Ft, Cu, a):
        # Back to the normalized problem: step t divided by a_t, values
        # rescaled by a_{t+1} / a_t between steps.
        n = F.shape[2]
        a = np.broadcast_to(a, Cu.shape[:2])
        Ch = Cu / a[..., None, None]
        s = np.ones_like(a)
        s[:, :-1] = a[:, 1:] / a[:, :-1]
        d = LinearGaussianDynamics(F[..., 1:, 1:], F[..., 1:, 0], dyn.covar, dyn.x0_mean, dyn.x0_covar)
        try:
            ctrl = plain_backward(d, Ch[..., 1:, 1:], Ch[..., 0, 1:], s)
        except np.linalg.LinAlgError:
            pytest.fail("the plain sweep met a non-PD Q_uu; pick a seed without PD repairs")
        assert n == dyn.dX + 1
        return ctrl, np.zeros(F.shape[0], dtype=bool)

    def plain_states(ctrl, d):
        m = plain_forward(ctrl, d)
        return m.mean[..., : d.dX], m.covar[..., : d.dX, : d.dX]

    monkeypatch.setattr(lqr, "_backward_homogeneous", plain_homogeneous)
    monkeypatch.setattr(lqr, "_state_marginals", plain_states)
    monkeypatch.setattr(lqr, "_expected_kl", lambda new, ref, mx, S: plain_kl(new, ref, Marginals(mx, S)))
    plain, plain_reports = lqr.solve_kl_constrained(*args, policy_term=policy_term)
    for r, p in zip(fast_reports, plain_reports, strict=True):
        assert (r.status, r.backward_passes, r.iterations) == (p.status, p.backward_passes, p.iterations)
        assert r.eta == pytest.approx(p.eta, rel=1e-10)
        assert r.kl == pytest.approx(p.kl, rel=1e-10)
    for f in ("K", "k", "covar", "chol", "precision"):
        assert_close(getattr(fast, f), getattr(plain, f), rtol=1e-10)
