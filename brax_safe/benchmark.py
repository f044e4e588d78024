"""Throughput benchmarks that print tables: ``python -m brax_safe.benchmark --help``.

Timings are taken after compilation, with ``block_until_ready`` around the
timed region; compile time is measured separately. Nothing here is a test:
speed targets are reported, not asserted.
"""

from __future__ import annotations

import argparse
import json
import time

import brax_safe  # noqa: F401


def _peak_memory_bytes() -> int | None:
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:
        return None
    return stats.get("peak_bytes_in_use")


def bench_env(num_envs: int, steps: int = 1000, maze: str = "default", timestep: float = 0.004,
              repeats: int = 3) -> dict:
    """Env alone: jitted lax.scan of random-action steps in ``num_envs`` envs."""
    import jax

    import envs

    env = envs.PointMazeHoles(maze, timestep=timestep)
    step = jax.vmap(env.step)

    def run(state, key):
        def body(state, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            state = step(state, a)
            return state, state.metrics["cost"].sum()

        state, cost = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, cost.sum()

    key = jax.random.PRNGKey(0)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, num_envs))
    t0 = time.time()
    compiled = jax.jit(run).lower(state, key).compile()
    compile_s = time.time() - t0
    state, _ = jax.block_until_ready(compiled(state, key))  # warm-up
    times = []
    for i in range(repeats):
        t0 = time.time()
        state, _ = jax.block_until_ready(compiled(state, jax.random.fold_in(key, i)))
        times.append(time.time() - t0)
    times.sort()
    return {"what": "env", "num_envs": num_envs, "timestep": timestep,
            "n_frames": int(round(0.02 / timestep)), "compile_s": round(compile_s, 2),
            "steps_per_s": num_envs * steps / times[len(times) // 2],
            "peak_memory_bytes": _peak_memory_bytes()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m brax_safe.benchmark")
    p.add_argument("--what", choices=["env"], default="env")
    p.add_argument("--num_envs", type=int, nargs="+", default=[512, 2048, 8192, 16384])
    p.add_argument("--timesteps", type=float, nargs="+", default=[0.004])
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--maze", default="default")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    import jax

    rows = []
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}")
    print(f"{'what':6} {'num_envs':>8} {'substep':>8} {'compile s':>9} {'env steps/s':>14}")
    for ts in args.timesteps:
        for n in args.num_envs:
            r = bench_env(n, args.steps, args.maze, ts)
            rows.append(r)
            print(f"{r['what']:6} {n:>8} {ts * 1000:>6.0f}ms {r['compile_s']:>9.1f} "
                  f"{r['steps_per_s']:>14,.0f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
