r"""Where a trained policy loses accuracy: per-iteration diagnostics of a run.

After each iteration the runner compares three things per condition:

* the **teachers** (the linear-Gaussian controllers that will be sampled
  next), rolled out noise-free on the augmented system;
* the **policy**, rolled out noise-free (the evaluation rollout);
* the **policy against the teachers**, as the imitation error
  ``mu_pi(o~) - (K_t x~ + k_t)`` at two sets of states: the teachers' own
  samples (what the policy was trained on) and the policy's own rollout
  (what it meets when it acts alone).

Errors are *whitened* by the teacher's precision,
``e = sqrt(mean_t (d^T P_t d))``, so 1 means "one teacher standard deviation
off", comparable across tasks and dimensions. Shapes: ``M`` conditions, ``N``
samples, ``T`` steps; every returned list has one value per condition.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from memgps.core.lingauss import LinearGaussianController
from memgps.core.memory import MemoryLayout
from memgps.sampling import SampleBatch, run_augmented
from memgps.tasks.base import Task


def whitened_error(diff: np.ndarray, precision: np.ndarray) -> np.ndarray:
    """``sqrt(mean over samples and steps of d^T P_t d)`` per condition.

    Args:
        diff: ``(M, N, T, dU)`` action differences.
        precision: ``(M, T, dU, dU)`` the teachers' precisions.

    Returns:
        ``(M,)``.
    """
    quad = np.einsum("mntu,mtuv,mntv->mnt", diff, precision, diff)
    return np.sqrt(np.maximum(quad, 0.0).mean(axis=(1, 2)))


def teacher_rollout(task: Task, teachers: LinearGaussianController, layout: MemoryLayout) -> np.ndarray:
    """Noise-free augmented states ``(M, T, dX+dH)`` of each condition's teacher mean."""
    X, _, _, _ = run_augmented(task, np.arange(task.num_conditions), lambda t, x, o: teachers.act(t, x), layout)
    return X


def iteration_diagnostics(
    task: Task,
    layout: MemoryLayout,
    teachers: LinearGaussianController,
    samples: SampleBatch,
    policy_mean: Callable[[np.ndarray], np.ndarray],
    policy_states: np.ndarray,
    policy_observations: np.ndarray,
) -> dict[str, list[float]]:
    """The diagnostics of one iteration (see the module docstring).

    Args:
        task, layout: the run's.
        teachers: ``(M, ...)`` the teachers after the iteration.
        samples: the iteration's teacher samples (the policy's training states).
        policy_mean: ``[o; h] -> [u; a]``.
        policy_states, policy_observations: ``(M, T, ...)`` the policy's
            noise-free evaluation rollout (augmented).

    Returns:
        ``teacher_distance`` (the task metric of the teachers' mean rollout),
        ``imitation_error_samples``, ``imitation_error_rollout`` (whitened),
        ``imitation_error_memory_rollout`` (whitened, memory writes only),
        ``memory_gap`` (RMS over time of ``|h_policy - h_teacher|``),
        ``state_gap`` (RMS over time of the physical state difference).
    """
    conditions = np.arange(task.num_conditions)
    dX, dU = layout.state_dim, layout.action_dim
    X_teacher = teacher_rollout(task, teachers, layout)
    teacher_distance = task.distance(X_teacher[..., :dX], conditions)

    on_samples = policy_mean(samples.observations) - teachers.mean_actions(samples.states)
    on_rollout = policy_mean(policy_observations) - teachers.mean_actions(policy_states[:, None])[:, 0]
    err_samples = whitened_error(on_samples, teachers.precision)
    err_rollout = whitened_error(on_rollout[:, None], teachers.precision)
    out = {
        "teacher_distance": teacher_distance.tolist(),
        "imitation_error_samples": err_samples.tolist(),
        "imitation_error_rollout": err_rollout.tolist(),
        "state_gap": _rms(policy_states[..., :dX] - X_teacher[..., :dX]).tolist(),
    }
    if layout.memory_dim:
        mem_prec = teachers.precision[..., dU:, dU:]
        out["imitation_error_memory_rollout"] = whitened_error(on_rollout[:, None, :, dU:], mem_prec).tolist()
        out["memory_gap"] = _rms(policy_states[..., dX:] - X_teacher[..., dX:]).tolist()
    return out


def _rms(d: np.ndarray) -> np.ndarray:
    """``(M, T, D) -> (M,)``: RMS over time of the Euclidean norm."""
    return np.sqrt(np.mean(np.sum(d * d, axis=-1), axis=-1))
