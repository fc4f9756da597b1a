r"""Gaussian MLP policies with optional memory states, trained by supervised learning.

The policy is :math:`\pi(\tilde u \mid \tilde o) = \mathcal N(\mu_\theta(\tilde o), \mathrm{diag}(\sigma^2))`
with ``õ = [o; h]`` and ``ũ = [u; a]`` (memory read and write; ``memory_dim = 0``
gives the feedforward baseline with the same network). The mean is a ReLU MLP;
the covariance does not depend on the input.

**Training** (:meth:`GaussianMLPPolicy.fit`) minimizes the weighted Gaussian
negative log-likelihood of the teachers' action distributions,

.. math::
    \frac{1}{K}\sum_i \tfrac12 w_i\,(\mu_\theta(o_i) - m_i)^\top P_i (\mu_\theta(o_i) - m_i)
    + \tfrac12 \lambda_{wd} |\theta|^2,

with targets ``m_i``, precisions ``P_i`` and weights ``w_i``. Weights are
normalized to mean 1 and clipped at twice their median, so that a few large
``nu_t`` cannot dominate. The variance has a closed form: minimizing
``sum_i w_i [0.5 tr(P_i Sigma) - 0.5 log|Sigma|] + K ent_reg tr(Sigma)`` over
diagonal ``Sigma`` gives ``var_j = mean(w) / (mean(w_i P_i,jj) + 2 ent_reg)``
(``ent_reg`` penalizes variance: larger values give a less noisy policy).

**Inputs**: physical observation dimensions are standardized with statistics
frozen at the first training call (standard deviation floored); memory
dimensions are multiplied by a fixed ``memory_input_scale``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from memgps.core.state import generator_state, set_generator_state
from memgps.policies import mlp_kernel
from memgps.policies.config import PolicyConfig


@dataclass(frozen=True)
class TrainReport:
    """What one training call did.

    Attributes:
        loss_start, loss_end: weighted loss (without weight decay) before and
            after training, on all rows.
        rows: training rows.
        iterations: Adam steps.
    """

    loss_start: float
    loss_end: float
    rows: int
    iterations: int


class MLP:
    """A ReLU network in NumPy with a hand-written backward pass.

    The networks are tiny (1 x 10 or 2 x 40 units) and see a few hundred rows at
    a time, so a framework's per-operation overhead would dominate: NumPy is
    several times faster here, and the arithmetic is the same.

    Args:
        sizes: ``(in, hidden..., out)``.
        rng: draws the initial weights, ``N(0, init_std^2)``; biases start at 0.
        init_std: standard deviation of the initial weights.

    ``params`` alternates weights ``(in, out)`` and biases ``(out,)``.
    """

    def __init__(self, sizes: tuple[int, ...], rng: np.random.Generator, init_std: float):
        self.params: list[np.ndarray] = []
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            self.params += [rng.normal(0.0, init_std, size=(n_in, n_out)), np.zeros(n_out)]

    @property
    def num_layers(self) -> int:
        return len(self.params) // 2

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The output ``(K, out)`` for inputs ``(K, in)``."""
        last = self.num_layers - 1
        for i in range(self.num_layers):
            x = x @ self.params[2 * i] + self.params[2 * i + 1]
            if i < last:
                x = np.maximum(x, 0.0)
        return x

    def forward_backward(self, x: np.ndarray, output_grad) -> tuple[float, list[np.ndarray]]:
        """Forward pass, then the gradient of a loss of the output.

        Args:
            x: ``(K, in)``.
            output_grad: ``f(out) -> (loss, dloss/dout)``.

        Returns:
            The loss and the gradients, aligned with :attr:`params`.
        """
        activations = [x]
        last = self.num_layers - 1
        for i in range(self.num_layers):
            x = x @ self.params[2 * i] + self.params[2 * i + 1]
            if i < last:
                x = np.maximum(x, 0.0)
            activations.append(x)
        loss, g = output_grad(x)
        grads: list[np.ndarray] = [None] * len(self.params)  # type: ignore[list-item]
        for i in range(last, -1, -1):
            if i < last:
                g = g * (activations[i + 1] > 0.0)
            grads[2 * i] = activations[i].T @ g
            grads[2 * i + 1] = g.sum(axis=0)
            if i > 0:
                g = g @ self.params[2 * i].T
        return loss, grads


