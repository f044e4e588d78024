"""Throughput benchmarks that print tables: ``python -m brax_safe.benchmark --help``.

Three things at each num_envs, so that the APPO / plain-PPO ratio is read
side by side:

- ``env``: the env alone, a jitted ``lax.scan`` of random-action steps;
- ``env_vae``: the same steps through the shaping wrapper with the VAE hook,
  so its gap to ``env`` is the hook's own cost;
- ``ppo``: Brax's PPO training on the env with no shaping (plain PPO);
- ``appo``: the same training with the VAE hook (Eq. 13) in the rollout.

Env timings are taken after compilation, with ``block_until_ready`` around
the timed region. Training throughput is Brax's own ``training/sps`` of the
epochs after the first (it times the training epoch and leaves the evals
out); compile time is the first epoch's time minus a steady epoch's. Each
training measurement runs in its own process, so its peak GPU memory is its
own. Nothing here is a test: speed targets are reported, not asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import brax_safe  # noqa: F401
from brax_safe import config as C


def _peak_memory_bytes() -> int | None:
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:
        return None
    return stats.get("peak_bytes_in_use")


def bench_env(num_envs: int, steps: int = 1000, maze: str = "default", timestep: float = 0.004,
              repeats: int = 3, hook: bool = False) -> dict:
    """Env alone: jitted lax.scan of random-action steps in ``num_envs`` envs.

    ``hook``: the steps go through the shaping wrapper with the VAE hook
    (``env_vae`` rows), so the difference to the ``env`` row is the VAE's cost
    per step, batched once over all envs.
    """
    import jax
    from brax.envs.wrappers import training as brax_training

    import envs
    from brax_safe import shaping

    env = envs.PointMazeHoles(maze, timestep=timestep, reward=C.DEFAULTS.env.reward)
    if hook:
        batched = shaping.ShapingWrapper(brax_training.VmapWrapper(env), _bench_hook(env.maze),
                                         _BENCH_ALPHA)
        step, reset = batched.step, batched.reset
    else:
        step, reset = jax.vmap(env.step), jax.vmap(env.reset)

    def run(state, key):
        def body(state, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            state = step(state, a)
            return state, state.reward.sum()

        state, total = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, total.sum()

    key = jax.random.PRNGKey(0)
    state = jax.jit(reset)(jax.random.split(key, num_envs))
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
    return {"what": "env_vae" if hook else "env", "num_envs": num_envs, "timestep": timestep,
            "n_frames": int(round(0.02 / timestep)), "compile_s": round(compile_s, 2),
            "steps_per_s": num_envs * steps / times[len(times) // 2],
            "peak_memory_bytes": _peak_memory_bytes()}


_BENCH_ALPHA = C.DEFAULTS.shaping.alpha


def _bench_hook(maze):
    """The VAE hook at train.py's default cost form and clip, on a VAE of the
    shield's shape briefly fitted: the same compute per step as a trained one
    (every cost form is the same MLP call plus an elementwise map)."""
    import numpy as np

    from brax_safe import shaping
    from brax_safe import shield as sh

    rng = np.random.default_rng(0)
    xmin, xmax, ymin, ymax = maze.extents
    xy = rng.uniform([xmin, ymin], [xmax, ymax], size=(4096, 2)).astype(np.float32)
    unsafe = np.asarray(maze.in_hole(xy), np.float32)
    shield = sh.train_shield(xy, unsafe, maze, sh.VAEConfig(steps=20, batch_size=1024))
    return shaping.vae_hook(shield)


def bench_train(what: str, num_envs: int, maze: str = "default", epochs: int = 3,
                iterations_per_epoch: int = 4, num_minibatches: int = 32) -> dict:
    """Brax PPO training steps/s after compilation, compile time and peak memory.

    ``what``: ``ppo`` (plain PPO) or ``appo`` (the VAE hook at train.py's
    default cost). The PPO settings are train.py's GPU defaults
    (``brax_safe.config``); batch_size grows with num_envs where needed so
    that num_envs divides the batch.
    """
    import dataclasses

    from brax.training.agents.ppo import train as ppo_train

    from brax_safe import episode_sums, pipeline, shaping, wrappers

    base = C.resolve(C.DEFAULTS.replace(maze=maze), "gpu")
    env = pipeline.build_env(base)
    hook = _bench_hook(env.maze) if what == "appo" else shaping.no_hook()
    batch = max(base.ppo.batch_size, num_envs // num_minibatches)
    steps = epochs * iterations_per_epoch * batch * num_minibatches * base.ppo.unroll_length
    cfg = dataclasses.replace(base.ppo, num_envs=num_envs, batch_size=batch,
                              num_minibatches=num_minibatches, num_evals=epochs + 1,
                              num_timesteps=steps, episode_length=env.episode_length)
    cfg.validate()
    stamps = []

    def progress(step, metrics):
        stamps.append((time.time(), int(step), float(metrics.get("training/sps", 0.0))))

    t0 = time.time()
    with episode_sums.summing_training_episodes():
        ppo_train.train(environment=env, wrap_env_fn=wrappers.make_wrap_env_fn(hook, _BENCH_ALPHA),
                        progress_fn=progress, **cfg.ppo_kwargs(seed=0))
    total = time.time() - t0
    steps_per_epoch = stamps[1][1] - stamps[0][1]
    steady = [s for _, _, s in stamps[2:]]
    sps = sorted(steady)[len(steady) // 2]
    first_epoch = steps_per_epoch / stamps[1][2]
    return {"what": what, "num_envs": num_envs, "batch_size": batch,
            "steps_per_s": sps, "compile_s": round(first_epoch - steps_per_epoch / sps, 2),
            "time_to_first_epoch_s": round(stamps[1][0] - t0, 2), "total_s": round(total, 2),
            "peak_memory_bytes": _peak_memory_bytes()}


def _in_subprocess(what: str, num_envs: int, args) -> dict:
    cmd = [sys.executable, "-m", "brax_safe.benchmark", "--one", what, "--num_envs",
           str(num_envs), "--maze", args.maze, "--timestep", str(args.timestep), "--steps",
           str(args.steps), "--iterations", str(args.iterations), "--num_minibatches",
           str(args.num_minibatches)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ))
    for line in out.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            return json.loads(line)
    tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
    return {"what": what, "num_envs": num_envs, "error": tail[:200]}


def _fmt_row(r: dict) -> str:
    if "error" in r:
        return f"{r['what']:7} {r['num_envs']:>8}  failed: {r['error']}"
    mem = r.get("peak_memory_bytes")
    mem = f"{mem / 2**30:.2f}" if mem else "-"
    return (f"{r['what']:7} {r['num_envs']:>8} {r['compile_s']:>9.1f} "
            f"{r['steps_per_s']:>14,.0f} {mem:>9}")


WHAT = ["env", "env_vae", "ppo", "appo"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m brax_safe.benchmark")
    p.add_argument("--what", nargs="+", choices=WHAT, default=["env", "env_vae", "ppo", "appo"])
    p.add_argument("--one", choices=WHAT, default=None,
                   help=argparse.SUPPRESS)  # one measurement, as JSON (the subprocess)
    p.add_argument("--num_envs", type=int, nargs="+", default=[512, 2048, 8192, 16384])
    p.add_argument("--timestep", type=float, default=0.004, help="the env's MJX substep, s")
    p.add_argument("--iterations", type=int, default=4,
                   help="PPO iterations per timed training epoch (3 epochs are run)")
    p.add_argument("--num_minibatches", type=int, default=32)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--maze", default="default")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.one:
        n = args.num_envs[0]
        if args.one.startswith("env"):
            r = bench_env(n, args.steps, args.maze, args.timestep, hook=args.one == "env_vae")
        else:
            r = bench_train(args.one, n, args.maze, iterations_per_epoch=args.iterations,
                            num_minibatches=args.num_minibatches)
        print(json.dumps(r))
        return 0
    import jax

    from brax_safe import runs

    rows = []
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}")
    print(f"{'what':7} {'num_envs':>8} {'compile s':>9} {'env steps/s':>14} {'peak GiB':>9}")
    for n in args.num_envs:
        for what in args.what:
            r = _in_subprocess(what, n, args)
            rows.append(r)
            print(_fmt_row(r), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "versions": runs.versions(),
                       "command": "python -m brax_safe.benchmark " + " ".join(argv),
                       "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
