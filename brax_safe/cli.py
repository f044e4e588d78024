"""The command line behind ``python train.py``: parse, build, call, report."""

from __future__ import annotations

import argparse
import sys
import time

import brax_safe  # noqa: F401  (jax compatibility patch first)


class UsageError(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train.py",
        description="APPO (Augmented PPO with a VAE safety shield) on a point robot in a maze with holes.",
    )
    p.add_argument("--stage", choices=["rollout"], default="rollout",
                   help="rollout: random actions in parallel envs, printing the env's metrics")
    p.add_argument("--maze", default="default",
                   help="a built-in layout (tiny, default, large) or the path of a map file")
    p.add_argument("--num_envs", type=int, default=None,
                   help="parallel envs (default: 2048 on a GPU, 16 on CPU)")
    p.add_argument("--num_steps", type=int, default=200, help="steps per env for --stage rollout")
    p.add_argument("--seed", type=int, default=0)
    return p


def _rollout(args) -> None:
    """Random actions in parallel envs; prints throughput and the env's metrics."""
    import jax

    import envs

    env = envs.PointMazeHoles(args.maze)
    names = ("cost", "hole_entries", "success")

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, args.num_envs))

        def body(state, k):
            a = jax.random.uniform(k, (args.num_envs, env.action_size), minval=-1, maxval=1)
            state = jax.vmap(env.step)(state, a)
            return state, (state.reward.sum(), *(state.metrics[n].sum() for n in names))

        _, sums = jax.lax.scan(body, state, jax.random.split(key, args.num_steps))
        return [s.sum() for s in sums]

    key = jax.random.PRNGKey(args.seed)
    t0 = time.time()
    compiled = run.lower(key).compile()
    compile_s = time.time() - t0
    jax.block_until_ready(compiled(key))  # warm-up
    t0 = time.time()
    totals = [float(x) for x in jax.block_until_ready(compiled(key))]
    run_s = time.time() - t0
    n = args.num_envs * args.num_steps
    reward, cost, holes, goals = totals
    print(f"point_maze_holes, maze={env.maze.source}: {args.num_envs} envs x {args.num_steps} "
          f"random steps on {jax.devices()[0].device_kind}")
    print(f"  compile {compile_s:.1f} s, then {n / run_s:,.0f} env steps/s")
    print(f"  per env step: reward {reward / n:+.5f}, cost {cost / n:.5f}; "
          f"hole entries {holes:.0f}, goals reached {goals:.0f}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        import jax

        on_gpu = jax.default_backend() == "gpu"
        if args.num_envs is None:
            args.num_envs = 2048 if on_gpu else 16
        if args.num_envs < 1:
            raise UsageError(f"--num_envs must be >= 1, got {args.num_envs}")
        if args.num_steps < 1:
            raise UsageError(f"--num_steps must be >= 1, got {args.num_steps}")
        from envs.maze import MazeError

        try:
            _rollout(args)
        except MazeError as e:
            raise UsageError(str(e)) from None
    except UsageError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("train.py: interrupted", file=sys.stderr)
        return 130
    return 0
