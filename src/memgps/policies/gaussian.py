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
import torch
from torch import nn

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
        self._generator = torch.Generator().manual_seed(seed)
        layers: list[nn.Module] = []
        width = obs_dim
        for h in config.hidden_sizes:
            layers += [nn.Linear(width, int(h)), nn.ReLU()]
            width = int(h)
        layers.append(nn.Linear(width, action_dim))
        self.net = nn.Sequential(*layers).double()
        with torch.no_grad():
            for p in self.net.parameters():
                if p.ndim == 2:
                    p.normal_(0.0, config.init_weight_std, generator=self._generator)
                else:
                    p.zero_()
        self.variance = np.full(action_dim, config.init_var)
        self.obs_shift = np.zeros(obs_dim)
        self.obs_scale = np.ones(obs_dim)
        self.obs_scale[obs_dim - memory_dim :] = config.memory_input_scale
        self.normalization_frozen = False
        self.optimizer = _adam(self.net.parameters(), config.learning_rate, config.weight_decay)
        self.updates = 0

    # ------------------------------------------------------------ acting
    def mean(self, obs: np.ndarray) -> np.ndarray:
        """Mean action ``(..., dO+dH) -> (..., dU+dH)``."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {obs.shape[-1]} entries; the policy expects {self.obs_dim}")
        flat = obs.reshape(-1, self.obs_dim)
        with torch.no_grad():
            out = self.net(torch.from_numpy(self._normalize(flat))).numpy()
        return out.reshape(obs.shape[:-1] + (self.action_dim,))

    def act(self, obs: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Mean plus ``sqrt(var) * noise`` (``noise`` of unit variance, or ``None``)."""
        mu = self.mean(obs)
        return mu if noise is None else mu + np.sqrt(self.variance) * noise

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

        Args:
            obs: ``(K, dO+dH)`` inputs.
            target_mean: ``(K, dU+dH)``.
            target_precision: ``(K, dU+dH, dU+dH)``, symmetric positive definite.
            weights: ``(K,)`` non-negative row weights (BADMM's ``nu_t``).
            ent_reg: variance penalty (see the module docstring).
        """
        obs = np.asarray(obs, dtype=np.float64)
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
        w = normalize_weights(np.asarray(weights, dtype=np.float64))
        if not self.normalization_frozen:
            self._freeze_normalization(obs)

        x = torch.from_numpy(self._normalize(obs))
        # loss_i = 0.5 (mu - m)^T (w_i P_i) (mu - m) = 0.5 |R_i mu - R_i m|^2 with
        # R_i^T R_i = w_i P_i: whitening once makes each step two small ops.
        chol = np.linalg.cholesky(np.asarray(target_precision, dtype=np.float64) * w[:, None, None])
        R = torch.from_numpy(np.ascontiguousarray(np.swapaxes(chol, 1, 2)))
        Rm = torch.from_numpy(np.einsum("kij,kj->ki", np.swapaxes(chol, 1, 2), np.asarray(target_mean, np.float64)))

        def loss_of(idx: torch.Tensor | slice) -> torch.Tensor:
            y = (R[idx] @ self.net(x[idx]).unsqueeze(-1)).squeeze(-1) - Rm[idx]
            return 0.5 * (y * y).sum(-1).mean()

        with torch.no_grad():
            loss_start = float(loss_of(slice(None)))
        B = K if self.config.batch_size in (0, None) or self.config.batch_size >= K else self.config.batch_size
        perm = torch.randperm(K, generator=self._generator)
        pos = 0
        for _ in range(self.config.train_iterations):
            if B == K:
                idx: torch.Tensor | slice = slice(None)
            else:
                if pos + B > K:
                    perm = torch.randperm(K, generator=self._generator)
                    pos = 0
                idx = perm[pos : pos + B]
                pos += B
            self.optimizer.zero_grad(set_to_none=True)
            loss_of(idx).backward()
            self.optimizer.step()
        with torch.no_grad():
            loss_end = float(loss_of(slice(None)))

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

    # ------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything training changes, as a state tree (see
        :mod:`memgps.core.state`): weights, Adam's moments, the minibatch
        generator, the variance and the input normalization. With it a
        policy built from the same arguments continues training exactly."""
        return {
            "net": {name: _array(t) for name, t in self.net.state_dict().items()},
            "optimizer": _optimizer_state(self.optimizer),
            "generator": _array(self._generator.get_state()),
            "variance": self.variance.copy(),
            "obs_shift": self.obs_shift.copy(),
            "obs_scale": self.obs_scale.copy(),
            "normalization_frozen": self.normalization_frozen,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict({name: torch.from_numpy(np.array(a)) for name, a in state["net"].items()})
        _load_optimizer_state(self.optimizer, state["optimizer"])
        self._generator.set_state(torch.from_numpy(np.array(state["generator"], dtype=np.uint8)))
        self.variance = np.array(state["variance"], dtype=np.float64)
        self.obs_shift = np.array(state["obs_shift"], dtype=np.float64)
        self.obs_scale = np.array(state["obs_scale"], dtype=np.float64)
        self.normalization_frozen = bool(state["normalization_frozen"])
        self.updates = int(state["updates"])

    # -------------------------------------------------------- persistence
    def state(self) -> dict:
        """What ``policy.pt`` holds: the constructor's arguments, the weights
        and the normalization, as tensors and plain data only, so that
        :meth:`load` can use ``torch.load(weights_only=True)``. (Training
        state, Adam's moments and the generator, lives in run checkpoints.)"""
        return {
            "format": POLICY_FILE_FORMAT,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "memory_dim": self.memory_dim,
            "config": _plain_config(self.config),
            "seed": self.seed,
            "net": self.net.state_dict(),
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
        policy.net.load_state_dict(state["net"])
        policy.variance = _numpy(state["variance"])
        policy.obs_shift = _numpy(state["obs_shift"])
        policy.obs_scale = _numpy(state["obs_scale"])
        policy.normalization_frozen = bool(state["normalization_frozen"])
        policy.updates = int(state["updates"])
        return policy

    def save(self, path: str | Path) -> None:
        """Write the policy to ``path`` (atomically: a temporary file, then a rename)."""
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> GaussianMLPPolicy:
        """Read a policy written by :meth:`save`.

        Only tensors and plain data are unpickled (``weights_only=True``): a
        crafted file cannot run code. Raises :class:`ValueError` naming the
        file if it is empty, truncated, corrupt or not a memgps policy.
        """
        path = Path(path)
        try:
            with torch.serialization.safe_globals(_numpy_array_globals()):
                state = torch.load(path, weights_only=True)
        except Exception as exc:  # torch raises many types (pickle, zip, EOF, runtime)
            raise ValueError(f"{path} is not a readable memgps policy file ({_first_line(exc)})") from exc
        try:
            return cls.from_state(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{path} is not a memgps policy file ({type(exc).__name__}: {_first_line(exc)})") from exc


POLICY_FILE_FORMAT = 2
"""Version of :meth:`GaussianMLPPolicy.state`; 2: tensors only (1 held NumPy arrays)."""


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


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


def _numpy(value) -> np.ndarray:
    return (value.numpy() if torch.is_tensor(value) else np.asarray(value)).astype(np.float64)


def _optimizer_state(optimizer: torch.optim.Optimizer) -> dict:
    """The per-parameter state (for Adam: ``step``, ``exp_avg``, ``exp_avg_sq``),
    one entry per parameter in order (``None`` before the first step).
    Hyper-parameters are not saved: they come from the config."""
    state = optimizer.state_dict()["state"]
    count = sum(len(g["params"]) for g in optimizer.param_groups)
    return {
        "params": [
            None if i not in state else {k: _array(v) if torch.is_tensor(v) else v for k, v in state[i].items()}
            for i in range(count)
        ]
    }


def _load_optimizer_state(optimizer: torch.optim.Optimizer, saved: dict) -> None:
    current = optimizer.state_dict()
    state = {
        i: {k: torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v for k, v in s.items()}
        for i, s in enumerate(saved["params"])
        if s is not None
    }
    optimizer.load_state_dict({"state": state, "param_groups": current["param_groups"]})


def _adam(params, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    """Adam; ``weight_decay`` adds ``wd * theta`` to the gradient, the gradient of
    ``0.5 wd |theta|^2``. The fused kernel is much faster for small networks."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - builds without fused Adam
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


def normalize_weights(w: np.ndarray) -> np.ndarray:
    """Scale weights to mean 1, clip at twice the median of the non-negligible
    ones, and divide by that median."""
    if np.any(w < 0):
        raise ValueError("weights must be non-negative")
    total = w.sum()
    if total <= 0:
        return np.ones_like(w)
    w = w * (len(w) / total)
    big = w[w > 1e-2]
    med = np.median(big) if big.size else 1.0
    return np.minimum(w, 2.0 * med) / med
