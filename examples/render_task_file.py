"""Render a trained policy on a task file: one frame per condition at the
first and at the last step, headless (MUJOCO_GL=egl or osmesa).

    MUJOCO_GL=egl python examples/render_task_file.py RUN_DIR examples/reacher_cue.toml docs/figures/reacher_cue.png
"""
import sys
import gymnasium as gym
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import memgps
from memgps.experiments.evaluation import rollout_policy_in_env

run, task_file, out = sys.argv[1:4]
policy = memgps.load_policy(run)
env = gym.make("memgps/MujocoTask-v0", file=task_file, render_mode="rgb_array")
task = env.unwrapped.task
M = task.num_conditions
fig, axes = plt.subplots(2, M, figsize=(3 * M, 6.3))
for m in range(M):
    obs, info = env.reset(seed=0, options={"condition": m})
    policy.reset()
    axes[0, m].imshow(env.render())
    axes[0, m].set_title(f"{task.condition_names()[m]}: t = 0", fontsize=9)
    done = False
    while not done:
        obs, r, term, trunc, info = env.step(policy.act(obs))
        done = term or trunc
    axes[1, m].imshow(env.render())
    axes[1, m].set_title(f"t = {task.horizon}: {100 * info['distance']:.1f} cm ({'success' if info['success'] else 'fail'})", fontsize=9)
for ax in axes.flat:
    ax.axis("off")
fig.suptitle(f"{task.name}: {policy.task_name} policy from {run}", fontsize=10)
fig.tight_layout()
fig.savefig(out, dpi=80)
print(out)
