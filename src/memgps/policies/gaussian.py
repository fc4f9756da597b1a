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

import numpy as np

from memgps.core.state import generator_state, set_generator_state
from memgps.policies import mlp_kernel
from memgps.policies.config import PolicyConfig
from memgps.policies.files import normalization_state, set_normalization_state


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


def adam_steps(net: MLP, optimizer: Adam, x, target, W, batch_size: int, iterations: int,
               rng: np.random.Generator) -> None:
    """``iterations`` Adam steps of ``net`` on the weighted loss
    ``mean_batch 0.5 (net(x_i) - target_i)^T W_i (net(x_i) - target_i)``,
    minibatches of ``batch_size`` rows drawn by :func:`minibatch_schedule`.

    The steps run compiled (:mod:`memgps.policies.mlp_kernel`, Numba) when
    Numba is available and ``MEMGPS_NUMBA`` is not ``0``; otherwise they are
    the reference loop, :meth:`MLP.forward_backward` and :meth:`Adam.step`
    (:func:`reference_adam_steps`). The two give the same numbers bit for
    bit (``tests/test_mlp_trainer.py``).

    Shapes: ``x (K, in)``, ``target (K, out)``, ``W (K, out, out)``.
    """
    orders, epoch, start = minibatch_schedule(rng, x.shape[0], batch_size, iterations)
    if not mlp_kernel.available():
        reference_adam_steps(net, optimizer, x, target, W, batch_size, orders, epoch, start)
        return
    # The kernel works on one flat vector each for the parameters, their
    # gradient and Adam's moments: layer i's weights (row-major) from
    # starts[i], its bias right after them.
    shapes = [p.shape for p in net.params]
    sizes = np.array([shapes[0][0]] + [s[0] for s in shapes[1::2]], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum([int(np.prod(s)) for s in shapes])])
    flat_p, flat_m, flat_v = (np.concatenate([a.ravel() for a in arrays]) for arrays in
                              (net.params, optimizer.m, optimizer.v))
    step_size, root_bc2 = np.array([optimizer.advance() for _ in range(iterations)]).reshape(iterations, 2).T
    mlp_kernel.train(
        flat_p, np.empty_like(flat_p), flat_m, flat_v, np.asarray(offsets[:-1:2], dtype=np.int64), sizes,
        np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(target, dtype=np.float64),
        np.ascontiguousarray(W, dtype=np.float64), orders, epoch, start, batch_size,
        np.ascontiguousarray(step_size), np.ascontiguousarray(root_bc2),
        optimizer.betas[0], optimizer.betas[1], optimizer.eps, float(optimizer.weight_decay),
    )
    for flat, arrays in ((flat_p, net.params), (flat_m, optimizer.m), (flat_v, optimizer.v)):
        for a, lo, hi in zip(arrays, offsets[:-1], offsets[1:]):
            a[...] = flat[lo:hi].reshape(a.shape)


def reference_adam_steps(net: MLP, optimizer: Adam, x, target, W, batch_size: int, orders, epoch, start) -> None:
    """The Adam steps of :func:`adam_steps` in plain NumPy, step by step: the
    minibatch's rows, :meth:`MLP.forward_backward`, :meth:`Adam.step`."""
    full = batch_size >= x.shape[0]
    for step in range(len(epoch)):
        if full:
            xb, tb, Wb = x, target, W
        else:
            rows = orders[epoch[step]][start[step] : start[step] + batch_size]
            xb, tb, Wb = x[rows], target[rows], W[rows]
        _, grads = net.forward_backward(xb, lambda out: _loss_and_grad(out, tb, Wb))
        optimizer.step(net.params, grads)


class GaussianMLPPolicy:
    """See the module docstring.

    Args:
        obs_dim: input size ``dO + dH`` (observation, then memory).
        action_dim: output size ``dU + dH`` (action, then memory write).
        memory_dim: ``dH`` (0 for a feedforward policy).
        config: network and training settings.
        seed: seeds the weight initialization and the minibatch order.
    """

    kind = "mlp"
    """Its kind in policy files and :data:`~memgps.policies.files.POLICY_KINDS`."""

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

    @classmethod
    def build(cls, kind: str, layout, config: PolicyConfig, seed: int, torch_threads: int = 1,
              variance=None) -> GaussianMLPPolicy:
        """A fresh policy for a task's memory ``layout`` (see :func:`memgps.policies.make_policy`)."""
        policy = cls(layout.aug_obs_dim, layout.aug_action_dim, layout.memory_dim, config, seed=seed)
        if variance is not None:
            policy.variance = np.array(variance, dtype=np.float64)
        return policy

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
        learning_rate: float | None = None,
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
            learning_rate: Adam's step size for this call (None:
                ``config.learning_rate``; the algorithms pass
                :meth:`~memgps.policies.config.PolicyConfig.learning_rate_at`).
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
        self.optimizer.lr = self.config.learning_rate if learning_rate is None else float(learning_rate)
        adam_steps(self.net, self.optimizer, x, target, W, B, self.config.train_iterations, self._rng)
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
        other = type(self)(self.obs_dim, self.action_dim, self.memory_dim, self.config, self.seed)
        other.copy_from(self)
        return other

    def copy_from(self, other: GaussianMLPPolicy) -> None:
        """Take ``other``'s weights, variance and input normalization."""
        self._set_params(other.net.params)
        set_normalization_state(self, normalization_state(other))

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
            **normalization_state(self),
        }

    def load_state_dict(self, state: dict) -> None:
        self._set_params(state["params"])
        self.optimizer.m = [np.array(m, dtype=np.float64) for m in state["adam"]["m"]]
        self.optimizer.v = [np.array(v, dtype=np.float64) for v in state["adam"]["v"]]
        self.optimizer.steps = int(state["adam"]["steps"])
        set_generator_state(self._rng, state["generator"])
        set_normalization_state(self, state)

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

    # -------------------------------------------------------- policy files
    def file_state(self) -> dict:
        """This policy's part of a policy file (:mod:`memgps.policies.files`):
        the constructor's arguments, the weights and the normalization."""
        return {
            "kind": self.kind,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "memory_dim": self.memory_dim,
            "config": asdict(self.config),
            "seed": self.seed,
            "params": [p.copy() for p in self.net.params],
            **normalization_state(self),
        }

    @classmethod
    def from_file_state(cls, state: dict) -> GaussianMLPPolicy:
        config = PolicyConfig(**{**state["config"], "hidden_sizes": tuple(state["config"]["hidden_sizes"])})
        policy = cls(int(state["obs_dim"]), int(state["action_dim"]), int(state["memory_dim"]), config,
                     int(state["seed"]))
        policy._set_params(state["params"])
        set_normalization_state(policy, state)
        return policy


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
