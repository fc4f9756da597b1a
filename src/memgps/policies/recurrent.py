r"""Recurrent Gaussian policies trained by backpropagation through time: the
paper's LSTM and hybrid baselines.

Both act on the physical observation alone (no memory states) and carry an
LSTM's hidden state ``(h, c)`` along each trajectory, starting from zeros:

* ``lstm``: ``o_t -> LSTM -> [ReLU layers] -> linear -> mu_t``, the LSTM in
  place of the feedforward network's first hidden layer;
* ``hybrid`` (the paper's Fig. 2): the first layer is a ReLU branch and an LSTM
  branch side by side, ``[relu(W o_t + b); LSTM(o_{0..t})]``, followed by the
  rest of the feedforward network.

With ``hidden_sizes = (40, 40)`` the LSTM is ``LSTM(40) -> ReLU(40) -> linear``
(the feedforward net's depth and widths, its first layer made recurrent); with
``(10,)`` (nav2d) it is ``LSTM(10) -> linear``.

**Training** (:meth:`GaussianRecurrentPolicy.fit`) minimizes the same weighted
Gaussian negative log-likelihood of the teachers' action distributions as the
MLP, over whole trajectories ``(S, T)``:

.. math::
    \frac{1}{S T}\sum_{s}\sum_{t} \tfrac12 w_{st}\,(\mu_\theta(o_{s,0..t}) - m_{st})^\top
    P_{st} (\mu_\theta(o_{s,0..t}) - m_{st}) + \tfrac12 \lambda_{wd} |\theta|^2,

the per-trajectory sum over steps divided by a constant (so that
``weight_decay`` means what it means for the MLP); its gradient flows back
through every step of each trajectory (BPTT, by torch's autograd). Weights
are normalized like the MLP's; the variance has the MLP's closed form.
Inputs are standardized with statistics frozen at the first training call.

The LSTM's weights start uniform in ``+-1/sqrt(width)`` (torch's default),
its biases at 0 except the forget gate's at 1 (Jozefowicz et al. 2015: the
cell keeps its content early in training, so gradients reach far back);
feedforward layers start like the MLP's, ``N(0, init_weight_std^2)`` with zero
biases. The network computes in float32 by default: backpropagation through
time of these tiny networks is 2-5 times faster than in float64 on a CPU, and
float32's 1e-7 relative error is far below what the policy must resolve;
its inputs and outputs are float64 arrays like the rest of memgps.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Literal

import numpy as np
import torch

from memgps.core.state import generator_state, set_generator_state
from memgps.policies.config import PolicyConfig
from memgps.policies.files import normalization_state, set_normalization_state
from memgps.policies.gaussian import TrainReport, normalize_weights

Architecture = Literal["lstm", "hybrid"]
ARCHITECTURES: tuple[str, ...] = ("lstm", "hybrid")

LSTMState = tuple[np.ndarray, np.ndarray]
"""``(h, c)``, each ``(1, B, width)``: the LSTM's state for ``B`` trajectories."""


class SequenceNet(torch.nn.Module):
    """The mean network: a recurrent first layer, then feedforward layers.

    Args:
        obs_dim: input size.
        action_dim: output size.
        hidden_sizes: the feedforward network's hidden widths; the first
            becomes the recurrent layer (``lstm``) or the ReLU branch beside it
            (``hybrid``).
        lstm_width: the LSTM's width.
        architecture: ``"lstm"`` or ``"hybrid"``.
        dtype: the parameters' dtype.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...],
        lstm_width: int,
        architecture: Architecture,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {', '.join(ARCHITECTURES)}; got {architecture!r}")
        if not hidden_sizes:
            raise ValueError("hidden_sizes must name at least one layer (the first becomes the recurrent layer)")
        self.architecture = architecture
        self.lstm = torch.nn.LSTM(obs_dim, lstm_width, batch_first=True, dtype=dtype)
        self.branch = (
            torch.nn.Linear(obs_dim, hidden_sizes[0], dtype=dtype) if architecture == "hybrid" else None
        )
        width = lstm_width + (hidden_sizes[0] if self.branch is not None else 0)
        layers: list[torch.nn.Module] = []
        for size in hidden_sizes[1:]:
            layers += [torch.nn.Linear(width, size, dtype=dtype), torch.nn.ReLU()]
            width = size
        layers.append(torch.nn.Linear(width, action_dim, dtype=dtype))
        self.head = torch.nn.Sequential(*layers)

    def first_layer(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """The first layer's output ``(B, T, width)`` for inputs ``(B, T, obs_dim)``, and the LSTM state after them."""
        recurrent, state = self.lstm(x, state)
        if self.branch is None:
            return recurrent, state
        return torch.cat([torch.relu(self.branch(x)), recurrent], dim=-1), state

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        features, state = self.first_layer(x, state)
        return self.head(features), state

    def initialize(self, generator: torch.Generator, init_weight_std: float) -> None:
        """Seeded initialization (see the module docstring)."""
        bound = 1.0 / np.sqrt(self.lstm.hidden_size)
        H = self.lstm.hidden_size
        with torch.no_grad():
            for name, p in self.lstm.named_parameters():
                if name.startswith("weight"):
                    p.uniform_(-bound, bound, generator=generator)
                else:
                    p.zero_()
            # Gate order in torch's LSTM: input, forget, cell, output.
            self.lstm.bias_ih_l0[H : 2 * H] = 1.0
            for module in [self.branch, *self.head]:
                if isinstance(module, torch.nn.Linear):
                    module.weight.normal_(0.0, init_weight_std, generator=generator)
                    module.bias.zero_()


