"""Env steps per second against the maze's size: ``python -m brax_safe.tools.maze_speed``.

The env alone (random actions, ``--num_envs`` envs, one jitted scan of ``--steps`` steps)
on the default maze and on generated mazes of growing size, each with the robot
colliding with every merged wall box and with the 4 local boxes
(``envs.point_maze.LOCAL_WALLS_ABOVE``), timed in turns (``--repeats`` rounds: a busy
machine slows every row alike), the median. Prints a table; ``--json`` writes its rows
with the machine and versions.
"""

from __future__ import annotations

import sys
import time

from brax_safe import tools

SIZES = ("9x7", "13x11", "15x13", "21x17", "25x21")


def _program(env, n: int, steps: int):
    import jax

    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    def roll(s, key):
        def body(s, k):
            return step(s, jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0)), None
        return jax.lax.scan(body, s, jax.random.split(key, steps))[0]

    f = jax.jit(roll)
    s = reset(jax.random.split(jax.random.PRNGKey(0), n))
    jax.block_until_ready(f(s, jax.random.PRNGKey(1)))  # compiled before the clock

    def run(seed: int) -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(f(s, jax.random.PRNGKey(seed)))
        return n * steps / (time.perf_counter() - t0)
    return run


def measure(sizes, num_envs: int, steps: int, repeats: int, maze_seed: int = 1) -> list[dict]:
    """The rows: ``{"maze", "cells", "wall_boxes", "walls", "steps_per_s", "rounds"}``;
    ``maze_seed``: the generated mazes' (``gen:SEED:WxH``)."""
    import numpy as np

    from envs.maze import load_maze
    from envs.point_maze import PointMazeHoles

    rows = []
    for spec in ("default", *(f"gen:{maze_seed}:{s}" for s in sizes)):
        maze = load_maze(spec)
        for local in ((False,) if spec == "default" else (False, True)):
            env = PointMazeHoles(spec, local_walls=local)
            rows.append({"maze": spec, "cells": f"{maze.ncols} x {maze.nrows}",
                         "wall_boxes": len(maze.wall_boxes()),
                         "walls": "4 local boxes" if local else "every box",
                         "run": _program(env, num_envs, steps)})
    rounds = tools.in_turns({i: r.pop("run") for i, r in enumerate(rows)}, repeats)
    for i, r in enumerate(rows):
        r.update(rounds=rounds[i], steps_per_s=float(np.median(rounds[i])))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("maze_speed", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=list(SIZES), help="generated mazes, WxH")
    p.add_argument("--num_envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=200, help="steps per row and round")
    p.add_argument("--repeats", type=int, default=5, help="rounds, rows in turn")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    if min(args.num_envs, args.steps, args.repeats) < 1:
        return tools.fail("maze_speed", "--num_envs, --steps and --repeats must be >= 1")
    from brax_safe import runtime

    runtime.quiet_mjx_import()
    from envs.maze import MazeError

    try:
        rows = measure(args.sizes, args.num_envs, args.steps, args.repeats)
    except MazeError as e:
        return tools.fail("maze_speed", str(e))
    base = rows[0]["steps_per_s"]
    print(f"| maze | cells | merged wall boxes | the robot collides with | env steps/s "
          f"({args.num_envs} envs, median of {args.repeats}) | x the default maze |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| `{r['maze']}` | {r['cells']} | {r['wall_boxes']} | {r['walls']} | "
              f"{r['steps_per_s']:,.0f} | {r['steps_per_s'] / base:.2f} |")
    if args.json:
        tools.write_rows(args.json, "maze_speed", argv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
