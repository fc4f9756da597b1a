"""The NumPy MLP and its Adam against PyTorch's autograd and torch.optim.Adam
(oracles), and the gradient against finite differences."""

import numpy as np
import pytest
import torch

from memgps.policies.gaussian import MLP, Adam, _loss_and_grad, weighted_loss


def problem(rng, K=60, n_in=5, n_out=3):
    x = rng.normal(size=(K, n_in))
    target = rng.normal(size=(K, n_out))
    A = rng.normal(size=(K, n_out, n_out))
    W = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n_out)
    return x, target, W


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    x, target, W = problem(rng)
    net = MLP((5, 7, 6, 3), rng, 0.5)
    loss, grads = net.forward_backward(x, lambda out: _loss_and_grad(out, target, W))
    assert loss == pytest.approx(weighted_loss(net(x), target, W))
    eps = 1e-6
    for p, g in zip(net.params, grads):
        for idx in [tuple(rng.integers(s) for s in p.shape) for _ in range(5)]:
            old = p[idx]
            p[idx] = old + eps
            up = weighted_loss(net(x), target, W)
            p[idx] = old - eps
            down = weighted_loss(net(x), target, W)
            p[idx] = old
            assert g[idx] == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-8)


def test_adam_training_equals_torch():
    rng = np.random.default_rng(1)
    x, target, W = problem(rng)
    net = MLP((5, 8, 3), rng, 0.3)
    layers = [torch.nn.Linear(5, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3)]
    tnet = torch.nn.Sequential(*layers).double()
    with torch.no_grad():
        for lin, i in ((layers[0], 0), (layers[2], 2)):
            lin.weight.copy_(torch.from_numpy(net.params[i].T))
            lin.bias.copy_(torch.from_numpy(net.params[i + 1]))
    opt = torch.optim.Adam(tnet.parameters(), lr=3e-3, weight_decay=5e-3)
    adam = Adam(net.params, lr=3e-3, weight_decay=5e-3)
    tx, tt, tW = map(torch.from_numpy, (x, target, W))
    for _ in range(150):
        _, grads = net.forward_backward(x, lambda out: _loss_and_grad(out, target, W))
        adam.step(net.params, grads)
        opt.zero_grad()
        d = tnet(tx) - tt
        (0.5 * torch.einsum("ki,kij,kj->", d, tW, d) / len(d)).backward()
        opt.step()
    np.testing.assert_allclose(net.params[0], layers[0].weight.detach().numpy().T, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(net.params[3], layers[2].bias.detach().numpy(), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(net(x), tnet(tx).detach().numpy(), rtol=1e-8, atol=1e-10)


def test_weight_clip_zero_only_rescales():
    from memgps.policies.gaussian import normalize_weights

    w = np.array([0.1, 1.0, 1.0, 50.0])
    np.testing.assert_allclose(normalize_weights(w, 0), w * 4 / w.sum())
    clipped = normalize_weights(w, 2.0)
    assert clipped.max() == pytest.approx(2.0) and clipped[1] == pytest.approx(1.0)


# --------------------------------------------------------------------------- #
# GaussianMLPPolicy.fit's training steps (compiled, or the NumPy reference
# loop) against the plain loop drawing its minibatches lazily
# --------------------------------------------------------------------------- #
def plain_fit_steps(policy, x, target, W, B, iterations):
    """What ``fit`` did step by step: one gather per minibatch, then
    :meth:`MLP.forward_backward` and :meth:`Adam.step`."""
    K = x.shape[0]
    perm = policy._rng.permutation(K)
    pos = 0
    for _ in range(iterations):
        if B == K:
            xb, tb, Wb = x, target, W
        else:
            if pos + B > K:
                perm = policy._rng.permutation(K)
                pos = 0
            idx = perm[pos : pos + B]
            pos += B
            xb, tb, Wb = x[idx], target[idx], W[idx]
        _, grads = policy.net.forward_backward(xb, lambda out: _loss_and_grad(out, tb, Wb))
        policy.optimizer.step(policy.net.params, grads)


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "numpy"])
@pytest.mark.parametrize(
    "hidden, batch_size, weight_decay", [((10,), 0, 5e-3), ((40, 40), 128, 5e-3), ((8, 6, 5), 50, 0.0)]
)
def test_fit_is_bit_identical_to_the_plain_adam_loop(hidden, batch_size, weight_decay, compiled, monkeypatch):
    """Two training calls (warm-started network and optimizer), once by ``fit``
    (its compiled steps, or its NumPy reference loop) and once by the plain
    loop in its place: equal weights, moments, losses and generator state,
    bit for bit."""
    import memgps.policies.gaussian as gaussian
    from memgps.policies import GaussianMLPPolicy, PolicyConfig, mlp_kernel

    monkeypatch.setattr(mlp_kernel, "available", lambda: compiled)

    rng = np.random.default_rng(3)
    K, dO, dU = 300, 6, 4
    obs = rng.normal(size=(K, dO))
    tm = rng.normal(size=(K, dU))
    A = rng.normal(size=(K, dU, dU))
    prec = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(dU)
    w = rng.uniform(0.1, 2.0, size=K)
    cfg = PolicyConfig(hidden_sizes=hidden, batch_size=batch_size, train_iterations=23, weight_decay=weight_decay)
    fast, plain = GaussianMLPPolicy(dO, dU, 2, cfg, seed=5), GaussianMLPPolicy(dO, dU, 2, cfg, seed=5)
    reports = [fast.fit(obs, tm, prec, w), fast.fit(obs + 0.1, tm, prec, w)]

    def oracle(net, optimizer, x, target, W, B, iterations, rng):
        assert net is plain.net and rng is plain._rng
        plain_fit_steps(plain, x, target, W, B, iterations)

    monkeypatch.setattr(gaussian, "adam_steps", oracle)
    want = [plain.fit(obs, tm, prec, w), plain.fit(obs + 0.1, tm, prec, w)]
    assert reports == want
    for a, b in zip(fast.net.params + fast.optimizer.m + fast.optimizer.v,
                    plain.net.params + plain.optimizer.m + plain.optimizer.v, strict=True):
        np.testing.assert_array_equal(a, b)
    assert fast.optimizer.steps == plain.optimizer.steps == 46
    assert fast._rng.integers(1 << 62) == plain._rng.integers(1 << 62)