class GaussianRecurrentPolicy:
    """See the module docstring; the stepping protocol of :mod:`memgps.policies.base`.

    Args:
        obs_dim: input size ``dO`` (memory states are not used: ``memory_dim = 0``).
        action_dim: output size ``dU``.
        config: network and training settings (``hidden_sizes``, ``lstm_size``,
            ``train_iterations``, ``learning_rate``, ``weight_decay``,
            ``sequence_batch_size``, ``max_grad_norm``, ``init_var``, ...).
        seed: seeds the weights and the minibatch order.
        architecture: ``"lstm"`` or ``"hybrid"``.
        dtype: ``"float32"`` (default, fast) or ``"float64"`` (exact
            gradients, for tests).
    """

    is_sequence = True
    memory_dim = 0

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: PolicyConfig,
        seed: int = 0,
        architecture: Architecture = "lstm",
        dtype: Literal["float32", "float64"] = "float32",
    ):
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1; got {obs_dim}, {action_dim}")
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.config = config
        self.seed = seed
        self.architecture = architecture
        hidden = tuple(int(h) for h in config.hidden_sizes)
        if not hidden:
            raise ValueError("PolicyConfig.hidden_sizes must name at least one layer for a recurrent policy")
        if dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64'; got {dtype!r}")
        self.dtype = dtype
        self._torch_dtype = getattr(torch, dtype)
        self.net = SequenceNet(obs_dim, action_dim, hidden, config.lstm_width, architecture, self._torch_dtype)
        generator = torch.Generator().manual_seed(int(seed) * 7919 + 17)
        self.net.initialize(generator, config.init_weight_std)
        self._rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6C73746D]))
        self.optimizer = torch.optim.Adam(
            self.net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        self.variance = np.full(action_dim, config.init_var)
        self.obs_shift = np.zeros(obs_dim)
        self.obs_scale = np.ones(obs_dim)
        self.normalization_frozen = False
        self.updates = 0

    @classmethod
    def build(cls, kind: Architecture, layout, config: PolicyConfig, seed: int, torch_threads: int = 1,
              variance=None) -> GaussianRecurrentPolicy:
        """A fresh ``kind`` (``"lstm"`` or ``"hybrid"``) policy for a task's
        memory ``layout`` (see :func:`memgps.policies.make_policy`); torch
        limited to ``torch_threads`` threads and its generator seeded."""
        torch.set_num_threads(torch_threads)
        torch.manual_seed(seed)
        policy = cls(layout.aug_obs_dim, layout.aug_action_dim, config, seed=seed, architecture=kind)
        if variance is not None:
            policy.variance = np.array(variance, dtype=np.float64)
        return policy

    # ------------------------------------------------------------ acting
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """Mean actions ``(..., T, dO) -> (..., T, dU)``, each trajectory (the
        second-to-last axis is time) from the zero state."""
        obs = self._check_obs(obs, min_ndim=2)
        lead, T = obs.shape[:-2], obs.shape[-2]
        x = self._tensor(self._normalize(obs.reshape(-1, T, self.obs_dim)))
        with torch.no_grad():
            out, _ = self.net(x)
        return _array(out).reshape(lead + (T, self.action_dim))

    def initial_state(self, batch_size: int) -> LSTMState:
        """The zero state of ``batch_size`` trajectories."""
        zeros = np.zeros((1, int(batch_size), self.net.lstm.hidden_size))
        return zeros, zeros.copy()

    def step(self, obs: np.ndarray, state: LSTMState) -> tuple[np.ndarray, LSTMState]:
        """One step: ``obs (B, dO)`` and the state -> ``(mean (B, dU), next state)``."""
        obs = self._check_obs(obs, min_ndim=2)
        if obs.ndim != 2 or state[0].shape[1] != obs.shape[0]:
            raise ValueError(
                f"step() takes obs (B, {self.obs_dim}) and a state for B trajectories; "
                f"got obs {obs.shape} and a state for {state[0].shape[1]}"
            )
        x = self._tensor(self._normalize(obs)[:, None, :])
        with torch.no_grad():
            out, (h, c) = self.net(x, (self._tensor(state[0]), self._tensor(state[1])))
        return _array(out[:, 0]), (_array(h), _array(c))

    def act(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Mean of whole trajectories plus ``sqrt(var) * noise`` (see :meth:`mean`)."""
        mu = self.mean(obs)
        return mu if noise is None else mu + np.sqrt(self.variance) * noise

    def _check_obs(self, obs: np.ndarray, min_ndim: int) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim < min_ndim or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observations have shape {obs.shape}; this {self.architecture} policy expects "
                f"(..., T, {self.obs_dim}) sequences (time on the second-to-last axis)"
            )
        return obs

    def _normalize(self, obs: np.ndarray) -> np.ndarray:
        return (obs - self.obs_shift) * self.obs_scale

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, dtype=self._torch_dtype)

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
        """Train on whole trajectories by BPTT and reset the variance.

        Args:
            obs: ``(S, T, dO)`` the trajectories' observations.
            target_mean: ``(S, T, dU)``.
            target_precision: ``(S, T, dU, dU)``, symmetric positive definite.
            weights: ``(S, T)`` non-negative (BADMM's ``nu_t``).
            ent_reg: variance penalty (as for the MLP).
            learning_rate: Adam's step size for this call (as for the MLP).
        """
        obs, target, precision, w = self._checked_rows(obs, target_mean, target_precision, weights)
        S, T = w.shape
        if not self.normalization_frozen:
            self._freeze_normalization(obs.reshape(-1, self.obs_dim))
        x = self._tensor(self._normalize(obs))
        tgt = self._tensor(target)
        W = self._tensor(precision * w[..., None, None])
        loss_start = self._loss(x, tgt, W).item()
        B = S if self.config.sequence_batch_size in (0, None) else min(self.config.sequence_batch_size, S)
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.learning_rate if learning_rate is None else float(learning_rate)
        order, pos = self._rng.permutation(S), 0
        for _ in range(self.config.train_iterations):
            if B == S:
                idx = slice(None)
            else:
                if pos + B > S:
                    order, pos = self._rng.permutation(S), 0
                idx = torch.from_numpy(order[pos : pos + B])
                pos += B
            self._adam_step(x[idx], tgt[idx], W[idx])
        with torch.no_grad():
            loss_end = self._loss(x, tgt, W).item()
        diag = np.einsum("stii->sti", precision).reshape(-1, self.action_dim)
        wf = w.reshape(-1)
        self.variance = wf.mean() / ((wf[:, None] * diag).mean(axis=0) + 2.0 * ent_reg)
        self.updates += 1
        return TrainReport(loss_start, loss_end, S * T, self.config.train_iterations)

    def _adam_step(self, x: torch.Tensor, tgt: torch.Tensor, W: torch.Tensor) -> None:
        self.optimizer.zero_grad()
        self._loss(x, tgt, W).backward()
        if self.config.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.config.max_grad_norm)
        self.optimizer.step()

    def _loss(self, x: torch.Tensor, tgt: torch.Tensor, W: torch.Tensor) -> torch.Tensor:
        """``mean over (s, t) of 0.5 d^T W d`` with ``d = mu - target``, through time."""
        out, _ = self.net(x)
        d = out - tgt
        return 0.5 * torch.einsum("sti,stij,stj->", d, W, d) / (d.shape[0] * d.shape[1])

    def _checked_rows(self, obs, target_mean, target_precision, weights):
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 3:
            raise ValueError(f"obs has shape {obs.shape}; expected (S, T, {self.obs_dim}) trajectories")
        S, T = obs.shape[:2]
        dU = self.action_dim
        arrays = {
            "obs": (obs, (S, T, self.obs_dim)),
            "target_mean": (np.asarray(target_mean, dtype=np.float64), (S, T, dU)),
            "target_precision": (np.asarray(target_precision, dtype=np.float64), (S, T, dU, dU)),
            "weights": (np.asarray(weights, dtype=np.float64), (S, T)),
        }
        for name, (arr, want) in arrays.items():
            if arr.shape != want:
                raise ValueError(f"{name} has shape {arr.shape}; expected {want}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has non-finite entries")
        w = normalize_weights(arrays["weights"][0].reshape(-1)).reshape(S, T)
        return obs, arrays["target_mean"][0], arrays["target_precision"][0], w

    def _freeze_normalization(self, rows: np.ndarray) -> None:
        self.obs_shift = rows.mean(axis=0)
        self.obs_scale = 1.0 / np.maximum(rows.std(axis=0), self.config.obs_std_floor)
        self.normalization_frozen = True

    # -------------------------------------------------------- parameters
    def get_parameters(self) -> list[np.ndarray]:
        """Copies of the network's parameters (for averaging)."""
        return [p.detach().numpy().astype(np.float64) for p in self.net.parameters()]

    def set_parameters(self, params) -> None:
        """Replace the network's parameters (shapes must match)."""
        self._set_params(params)

    def clone(self) -> GaussianRecurrentPolicy:
        """An independent copy (weights, variance, normalization; a fresh optimizer)."""
        other = type(self)(
            self.obs_dim, self.action_dim, self.config, self.seed, self.architecture, self.dtype
        )
        other.copy_from(self)
        return other

    def copy_from(self, other: GaussianRecurrentPolicy) -> None:
        """Take ``other``'s parameters, variance and input normalization."""
        self._set_params(other.get_parameters())
        set_normalization_state(self, normalization_state(other))

    # ------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything training changes, as a state tree (see
        :mod:`memgps.core.state`): weights, Adam's moments and step counts,
        the minibatch generator, the variance and the input normalization."""
        return {
            "params": [p.detach().numpy().copy() for p in self.net.parameters()],
            "adam": self._adam_state(),
            "generator": generator_state(self._rng),
            **normalization_state(self),
        }

    def load_state_dict(self, state: dict) -> None:
        self._set_params(state["params"])
        self._load_adam_state(state["adam"])
        set_generator_state(self._rng, state["generator"])
        set_normalization_state(self, state)

    def _adam_state(self) -> dict:
        """Adam's per-parameter moments (empty lists before the first step)."""
        per_param = [self.optimizer.state.get(p, {}) for p in self.net.parameters()]
        if not all(per_param):
            return {"step": [], "exp_avg": [], "exp_avg_sq": []}
        return {
            "step": [float(s["step"]) for s in per_param],
            "exp_avg": [s["exp_avg"].numpy().copy() for s in per_param],
            "exp_avg_sq": [s["exp_avg_sq"].numpy().copy() for s in per_param],
        }

    def _load_adam_state(self, adam: dict) -> None:
        saved = self.optimizer.state_dict()
        saved["state"] = {
            i: {
                "step": torch.tensor(float(step)),
                "exp_avg": self._tensor(np.asarray(m, dtype=np.float64)),
                "exp_avg_sq": self._tensor(np.asarray(v, dtype=np.float64)),
            }
            for i, (step, m, v) in enumerate(zip(adam["step"], adam["exp_avg"], adam["exp_avg_sq"], strict=True))
        }
        self.optimizer.load_state_dict(saved)

    def _set_params(self, params) -> None:
        params = [np.asarray(p, dtype=np.float64) for p in params]
        mine = list(self.net.parameters())
        if [p.shape for p in params] != [tuple(p.shape) for p in mine]:
            raise ValueError(
                f"parameter shapes {[p.shape for p in params]} do not match the network's "
                f"{[tuple(p.shape) for p in mine]}"
            )
        with torch.no_grad():
            for p, new in zip(mine, params):
                p.copy_(self._tensor(new))

    # -------------------------------------------------------- policy files
    def file_state(self) -> dict:
        """This policy's part of a policy file (:mod:`memgps.policies.files`):
        the constructor's arguments, the weights, the variance and the
        normalization."""
        return {
            "kind": self.architecture,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "memory_dim": 0,
            "config": asdict(self.config),
            "seed": self.seed,
            "params": [p.detach().numpy().copy() for p in self.net.parameters()],
            **normalization_state(self),
        }

    @classmethod
    def from_file_state(cls, state: dict) -> GaussianRecurrentPolicy:
        config = PolicyConfig(**{**state["config"], "hidden_sizes": tuple(state["config"]["hidden_sizes"])})
        policy = cls(int(state["obs_dim"]), int(state["action_dim"]), config, int(state["seed"]), state["kind"])
        policy._set_params(state["params"])
        set_normalization_state(policy, state)
        return policy


def _array(tensor: torch.Tensor) -> np.ndarray:
    """A float64 array of a network output (or state)."""
    return tensor.detach().numpy().astype(np.float64)

