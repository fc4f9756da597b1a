"""Using a trained policy: load it, roll it out on any environment, get the metric.

::

    import gymnasium as gym, memgps
    policy = memgps.load_policy("runs/nav2d-memory-seed0")
    env = gym.make("memgps/Nav2D-v0", starts=[(0.5, 0.9), (-1.0, 0.2)])
    result = memgps.rollout_policy_in_env(policy, env, condition=1)
    print(result.distance, result.success)

The policy carries its memory from step to step (``h_0 = 0``, ``h_{t+1} = h_t + a_t``)
and, for recurrent policies (LSTM, hybrid), its hidden state; rollouts are
noise-free unless a generator is passed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from memgps.core.memory import MemoryLayout
from memgps.errors import RunFolderError


def run_folder_argument(run_dir) -> Path:
    """``run_dir`` as a run folder. A file there (``RUN/policy.npz``,
    ``RUN/policy.pt``, ``RUN/results.json``) is a :class:`RunFolderError`
    saying to give the folder, rather than looking for ``policy.pt/config.toml``."""
    path = Path(run_dir)
    if path.is_file():
        raise RunFolderError(f"{str(path)!r} is a file: give the run folder ({str(path.parent)!r}), "
                             f"not the {path.name} in it")
    return path


class TrainedPolicy:
    """A trained network together with its memory and hidden state.

    Args:
        network: any policy of :mod:`memgps.policies` (input ``[o; h]``,
            output ``[u; a]``; the stepping protocol of
            :mod:`memgps.policies.base`).
        layout: the memory layout of the task it was trained on.
        task_name: registry name of that task (``"mujoco"`` for a task file).
        trained_task: the task's own name (``task.name``): the registry name
            for a registered task (the default), the ``name`` a task file
            declares. An env must run a task of this name.
    """

    def __init__(self, network, layout: MemoryLayout, task_name: str, trained_task: str | None = None):
        self.network = network
        self.layout = layout
        self.task_name = task_name
        self.trained_task = task_name if trained_task is None else trained_task
        self.memory = np.zeros(layout.memory_dim)
        self.hidden = network.initial_state(1)

    @property
    def memory_dim(self) -> int:
        return self.layout.memory_dim

    def reset(self) -> None:
        """Clear the memory (``h = 0``) and the hidden state; call at the start of every episode."""
        self.memory = np.zeros(self.layout.memory_dim)
        self.hidden = self.network.initial_state(1)

    def act(self, observation: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The physical action for ``observation`` (``(dO,)``); updates the memory and the hidden state.

        With ``rng`` the action is sampled from the policy's Gaussian, else its mean.
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (self.layout.obs_dim,):
            raise ValueError(
                f"observation has shape {obs.shape}; this policy was trained on observations of "
                f"shape ({self.layout.obs_dim},) (task {self.task_name!r})"
            )
        mean, self.hidden = self.network.step(self.layout.augment(obs, self.memory)[None], self.hidden)
        ua = mean[0]
        if rng is not None:
            ua = ua + np.sqrt(self.network.variance) * rng.standard_normal(self.layout.aug_action_dim)
        u, a = self.layout.split_actions(ua)
        self.memory = self.memory + a
        return u

    def mean_batch(self, aug_obs: np.ndarray) -> np.ndarray:
        """Network mean on augmented observations ``(..., dO+dH)`` (no memory
        update); a recurrent network reads ``(..., T, dO)`` as trajectories."""
        return self.network.mean(aug_obs)


def check_env_for_policy(policy: TrainedPolicy, env) -> None:
    """``env`` is a memgps env of the task ``policy`` was trained on: an env of
    another package has no ``info["state"]`` or metric, and one of another
    task with the same shapes would run without a word. ``ValueError`` otherwise."""
    from memgps.tasks.env import TaskEnv
    from memgps.tasks.registry import FILE_TASK, TASKS

    inner = getattr(env, "unwrapped", env)
    spec = getattr(env, "spec", None)
    label = spec.id if spec is not None else type(inner).__name__
    trained_on = getattr(policy, "task_name", None)
    wanted = repr(TASKS[trained_on].env_id) if trained_on in TASKS else f"the env of task {trained_on!r}"
    if not isinstance(inner, TaskEnv):
        raise ValueError(f"env {label!r} is not a memgps env (its info has no state or task metric); "
                         f"this policy runs in {wanted}")
    # Which task the env runs: its registry name (an env of gym.make or
    # make_env knows it) and the task's own name (a task file's ``name``).
    env_task = getattr(inner, "registered_task", None)
    if trained_on is not None and env_task is not None and env_task != trained_on:
        raise ValueError(f"env {label!r} runs task {env_task!r}, but this policy was trained on task "
                         f"{trained_on!r}: roll it out in {wanted}")
    trained_task, env_name = getattr(policy, "trained_task", trained_on), getattr(inner.task, "name", None)
    if trained_task is not None and env_name is not None and env_name != trained_task:
        if trained_on == FILE_TASK:
            raise ValueError(f"env {label!r} runs the task file {env_name!r}, but this policy was trained on the "
                             f"task file {trained_task!r}: make the env from that file (gym.make({wanted}, file=...))")
        raise ValueError(f"env {label!r} runs task {env_name!r}, but this policy was trained on task "
                         f"{trained_task!r}: roll it out in {wanted}")


@dataclass(frozen=True)
class EpisodeResult:
    """One episode of a policy in an environment.

    Attributes:
        distance: the task metric (``info["distance"]`` at the last step).
        success: ``info["success"]``.
        states: ``(T, dX)`` full states ``info["state"]`` before each action.
        observations: ``(T, dO)``.
        actions: ``(T, dU)``.
        memory: ``(T, dH)`` the memory before each action.
        total_reward: sum of rewards.
    """

    distance: float
    success: bool
    states: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    memory: np.ndarray
    total_reward: float


def rollout_policy_in_env(
    policy: TrainedPolicy,
    env,
    condition: int | None = None,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
) -> EpisodeResult:
    """Run one episode of ``policy`` in a memgps Gymnasium ``env``.

    Args:
        policy: from :func:`memgps.load_policy`.
        env: any memgps environment of the policy's task, made with any
            constructor arguments (e.g. other start positions).
        condition: which of the env's conditions to start (``None``: drawn from
            the env's generator).
        seed: passed to ``env.reset``.
        rng: sample actions with this generator (``None``: the policy's mean).

    Returns:
        The :class:`EpisodeResult`, whose ``distance`` and ``success`` are the
        task metric.
    """
    check_env_for_policy(policy, env)
    options = None if condition is None else {"condition": condition}  # the env checks it
    obs, info = env.reset(seed=seed, options=options)
    policy.reset()
    states, observations, actions, memory = [], [], [], []
    total = 0.0
    while True:
        states.append(info["state"])
        observations.append(obs)
        memory.append(policy.memory.copy())
        u = policy.act(obs, rng)
        actions.append(u)
        obs, reward, terminated, truncated, info = env.step(u)
        total += float(reward)
        if terminated or truncated:
            break
    return EpisodeResult(
        distance=float(info["distance"]),
        success=bool(info["success"]),
        states=np.asarray(states),
        observations=np.asarray(observations),
        actions=np.asarray(actions),
        memory=np.asarray(memory),
        total_reward=total,
    )
