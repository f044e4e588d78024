"""Where a run's fixed seconds go on this machine, before and after training: ``python -m
brax_safe.tools.startup_timing [--episodes 256] [--steps 1000]`` prints one table.

Each import and the device start is timed in a fresh child process, in train.py's order (jax,
its devices, ``mujoco.mjx``, Brax, the rest of ``brax_safe``); the final eval's figures (the
trajectory figure, the animation's frames, the GIF) are timed here on random walks of
``--episodes`` robots for up to ``--steps`` steps on the default maze (issue 55).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

from brax_safe import tools

#: The child's steps, each timed after the ones before it.
CHILD = r"""
import json, sys, time
t = {}
def step(name, f):
    t0 = time.perf_counter(); f(); t[name] = round(time.perf_counter() - t0, 2)
step("import jax", lambda: __import__("jax"))
step("jax's devices (the backend's start)", lambda: __import__("jax").devices())
step("import mujoco.mjx", lambda: __import__("mujoco.mjx"))
step("import brax's PPO", lambda: __import__("brax.training.agents.ppo.train"))
step("import brax_safe.cli (the rest)", lambda: __import__("brax_safe.cli"))
print(json.dumps(t))
"""


def child_steps() -> dict:
    """The imports' and the device start's seconds, in a fresh interpreter."""
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(out.stderr.strip().splitlines()[-1])
    steps = json.loads(out.stdout.strip().splitlines()[-1])
    steps["the whole child, its interpreter's start included"] = round(
        time.perf_counter() - t0, 2)
    return steps


def figure_steps(episodes: int, steps: int, seed: int = 0) -> dict:
    """The final eval's figures on ``episodes`` random walks of up to ``steps`` steps."""
    import numpy as np

    t0 = time.perf_counter()
    from brax_safe import plots, render
    from envs.maze import load_maze
    out = {"import matplotlib and the plots": round(time.perf_counter() - t0, 2)}
    maze = load_maze("default")
    rng = np.random.default_rng(seed)
    paths = [(np.cumsum(rng.normal(0, 0.01, (int(rng.integers(steps // 5, steps + 1)), 2)), 0)
              + np.asarray(maze.start_xy)).astype(np.float32) for _ in range(episodes)]
    hits = [np.zeros((0, 2))] * episodes
    t0 = time.perf_counter()
    plots.plot_trajectories(maze, paths, None, "timing", hole_hits=hits)
    out["the trajectory figure"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    frames = render.frames(maze, paths, hits, None, title="timing")
    out[f"the animation's {len(frames)} frames"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    render.gif_bytes(frames)
    out["the GIF"] = round(time.perf_counter() - t0, 2)
    return out


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("startup_timing", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=256, help="eval episodes drawn (256)")
    p.add_argument("--steps", type=int, default=1000, help="their longest, in steps (1000)")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.steps < 2:
        return tools.fail("startup_timing", "--episodes must be at least 1 and --steps 2")
    try:
        rows = {**child_steps(), **figure_steps(args.episodes, args.steps)}
    except RuntimeError as e:
        return tools.fail("startup_timing", f"the timed child failed: {e}")
    print("| step | s |\n|---|---|")
    for name, s in rows.items():
        print(f"| {name} | {s:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
