"""Finite-difference checks of every cost derivative, and the quadratic model."""

import numpy as np
import pytest

from memgps.core.costs import (
    ActionCost,
    CostSum,
    Penalty,
    PointCost,
    Ramp,
    StateCost,
    quadratize,
)

N, T, dX, dU = 2, 5, 4, 3
EPS = 1e-6


def _data(seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(N, T, dX)), rng.normal(size=(N, T, dU))


class LinearPoints:
    """Points p = A x + b with their exact Jacobian, for PointCost checks."""

    def __init__(self, seed=1, D=6):
        rng = np.random.default_rng(seed)
        self.A = rng.normal(size=(D, dX))
        self.b = rng.normal(size=D)

    def extras(self, X):
        P = X @ self.A.T + self.b
        J = np.broadcast_to(self.A, X.shape[:2] + self.A.shape).copy()
        return {"points": P, "points_jacobian": J}


POINTS = LinearPoints()

COSTS = {
    "action": ActionCost(weights=[1.0, 2.0, 0.5], ramp=Ramp("linear")),
    "state_l2": StateCost(indices=[0, 2], target=[0.3, -0.2], weights=[2.0, 1.0], penalty=Penalty("l2")),
    "state_l1l2": StateCost(
        indices=[1, 2, 3],
        target=[0.1, 0.0, -0.4],
        weights=[1.0, 3.0, 0.5],
        penalty=Penalty("l1l2", l2=0.5, l1=2.0, alpha=1e-2),
        ramp=Ramp("quadratic", final_multiplier=3.0),
    ),
    "state_relative_window": StateCost(
        indices=[0, 1],
        target=[0.1, 0.0],
        weights=[1.0, 2.0],
        relative_to=[2, 3],
        penalty=Penalty("l1l2", l2=1.0, l1=0.5, alpha=1e-2),
        ramp=Ramp("constant", start=1, stop=4),
    ),
    "state_logl2_exact": StateCost(
        indices=[0, 1],
        target=[0.2, 0.2],
        weights=[1.0, 2.0],
        penalty=Penalty("logl2", l2=1.0, l1=0.7, alpha=1e-1, hessian="exact"),
    ),
    "points_logl2_exact": PointCost(
        target=np.linspace(-1, 1, 6),
        weights=[2, 2, 1, 2, 2, 1],
        penalty=Penalty("logl2", l2=10.0, l1=0.1, alpha=1e-1, hessian="exact"),
    ),
    "points_final_only": PointCost(
        target=np.zeros(6),
        weights=1.0,
        penalty=Penalty("logl2", l2=0.0, l1=1.0, alpha=0.5, hessian="exact"),
        ramp=Ramp("final_only", final_multiplier=10.0),
    ),
}
COSTS["sum"] = CostSum(terms=(COSTS["action"], COSTS["state_l1l2"], COSTS["points_logl2_exact"]), weights=(1.0, 0.5, 2.0))


def _eval(cost, X, U):
    return cost.evaluate(X, U, POINTS.extras(X))


@pytest.mark.parametrize("name", sorted(COSTS))
def test_first_and_second_derivatives_match_finite_differences(name):
    cost = COSTS[name]
    X, U = _data()
    e = _eval(cost, X, U)
    # d/dx and d/du of the value; d/dx and d/du of the gradients.
    for i in range(dX):
        dXp = np.zeros(dX)
        dXp[i] = EPS
        ep, em = _eval(cost, X + dXp, U), _eval(cost, X - dXp, U)
        np.testing.assert_allclose((ep.l - em.l) / (2 * EPS), e.lx[..., i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose((ep.lx - em.lx) / (2 * EPS), e.lxx[..., :, i], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose((ep.lu - em.lu) / (2 * EPS), e.lux[..., :, i], rtol=1e-4, atol=1e-5)
    for j in range(dU):
        dUp = np.zeros(dU)
        dUp[j] = EPS
        ep, em = _eval(cost, X, U + dUp), _eval(cost, X, U - dUp)
        np.testing.assert_allclose((ep.l - em.l) / (2 * EPS), e.lu[..., j], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose((ep.lu - em.lu) / (2 * EPS), e.luu[..., :, j], rtol=1e-4, atol=1e-5)


def test_psd_log_hessian_is_psd_and_keeps_the_exact_gradient():
    X, U = _data(3)
    kw = dict(indices=[0, 1, 2], target=[0.0, 0.0, 0.0], weights=[1.0, 1.0, 1.0])
    exact = StateCost(penalty=Penalty("logl2", l2=0.0, l1=1.0, alpha=1e-3, hessian="exact"), **kw)
    psd = StateCost(penalty=Penalty("logl2", l2=0.0, l1=1.0, alpha=1e-3, hessian="psd"), **kw)
    ee, ep = exact.evaluate(X, U), psd.evaluate(X, U)
    np.testing.assert_allclose(ee.lx, ep.lx)
    assert np.linalg.eigvalsh(ep.lxx).min() >= -1e-10
    # Far from the target the exact log Hessian has negative curvature.
    assert np.linalg.eigvalsh(ee.lxx).min() < -1e-3


def test_ramps():
    T_ = 4
    np.testing.assert_allclose(Ramp("constant").weights(T_), [1, 1, 1, 1])
    np.testing.assert_allclose(Ramp("linear").weights(T_), [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(Ramp("quadratic").weights(T_), [0.0625, 0.25, 0.5625, 1.0])
    np.testing.assert_allclose(Ramp("final_only", final_multiplier=5).weights(T_), [0, 0, 0, 5])
    np.testing.assert_allclose(Ramp("constant", final_multiplier=2).weights(T_), [1, 1, 1, 2])
    np.testing.assert_allclose(Ramp("linear", start=1, stop=3).weights(T_), [0, 0.5, 0.75, 0])
    with pytest.raises(ValueError, match="Ramp.kind"):
        Ramp("cubic")
    with pytest.raises(ValueError, match="window"):
        Ramp(start=3, stop=2)


def test_quadratic_model_is_exact_for_a_quadratic_cost():
    X, U = _data(5)
    cost = ActionCost(weights=[1.0, 2.0, 3.0]) + StateCost(indices=[0, 3], target=[1.0, -1.0], weights=[0.5, 2.0])
    q = quadratize(cost.evaluate(X, U), X, U)
    y = np.concatenate([X, U], axis=-1)
    # For a quadratic cost the model reproduces the true value at any point.
    np.testing.assert_allclose(q.evaluate(y), q.sample_costs, atol=1e-10)
    assert q.cc.shape == (T,) and q.cv.shape == (T, dX + dU) and q.C.shape == (T, dX + dU, dX + dU)


def test_bad_weights_are_reported_by_name():
    X, U = _data()
    with pytest.raises(ValueError, match="ActionCost.weights"):
        ActionCost(weights=[1.0, 2.0]).evaluate(X, U)
    with pytest.raises(KeyError, match="points"):
        PointCost(target=np.zeros(6)).evaluate(X, U, {})