def test_the_compiled_training_steps_are_used_by_default():
    """Numba is a dependency: a default install trains with the compiled
    steps (the speed of docs/benchmarks.md), unless ``MEMGPS_NUMBA=0``."""
    import os

    from memgps.policies import mlp_kernel

    assert mlp_kernel.numba is not None
    assert mlp_kernel.available() == (os.environ.get("MEMGPS_NUMBA", "1") != "0")


@pytest.mark.parametrize("K, B, iterations", [(1000, 128, 500), (800, 800, 300), (300, 50, 23), (150, 149, 17),
                                              (100, 25, 8), (100, 25, 9), (100, 7, 0)])
def test_minibatch_schedule_is_the_lazy_epoch_loop(K, B, iterations):
    """The schedule drawn up front is the one a loop drawing a new order
    whenever the next B rows would run past the end draws step by step: the
    same orders, epochs, first rows and generator state afterwards."""
    from memgps.policies.gaussian import minibatch_schedule

    rng, lazy = np.random.default_rng(5), np.random.default_rng(5)
    orders, epoch, start = minibatch_schedule(rng, K, B, iterations)
    want_orders, want_epoch, want_start, pos = [lazy.permutation(K)], [], [], 0
    for _ in range(iterations):
        if B < K and pos + B > K:
            want_orders.append(lazy.permutation(K))
            pos = 0
        want_epoch.append(len(want_orders) - 1)
        want_start.append(pos if B < K else 0)
        pos += B
    np.testing.assert_array_equal(orders, np.stack(want_orders))
    assert epoch.tolist() == want_epoch and start.tolist() == want_start
    assert rng.integers(1 << 62) == lazy.integers(1 << 62)
