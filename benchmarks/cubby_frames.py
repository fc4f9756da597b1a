"""Render the cubby task's four conditions at the start and at the end of a
trained policy's episode, and a probe of the touch design, frame by frame
(the frames of ``docs/tasks/cubby.md``).

Rolls the run's delivered policy out (its mean actions) in
``memgps/Cubby-v0``, with the run's task options (the cue or the touch
design), once per condition, headless (``rgb_array``; EGL is picked
automatically on Linux, see :mod:`memgps.tasks.arm`), and writes
``OUT/PREFIX_<object>_<slot>_start.png`` and ``..._end.png``, plus a contact
sheet ``OUT/PREFIX_frames.png`` (conditions in columns, start above end).
With ``--probe CONDITION STEP [STEP ...]`` it also writes
``OUT/PREFIX_probe.png``, that condition's frames at those steps in a row,
with the touch reading of each (the touch design's probing motion).

Usage::

    python benchmarks/cubby_frames.py RUN_DIR [--out docs/tasks] [--prefix cubby] [--width 480 --height 360]
    python benchmarks/cubby_frames.py RUN_DIR --prefix cubby_touch --probe 1 0 25 50 80 110 149
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from memgps.tasks import mujoco_physics  # noqa: F401  (first: picks MUJOCO_GL before mujoco loads)

from memgps.experiments.run_folder import load_folder_config  # noqa: E402
from memgps.experiments.runner import load_policy  # noqa: E402
from memgps.tasks.cubby import CONDITIONS  # noqa: E402
from memgps.tasks.env import make_env  # noqa: E402


def save_png(image: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(path, image)


def render_episode(env, policy, condition: int, steps=()) -> tuple[dict[int, np.ndarray], list[float], dict]:
    """One episode of ``condition``: the frames at ``steps`` (and the first
    and the last), the observed touch reading per step (empty without a
    sensor) and the last info."""
    obs, info = env.reset(seed=0, options={"condition": condition})
    policy.reset()
    task = env.unwrapped.task
    touch_at = task.obs_dim - task.cue_dim - 1 if getattr(task, "sensor_dim", 0) else None
    frames, touch, t = {0: env.render()}, [], 0
    terminated = truncated = False
    while not (terminated or truncated):
        if touch_at is not None:
            touch.append(float(obs[touch_at]))
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        t += 1
        if t in steps:
            frames[t] = env.render()
    frames[-1] = frames[t] if t in frames else env.render()
    return frames, touch, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--out", default="docs/tasks")
    parser.add_argument("--prefix", default="cubby", help="file names start with this")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--probe", nargs="+", type=int, metavar="N",
                        help="a condition, then the steps to render of its episode")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    config = load_folder_config(args.run_dir)
    if config.task != "cubby":
        parser.error(f"{args.run_dir} is a run of task {config.task!r}, not cubby")
    policy = load_policy(args.run_dir)
    env = make_env("cubby", render_mode="rgb_array", width=args.width, height=args.height, **dict(config.task_options))
    columns = []
    for c, (obj, slot) in enumerate(CONDITIONS):
        frames, _, info = render_episode(env, policy, c)
        name = f"{args.prefix}_{obj}_{slot}"
        save_png(frames[0], out / f"{name}_start.png")
        save_png(frames[-1], out / f"{name}_end.png")
        print(f"{obj}_{slot}: final distance {info['distance']:.4f} m ({'success' if info['success'] else 'FAIL'})")
        columns.append(np.concatenate([frames[0], frames[-1]], axis=0))
    save_png(np.concatenate(columns, axis=1), out / f"{args.prefix}_frames.png")
    if args.probe:
        condition, steps = args.probe[0], args.probe[1:]
        frames, touch, _ = render_episode(env, policy, condition, steps=set(steps))
        row = [frames[s] for s in steps]
        save_png(np.concatenate(row, axis=1), out / f"{args.prefix}_probe.png")
        obj, slot = CONDITIONS[condition]
        print(f"probe, {obj}/{slot}: steps {steps}; observed touch tanh(s/scale) at them: "
              + " ".join(f"{touch[s]:.2f}" if s < len(touch) else "-" for s in steps))
        if touch:
            felt = [t for t, v in enumerate(touch) if v > 0.5]
            print(f"  touch > 0.5 at steps {felt[0] if felt else '-'}..{felt[-1] if felt else '-'} "
                  f"({len(felt)} steps)")
    env.close()


if __name__ == "__main__":
    main()
