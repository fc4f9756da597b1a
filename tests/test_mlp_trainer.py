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