class Adam:
    """Adam (Kingma and Ba) with L2 weight decay added to the gradient, as
    ``torch.optim.Adam(weight_decay=...)`` does; its state persists across
    training calls (the network is warm-started, and so is the optimizer)."""

    def __init__(self, params: list[np.ndarray], lr: float, weight_decay: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.lr, self.weight_decay, self.betas, self.eps = lr, weight_decay, betas, eps
        self.m = [np.zeros_like(p) for p in params]
        self.v = [np.zeros_like(p) for p in params]
        self.steps = 0

    def step(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        """Update ``params`` in place."""
        step_size, root_bc2 = self.advance()
        for p, g, m, v in zip(params, grads, self.m, self.v, strict=True):
            self.update(p, g, m, v, step_size, root_bc2)

    def advance(self) -> tuple[float, float]:
        """Count a step; its bias corrections ``(lr / (1 - b1^k), sqrt(1 - b2^k))``."""
        self.steps += 1
        b1, b2 = self.betas
        return self.lr / (1.0 - b1**self.steps), float(np.sqrt(1.0 - b2**self.steps))

    def update(self, p, g, m, v, step_size: float, root_bc2: float) -> None:
        """One Adam update of the array ``p`` (gradient ``g``, moments ``m``,
        ``v``, all updated in place but ``g``)."""
        b1, b2 = self.betas
        if self.weight_decay:
            g = g + self.weight_decay * p
        m *= b1
        m += (1.0 - b1) * g
        v *= b2
        v += (1.0 - b2) * (g * g)
        denom = np.sqrt(v)
        denom /= root_bc2
        denom += self.eps
        upd = step_size * m
        upd /= denom
        p -= upd


def minibatch_schedule(rng: np.random.Generator, K: int, B: int, iterations: int):
    """The rows of each of ``iterations`` Adam steps on ``K`` rows, ``B`` at a time.

    An epoch takes ``K // B`` consecutive minibatches of one random order of
    the rows (the last ``K mod B`` rows of that order sit the epoch out); the
    next epoch draws a new order, when its first step comes. One order is
    drawn for a full batch too (``B == K``), as every version has, which
    keeps the generator's stream. Returns ``orders (E, K)``, and per step the
    epoch ``(iterations,)`` and the first row's position in its order
    ``(iterations,)`` (zeros for a full batch).
    """
    if B >= K:
        return rng.permutation(K)[None], np.zeros(iterations, np.int64), np.zeros(iterations, np.int64)
    steps, per_epoch = np.arange(iterations), K // B
    epoch, start = steps // per_epoch, (steps % per_epoch) * B
    n_orders = 1 + (int(epoch[-1]) if iterations else 0)
    return np.stack([rng.permutation(K) for _ in range(n_orders)]), epoch, start


class _FusedTraining:
    """The Adam steps of :meth:`GaussianMLPPolicy.fit` with less per-step
    overhead, the same arithmetic as :meth:`MLP.forward_backward`,
    :func:`_loss_and_grad` and :meth:`Adam.step` (bit for bit: the same
    matrix products on the same operands, and elementwise updates, which
    round each entry the same way whether done per parameter or on one
    concatenated vector).

    The weights, their gradients and Adam's moments live in one flat vector
    each for the duration of the call (the parameters as views into it), so
    each Adam step is a few operations on one vector instead of a few per
    parameter; products write into preallocated buffers; the training loss,
    which the steps do not use, is not computed; and a minibatch epoch's rows
    are gathered once per epoch in the permuted order, each step then taking
    a contiguous slice (the rows and their order are those of one gather per
    step). At the end the network's parameters and the optimizer's moments
    are written back in place.

    By default the steps run compiled, in one call
    (:mod:`memgps.policies.mlp_kernel`, Numba), with the same products and
    the same elementwise order, so the same numbers bit for bit; the NumPy
    loop is the fallback (no Numba, or ``MEMGPS_NUMBA=0``) and the ``fast``
    mode's path.

    With ``fast`` (``PolicyConfig.fast_gradient``) the gradient's sums are
    reassociated (same gradient up to round-off): each layer's bias is folded
    into its weights (the input carries a column of ones), so a layer and its
    gradient are one product each; ``W_i d_i`` is the row-vector product
    ``d_i^T W_i^T``; and a full batch whose rows fall into groups of equal
    size sharing a weighted precision ``W_i`` is reordered group by group,
    each group's ``W d`` one matrix product.
    """

    def __init__(self, net: MLP, optimizer: Adam, fast: bool = False):
        self.net, self.optimizer, self.fast = net, optimizer, fast
        self.groups = None  # (unique W (U, A, A), rows per group) in fast full-batch mode
        shapes = [p.shape for p in net.params]
        sizes = [int(np.prod(s)) for s in shapes]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        n = int(offsets[-1])

        def views(flat):
            return [flat[a:b].reshape(s) for a, b, s in zip(offsets[:-1], offsets[1:], shapes)]

        # The layout the compiled steps read: layer i's weights start at
        # layer_starts[i], its bias right after them; widths layer_sizes.
        self.layer_starts = np.asarray(offsets[:-1:2], dtype=np.int64)
        self.layer_sizes = np.array([shapes[0][0]] + [s[0] for s in shapes[1::2]], dtype=np.int64)
        self.flat_p, self.flat_g = np.empty(n), np.empty(n)
        self.flat_m, self.flat_v = np.empty(n), np.empty(n)
        self.p, self.g = views(self.flat_p), views(self.flat_g)
        self.m, self.v = views(self.flat_m), views(self.flat_v)
        for mine, src in ((self.p, net.params), (self.m, optimizer.m), (self.v, optimizer.v)):
            for a, b in zip(mine, src):
                a[...] = b
        if fast:
            # Each layer's weights and bias are adjacent in the flat vector, so
            # [W; b] is one (in + 1, out) view: with a column of ones appended
            # to its input, a layer is one product, and so is its gradient.
            aug = [(a, (s[0] + 1, s[1])) for a, s in zip(offsets[:-1:2], shapes[::2])]
            self.p_aug = [self.flat_p[a : a + r * c].reshape(r, c) for a, (r, c) in aug]
            self.g_aug = [self.flat_g[a : a + r * c].reshape(r, c) for a, (r, c) in aug]
            self._hidden = None

    def run(self, x, target, W, B: int, iterations: int, rng: np.random.Generator) -> None:
        if not self.fast and mlp_kernel.available():
            self._run_compiled(x, target, W, B, iterations, rng)
        else:
            self._run_numpy(x, target, W, B, iterations, rng)
        for dst, src in ((self.net.params, self.p), (self.optimizer.m, self.m), (self.optimizer.v, self.v)):
            for a, b in zip(dst, src):
                a[...] = b

    def _run_compiled(self, x, target, W, B: int, iterations: int, rng: np.random.Generator) -> None:
        """The steps of :meth:`_run_numpy` in one compiled call
        (:mod:`memgps.policies.mlp_kernel`), bit for bit: the same minibatch
        schedule, and Adam's step sizes counted here as each step would."""
        orders, epoch, start = minibatch_schedule(rng, x.shape[0], B, iterations)
        opt = self.optimizer
        step_size, root_bc2 = np.array([opt.advance() for _ in range(iterations)]).reshape(iterations, 2).T
        mlp_kernel.train(
            self.flat_p, self.flat_g, self.flat_m, self.flat_v, self.layer_starts, self.layer_sizes,
            np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(target, dtype=np.float64),
            np.ascontiguousarray(W, dtype=np.float64), orders, epoch, start, B,
            np.ascontiguousarray(step_size), np.ascontiguousarray(root_bc2),
            opt.betas[0], opt.betas[1], opt.eps, float(opt.weight_decay),
        )

    def _run_numpy(self, x, target, W, B: int, iterations: int, rng: np.random.Generator) -> None:
        K = x.shape[0]
        full = B == K
        orders, epoch, start = minibatch_schedule(rng, K, B, iterations)
        gradient = self._gradient
        if self.fast:
            gradient = self._gradient_folded
            if full:
                x, target, W = self._group_rows(x, target, W)
            if self.groups is None:
                # W_i d_i as the row-vector product d_i^T W_i^T: the same sums,
                # several times faster in NumPy's batched matmul at these sizes.
                W = np.ascontiguousarray(W.swapaxes(1, 2))
            x = np.concatenate([x, np.ones((K, 1))], axis=1)
            self._hidden = [np.ones((B, Wa.shape[1] + 1)) for Wa in self.p_aug[:-1]]  # last column stays 1
        gathered = -1  # the epoch whose rows xs, ts, Ws hold
        for step in range(iterations):
            if full:
                xb, tb, Wb = x, target, W
            else:
                if epoch[step] != gathered:
                    gathered = epoch[step]
                    perm = orders[gathered]
                    xs, ts, Ws = x[perm], target[perm], W[perm]
                a = start[step]
                xb, tb, Wb = xs[a : a + B], ts[a : a + B], Ws[a : a + B]
            gradient(xb, tb, Wb)
            self._adam_step()

    def _group_rows(self, x, target, W):
        """In fast full-batch mode: the rows reordered by groups of equal
        ``W_i`` if all groups have the same size (else unchanged), setting
        :attr:`groups`."""
        K, A = target.shape
        unique, inverse, counts = np.unique(W.reshape(K, A * A), axis=0, return_inverse=True, return_counts=True)
        if len(unique) == K or not np.all(counts == counts[0]):
            return x, target, W
        order = np.argsort(inverse.ravel(), kind="stable")
        self.groups = (np.ascontiguousarray(unique.reshape(-1, A, A).swapaxes(1, 2)), int(counts[0]))
        return x[order], target[order], W[order]

    def _gradient(self, x, target, W) -> None:
        """The gradient of the weighted loss into ``flat_g``."""
        p, grads = self.p, self.g
        L = len(p) // 2
        last = L - 1
        activations = [x]
        for i in range(L):
            x = x @ p[2 * i]
            x += p[2 * i + 1]
            if i < last:
                np.maximum(x, 0.0, out=x)
            activations.append(x)
        d = x - target
        g = (W @ d[:, :, None])[:, :, 0]
        g /= len(d)
        for i in range(last, -1, -1):
            if i < last:
                g *= activations[i + 1] > 0.0
            np.matmul(activations[i].T, g, out=grads[2 * i])
            np.sum(g, axis=0, out=grads[2 * i + 1])
            if i > 0:
                g = g @ p[2 * i].T

    def _gradient_folded(self, x, target, W) -> None:
        """Fast mode: the gradient into ``flat_g`` with the biases folded into
        the weights (``x`` carries a column of ones, see :meth:`__init__`)."""
        p, g_aug, hidden = self.p_aug, self.g_aug, self._hidden
        activations = [x]
        for Wa, h in zip(p[:-1], hidden):
            z = h[:, :-1]
            np.matmul(x, Wa, out=z)
            np.maximum(z, 0.0, out=z)
            activations.append(h)
            x = h
        d = x @ p[-1]
        d -= target
        if self.groups is not None:
            WT, n = self.groups  # (W d)^T = d^T W^T, group by group
            K, A = d.shape
            g = np.matmul(d.reshape(-1, n, A), WT).reshape(K, A)
        else:  # W holds W_i^T (see run)
            g = np.matmul(d[:, None, :], W)[:, 0, :]
        g /= len(d)
        for i in range(len(p) - 1, -1, -1):
            np.matmul(activations[i].T, g, out=g_aug[i])
            if i > 0:
                g = g @ p[i][:-1].T
                g *= activations[i][:, :-1] > 0.0

    def _adam_step(self) -> None:
        opt = self.optimizer
        opt.update(self.flat_p, self.flat_g, self.flat_m, self.flat_v, *opt.advance())


class GaussianMLPPolicy:
    """See the module docstring.

    Args:
        obs_dim: input size ``dO + dH`` (observation, then memory).
        action_dim: output size ``dU + dH`` (action, then memory write).
        memory_dim: ``dH`` (0 for a feedforward policy).
        config: network and training settings.
        seed: seeds the weight initialization and the minibatch order.
    """

    def __init__(self, obs_dim: int, action_dim: int, memory_dim: int, config: PolicyConfig, seed: int = 0):
        if memory_dim < 0 or memory_dim > min(obs_dim, action_dim):
            raise ValueError(f"memory_dim must be in [0, {min(obs_dim, action_dim)}]; got {memory_dim}")
        self.obs_dim, self.action_dim, self.memory_dim = obs_dim, action_dim, memory_dim
        self.config = config
        self.seed = seed
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x706F6C]))
        sizes = (obs_dim, *(int(h) for h in config.hidden_sizes), action_dim)
        self.net = MLP(sizes, self._rng, config.init_weight_std)
        self.variance = np.full(action_dim, config.init_var)
        self.obs_shift = np.zeros(obs_dim)
        self.obs_scale = np.ones(obs_dim)
        self.obs_scale[obs_dim - memory_dim :] = config.memory_input_scale
        self.normalization_frozen = False
        self.optimizer = Adam(self.net.params, config.learning_rate, config.weight_decay)
        self.updates = 0

    # ------------------------------------------------------------ acting
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """Mean action ``(..., dO+dH) -> (..., dU+dH)``."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {obs.shape[-1]} entries; the policy expects {self.obs_dim}")
        out = self.net(self._normalize(obs.reshape(-1, self.obs_dim)))
        return out.reshape(obs.shape[:-1] + (self.action_dim,))

    def act(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Mean plus ``sqrt(var) * noise`` (``noise`` of unit variance, or ``None``)."""
        mu = self.mean(obs)
        return mu if noise is None else mu + np.sqrt(self.variance) * noise

    is_sequence = False
    """A feedforward policy: ``mean`` depends on the current input only."""

    def initial_state(self, batch_size: int) -> None:
        """No hidden state (the protocol of :mod:`memgps.policies.base`)."""
        return None

    def step(self, obs: np.ndarray, state: None = None) -> tuple[np.ndarray, None]:
        """``(mean(obs), None)``: one step of the stepping protocol."""
        return self.mean(obs), None

    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        return (obs - self.obs_shift) * self.obs_scale

    # ---------------------------------------------------------- training
    def fit(
        self,
        obs: np.ndarray,
        target_mean: np.ndarray,
        target_precision: np.ndarray,
        weights: np.ndarray,
        ent_reg: float = 0.0,
    ) -> TrainReport:
        """Train the mean on teachers' action distributions and reset the variance.

        Rows may come with any leading shape, e.g. per trajectory ``(S, T, ...)``
        (what BADMM passes every policy): a feedforward policy flattens them.

        Args:
            obs: ``(K, dO+dH)`` inputs (or ``(..., dO+dH)``).
            target_mean: ``(K, dU+dH)``.
            target_precision: ``(K, dU+dH, dU+dH)``, symmetric positive definite.
            weights: ``(K,)`` non-negative row weights (BADMM's ``nu_t``).
            ent_reg: variance penalty (see the module docstring).
        """
        obs = np.asarray(obs, dtype=np.float64)
        lead = obs.shape[:-1]
        if np.shape(weights) == lead and len(lead) > 1:
            obs, target_mean, target_precision, weights = _flatten_rows(
                obs, target_mean, target_precision, weights, self.action_dim
            )
        K = obs.shape[0]
        shapes = {
            "obs": (obs.shape, (K, self.obs_dim)),
            "target_mean": (np.shape(target_mean), (K, self.action_dim)),
            "target_precision": (np.shape(target_precision), (K, self.action_dim, self.action_dim)),
            "weights": (np.shape(weights), (K,)),
        }
        for name, (got, want) in shapes.items():
            if tuple(got) != want:
                raise ValueError(f"{name} has shape {tuple(got)}; expected {want}")
        for name, arr in (("obs", obs), ("target_mean", target_mean), ("target_precision", target_precision), ("weights", weights)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        w = normalize_weights(np.asarray(weights, dtype=np.float64), self.config.weight_clip)
        if not self.normalization_frozen:
            self._freeze_normalization(obs)

        x = self._normalize(obs)
        target = np.asarray(target_mean, dtype=np.float64)
        # loss_i = 0.5 (mu - m)^T W_i (mu - m) with W_i = w_i P_i.
        W = np.asarray(target_precision, dtype=np.float64) * w[:, None, None]
        loss_start = weighted_loss(self.net(x), target, W)
        B = K if self.config.batch_size in (0, None) or self.config.batch_size >= K else self.config.batch_size
        _FusedTraining(self.net, self.optimizer, self.config.fast_gradient).run(
            x, target, W, B, self.config.train_iterations, self._rng
        )
        loss_end = weighted_loss(self.net(x), target, W)

        diag = np.einsum("kii->ki", np.asarray(target_precision, dtype=np.float64))
        self.variance = w.mean() / ((w[:, None] * diag).mean(axis=0) + 2.0 * ent_reg)
        self.updates += 1
        return TrainReport(loss_start, loss_end, K, self.config.train_iterations)

    def _freeze_normalization(self, obs: np.ndarray) -> None:
        n_phys = self.obs_dim - self.memory_dim
        phys = obs[:, :n_phys]
        std = np.maximum(phys.std(axis=0), self.config.obs_std_floor)
        self.obs_shift[:n_phys] = phys.mean(axis=0)
        self.obs_scale[:n_phys] = 1.0 / std
        self.normalization_frozen = True

    # -------------------------------------------------------- parameters
    def get_parameters(self) -> list[np.ndarray]:
        """Copies of the network's weights and biases (for averaging)."""
        return [p.copy() for p in self.net.params]

    def set_parameters(self, params) -> None:
        """Replace the network's weights and biases (shapes must match)."""
        self._set_params(params)

    def clone(self) -> GaussianMLPPolicy:
        """An independent copy (weights, variance, normalization; a fresh optimizer)."""
        other = GaussianMLPPolicy(self.obs_dim, self.action_dim, self.memory_dim, self.config, self.seed)
        other.copy_from(self)
        return other

    def copy_from(self, other: GaussianMLPPolicy) -> None:
        """Take ``other``'s weights, variance and input normalization."""
        self._set_params(other.net.params)
        self.variance = other.variance.copy()
        self.obs_shift = other.obs_shift.copy()
        self.obs_scale = other.obs_scale.copy()
        self.normalization_frozen = other.normalization_frozen
        self.updates = other.updates

    # ------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything training changes, as a state tree (see
        :mod:`memgps.core.state`): weights, Adam's moments, the minibatch
        generator, the variance and the input normalization. With it a
        policy built from the same arguments continues training exactly."""
        return {
            "params": [p.copy() for p in self.net.params],
            "adam": {
                "m": [m.copy() for m in self.optimizer.m],
                "v": [v.copy() for v in self.optimizer.v],
                "steps": self.optimizer.steps,
            },
            "generator": generator_state(self._rng),
            "variance": self.variance.copy(),
            "obs_shift": self.obs_shift.copy(),
            "obs_scale": self.obs_scale.copy(),
            "normalization_frozen": self.normalization_frozen,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self._set_params(state["params"])
        self.optimizer.m = [np.array(m, dtype=np.float64) for m in state["adam"]["m"]]
        self.optimizer.v = [np.array(v, dtype=np.float64) for v in state["adam"]["v"]]
        self.optimizer.steps = int(state["adam"]["steps"])
        set_generator_state(self._rng, state["generator"])
        self.variance = np.array(state["variance"], dtype=np.float64)
        self.obs_shift = np.array(state["obs_shift"], dtype=np.float64)
        self.obs_scale = np.array(state["obs_scale"], dtype=np.float64)
        self.normalization_frozen = bool(state["normalization_frozen"])
        self.updates = int(state["updates"])

    def _set_params(self, params) -> None:
        params = [np.array(p, dtype=np.float64) for p in params]
        if [p.shape for p in params] != [p.shape for p in self.net.params]:
            raise ValueError(
                f"parameter shapes {[p.shape for p in params]} do not match the network's "
                f"{[p.shape for p in self.net.params]}"
            )
        # In place: the optimizer holds no references, but callers may.
        for mine, new in zip(self.net.params, params):
            mine[...] = new

    # -------------------------------------------------------- persistence
    def state(self) -> dict:
        """What ``policy.pt`` holds: the constructor's arguments, the weights
        and the normalization, as tensors and plain data only, so that
        :meth:`load` can use ``torch.load(weights_only=True)``. (Training
        state, Adam's moments and the generator, lives in run checkpoints.)"""
        import torch

        return {
            "format": POLICY_FILE_FORMAT,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "memory_dim": self.memory_dim,
            "config": _plain_config(self.config),
            "seed": self.seed,
            "params": [torch.from_numpy(p.copy()) for p in self.net.params],
            "variance": torch.from_numpy(self.variance.copy()),
            "obs_shift": torch.from_numpy(self.obs_shift.copy()),
            "obs_scale": torch.from_numpy(self.obs_scale.copy()),
            "normalization_frozen": self.normalization_frozen,
            "updates": self.updates,
        }

    @classmethod
    def from_state(cls, state: dict) -> GaussianMLPPolicy:
        cfg = dict(state["config"])
        cfg["hidden_sizes"] = tuple(cfg["hidden_sizes"])
        policy = cls(state["obs_dim"], state["action_dim"], state["memory_dim"], PolicyConfig(**cfg), state["seed"])
        if "params" in state:
            params = [_numpy(p) for p in state["params"]]
        else:  # formats 1 and 2: a torch nn.Sequential state dict, weights (out, in)
            net = state["net"]
            names = sorted({k.rsplit(".", 1)[0] for k in net}, key=int)
            params = [a for n in names for a in (_numpy(net[f"{n}.weight"]).T, _numpy(net[f"{n}.bias"]))]
        policy._set_params(params)
        policy.variance = _numpy(state["variance"])
        policy.obs_shift = _numpy(state["obs_shift"])
        policy.obs_scale = _numpy(state["obs_scale"])
        policy.normalization_frozen = bool(state["normalization_frozen"])
        policy.updates = int(state["updates"])
        return policy

    def save(self, path: str | Path) -> None:
        """Write the policy to ``path`` (atomically: a temporary file, then a rename)."""
        save_policy_state(self.state(), path)

    @classmethod
    def load(cls, path: str | Path) -> GaussianMLPPolicy:
        """Read a policy written by :meth:`save`.

        Only tensors and plain data are unpickled (``weights_only=True``): a
        crafted file cannot run code. Raises :class:`ValueError` naming the
        file if it is empty, truncated, corrupt or not a memgps policy.
        """
        return policy_from_file(cls, path, read_policy_state(path))


def read_policy_state(path: str | Path) -> dict:
    """The content of a policy file, unpickling only tensors and plain data
    (``weights_only=True``); :class:`ValueError` naming the file otherwise."""
    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(_numpy_array_globals()):
            state = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises many types (pickle, zip, EOF, runtime)
        raise ValueError(f"{path} is not a readable memgps policy file ({_first_line(exc)})") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a memgps policy file (it holds a {type(state).__name__}, not a table)")
    return state


def policy_from_file(cls, path: str | Path, state: dict):
    """``cls.from_state(state)``; errors name the file."""
    try:
        return cls.from_state(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path} is not a memgps policy file ({type(exc).__name__}: {_first_line(exc)})") from exc


def save_policy_state(state: dict, path: str | Path) -> None:
    """Write a policy file atomically (a temporary file, then a rename)."""
    import torch

    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


POLICY_FILE_FORMAT = 3
"""Version of :meth:`GaussianMLPPolicy.state`: 3, the weights as a list of
``(in, out)`` / ``(out,)`` tensors; 2, a torch ``nn.Sequential`` state dict;
1, the same with NumPy arrays. All three load."""


def _numpy_array_globals() -> list:
    """What format-1 policy files need besides tensors: NumPy's float64 array
    reconstruction. These build arrays from bytes and run no other code, so
    old run folders stay loadable without trusting arbitrary pickles."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core.multiarray import _reconstruct
    names = [_reconstruct, (_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype]
    return names + [np.dtypes.Float64DType] if hasattr(np, "dtypes") else names


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _plain_config(config: PolicyConfig) -> dict:
    cfg = asdict(config)
    cfg["hidden_sizes"] = [int(h) for h in cfg["hidden_sizes"]]  # a list unpickles under weights_only
    return cfg


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):  # a tensor
        value = value.detach().cpu().numpy()
    return np.array(value, dtype=np.float64)


def _flatten_rows(obs, target_mean, target_precision, weights, action_dim: int):
    """Per-trajectory arrays ``(S, T, ...)`` as rows ``(S T, ...)``."""
    return (
        obs.reshape(-1, obs.shape[-1]),
        np.reshape(target_mean, (-1, action_dim)),
        np.reshape(target_precision, (-1, action_dim, action_dim)),
        np.reshape(weights, -1),
    )


def weighted_loss(out: np.ndarray, target: np.ndarray, W: np.ndarray) -> float:
    """``mean_i 0.5 (out_i - target_i)^T W_i (out_i - target_i)``."""
    d = out - target
    return float(0.5 * np.einsum("ki,kij,kj->", d, W, d) / len(d))


def _loss_and_grad(out: np.ndarray, target: np.ndarray, W: np.ndarray) -> tuple[float, np.ndarray]:
    d = out - target
    Wd = (W @ d[:, :, None])[:, :, 0]
    n = len(d)
    return 0.5 * float(np.sum(d * Wd)) / n, Wd / n


def normalize_weights(w: np.ndarray, clip: float = 2.0) -> np.ndarray:
    """Scale weights to mean 1, clip at ``clip`` times the median of the
    non-negligible ones, and divide by that median (``clip = 0``: scale to
    mean 1 only)."""
    if np.any(w < 0):
        raise ValueError("weights must be non-negative")
    total = w.sum()
    if total <= 0:
        return np.ones_like(w)
    w = w * (len(w) / total)
    if clip == 0:
        return w
    big = w[w > 1e-2]
    med = np.median(big) if big.size else 1.0
    return np.minimum(w, clip * med) / med
