"""The online shield's field and route programs timed on this machine's default backend, the
code before (commit 72b3b46's distance transform and whole-grid sweeps) beside today's:
``python -m brax_safe.tools.field_timing MAZE ...``, one JSON line per maze (issue 58).
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from brax_safe import tools
from envs import geodesic as g
from envs.maze import load_maze


def old_transform(mask):
    h, w = mask.shape
    big = jnp.float32(1e9)
    r = jnp.arange(h, dtype=jnp.float32)
    c = jnp.arange(w, dtype=jnp.float32)
    dr = (r[:, None] - r[None, :]) ** 2
    col = jnp.min(jnp.where(mask[None, :, :], dr[:, :, None], big), axis=1)
    dc = (c[:, None] - c[None, :]) ** 2
    return jnp.sqrt(jnp.min(col[:, None, :] + dc[None, :, :], axis=2))


def median_ms(f, x, n=7):
    jax.block_until_ready(f(x))
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(x))
        ts.append(time.perf_counter() - t)
    return round(float(np.median(ts)) * 1e3, 2)


def main(argv: list[str] | None = None) -> int:
    p = tools.Parser("field_timing", description=__doc__.splitlines()[0])
    p.add_argument("mazes", nargs="+", help="built-in mazes or gen:SEED")
    args = p.parse_args(argv)
    for maze in args.mazes:
        m = load_maze(maze)
        own = m.distance_field(g.RESOLUTION)  # the filter's grid too
        rng = np.random.default_rng(0)
        mask = jnp.asarray(rng.random(own.free.shape) < 0.001)
        goal = own.node(m.goal_xy)
        route_free = jnp.asarray(own.free & (rng.random(own.free.shape) > 0.02))
        row = {"maze": maze, "nodes": list(own.free.shape), "backend": jax.default_backend(),
               "device": str(jax.devices()[0].device_kind)}
        before, now = jax.jit(old_transform), jax.jit(g.distance_transform)
        row["transform_before_ms"] = median_ms(before, mask)
        row["transform_ms"] = median_ms(now, mask)
        row["same_transform"] = bool(np.array_equal(np.asarray(before(mask)),
                                                    np.asarray(now(mask))))
        route = jax.jit(lambda f, goal=goal: g.geodesic_values(f, goal))
        sweeps = jax.jit(lambda f, goal=goal: g.geodesic_values(f, goal, scans=False))
        row["route_ms"] = median_ms(route, route_free)
        row["route_sweeps_ms"] = median_ms(sweeps, route_free)
        row["same_route"] = bool(np.array_equal(np.asarray(sweeps(route_free)[0]),
                                                np.asarray(route(route_free)[0])))
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
