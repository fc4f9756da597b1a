"""Render the cubby task's four conditions at the start and at the end of a
trained policy's episode (the frames of ``docs/tasks/cubby.md``).

Rolls the run's delivered policy out (its mean actions) in
``memgps/Cubby-v0`` once per condition, headless (``rgb_array``; EGL is
picked automatically on Linux, see :mod:`memgps.tasks.arm`), and writes
``OUT/cubby_<object>_<slot>_start.png`` and ``..._end.png``, plus a contact
sheet ``OUT/cubby_frames.png`` (conditions in columns, start above end).

Usage::

    python benchmarks/cubby_frames.py RUN_DIR [--out docs/tasks] [--width 480 --height 360]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from memgps.tasks import mujoco_physics  # noqa: F401  (first: picks MUJOCO_GL before mujoco loads)

from memgps.experiments.runner import load_policy  # noqa: E402
from memgps.tasks.cubby import CONDITIONS  # noqa: E402
from memgps.tasks.env import make_env  # noqa: E402


def save_png(image: np.ndarray, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imsave(path, image)


def render_episodes(run_dir: str, width: int, height: int) -> list[tuple[str, np.ndarray, np.ndarray, float, bool]]:
    """Per condition: its name, the first and last frames, the final distance and success."""
    policy = load_policy(run_dir)
    env = make_env("cubby", render_mode="rgb_array", width=width, height=height)
    out = []
    for c, (obj, slot) in enumerate(CONDITIONS):
        obs, info = env.reset(seed=0, options={"condition": c})
        policy.reset()
        start = env.render()
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
        end = env.render()
        out.append((f"{obj}_{slot}", start, end, info["distance"], info["success"]))
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--out", default="docs/tasks")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = render_episodes(args.run_dir, args.width, args.height)
    for name, start, end, distance, success in episodes:
        save_png(start, out / f"cubby_{name}_start.png")
        save_png(end, out / f"cubby_{name}_end.png")
        print(f"{name}: final distance {distance:.4f} m ({'success' if success else 'FAIL'})")
    sheet = np.concatenate(
        [np.concatenate([start, end], axis=0) for _, start, end, _, _ in episodes], axis=1
    )
    save_png(sheet, out / "cubby_frames.png")


if __name__ == "__main__":
    main()
