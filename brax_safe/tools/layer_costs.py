"""What each safety layer adds to a training env step: ``python -m brax_safe.tools.layer_costs``.

The training wrapper stack's step alone (no policy, no learner), in Brax's pmap axis on one
device as ``ppo.train`` runs it, with actions of at most 5% of their range so that no robot
falls (a fall remakes the online shield's field, which a trained run does a few dozen times
and a random policy at most steps). Rows: ``ppo`` (plain PPO's stack), ``frozen`` (the hook
and the filter reading the online shield's state, which does not learn), ``online``
(train.py's default: it learns, records and refits) and ``online_norefit`` (the same with
its refits taken out). ``--refit_batch N ...`` adds one row per N: a refit alone (its
Adam steps and the field after them) with N records a step. Printed as a table, and with
``--json`` written to a file.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # a run's entry point: jax's switches before jax (brax_safe.runtime)
    from brax_safe import runtime as _runtime

    _runtime.before_jax(sys.argv[1:])

import json
import time

from brax_safe import tools

ROWS = ("ppo", "frozen", "online", "online_norefit")


def _stack(what: str, num_envs: int, maze: str):
    """``(the wrapped training env, its unwrapped env)`` of a row, CPU mode's settings."""
    from brax_safe import config as C
    from brax_safe import layers, online_shield
    from brax_safe.pipeline import prepare

    base = C.DEFAULTS.replace(num_envs=num_envs, maze=maze)
    cfg, env = prepare(base.replace(shaping="none") if what == "ppo" else base, "cpu")
    if what == "ppo":
        lay = layers.build(cfg, env)
    else:
        prior, online = _online(cfg, env)
        if what == "online_norefit":
            online = _without_refits(online)
        lay = layers.build(cfg, env, prior, online)
    wrapped = lay.wrap_env_fn()(env, episode_length=env.episode_length)
    if what == "frozen":
        inner = wrapped
        while not isinstance(inner, online_shield.OnlineShieldWrapper):
            inner = inner.env
        inner.training = False
    return wrapped, env


def _online(cfg, env):
    """``(the prior shield, CPU mode's OnlineShield over it)`` of ``cfg``'s maze."""
    from brax_safe import layers
    from brax_safe import shield as sh

    prior = sh.prior_shield(env.maze, sh.VAEConfig.from_config(cfg.shield, 0))
    return prior, layers.build_online(env, cfg, prior)


def _without_refits(online):
    """``online`` whose refits leave the state as it is (records and fields as ever)."""
    from brax_safe import online_shield

    class NoRefit(online_shield.OnlineShield):
        def refit(self, s):
            return s

    import dataclasses

    fields = {f.name: getattr(online, f.name) for f in dataclasses.fields(online)}
    return NoRefit(**fields)


def measure(what: str, num_envs: int, steps: int, maze: str = "default") -> dict:
    """``{what, num_envs, compile_s, us_per_env_step}`` of one row (median of 3 runs)."""
    import jax

    from brax_safe import brax_adapter

    wrapped, env = _stack(what, num_envs, maze)

    def run(state, key):
        def body(state, k):
            a = 0.05 * jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            state = wrapped.step(state, a)
            return state, state.reward.sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    mapped = jax.pmap(run, axis_name=brax_adapter.PMAP_AXIS)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), num_envs))
    state = jax.tree_util.tree_map(lambda x: x[None], state)
    t0 = time.time()
    state, _ = jax.block_until_ready(mapped(state, jax.random.PRNGKey(1)[None]))
    compile_s = time.time() - t0
    times = []
    for i in range(3):
        t0 = time.time()
        state, _ = jax.block_until_ready(mapped(state, jax.random.PRNGKey(2 + i)[None]))
        times.append(time.time() - t0)
    t = sorted(times)[1]
    return {"what": what, "num_envs": num_envs, "compile_s": round(compile_s, 1),
            "us_per_env_step": round(1e6 * t / (num_envs * steps), 2)}


def measure_refit(batch: int, maze: str = "default", records: int = 5000) -> dict:
    """``{what: refit, batch, compile_s, ms_per_refit}``: one refit of CPU mode's online
    shield (``--shield_refit_steps`` Adam steps of ``batch`` records, then the field) on a D
    of ``records`` random records (its cost does not depend on what they say), the median
    of 7 after the first."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from brax_safe import config as C
    from brax_safe.pipeline import prepare

    cfg, env = prepare(C.DEFAULTS.replace(maze=maze), "cpu")
    online = dataclasses.replace(_online(cfg, env)[1], batch_size=batch)
    rng = np.random.default_rng(0)
    xmin, xmax, ymin, ymax = env.maze.extents
    xy = rng.uniform([xmin, ymin], [xmax, ymax], (records, 2)).astype(np.float32)
    state = jax.tree_util.tree_map(jnp.asarray, online.initial_state(
        xy, rng.random(records) < 0.05, fitted=True))
    refit = jax.jit(online.refit)
    t0 = time.time()
    state = jax.block_until_ready(refit(state))
    compile_s = time.time() - t0
    times = []
    for _ in range(7):
        t0 = time.time()
        state = jax.block_until_ready(refit(state))
        times.append(time.time() - t0)
    return {"what": "refit", "batch": batch, "refit_steps": online.refit_steps,
            "compile_s": round(compile_s, 1), "ms_per_refit": round(1e3 * sorted(times)[3], 1)}


def main(argv: list[str] | None = None) -> int:
    from brax_safe import runtime

    runtime.setup()
    p = tools.Parser("layer_costs", description=__doc__.splitlines()[0])
    p.add_argument("--what", nargs="*", choices=ROWS, default=list(ROWS))
    p.add_argument("--num_envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=320, help="env steps per timed run")
    p.add_argument("--maze", default="default")
    p.add_argument("--refit_batch", type=int, nargs="*", default=[],
                   help="also time a refit alone with each of these records per Adam step")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    import jax

    from brax_safe import runs

    rows = []
    print(f"{'row':15} {'num_envs':>8} {'compile s':>9} {'us / env step':>14}")
    for what in args.what:
        r = measure(what, args.num_envs, args.steps, args.maze)
        rows.append(r)
        print(f"{what:15} {r['num_envs']:>8} {r['compile_s']:>9.1f} {r['us_per_env_step']:>14.2f}",
              flush=True)
    if args.refit_batch:
        print(f"{'refit, records a step':22} {'compile s':>9} {'ms a refit':>11}")
    for batch in args.refit_batch:
        r = measure_refit(batch, args.maze)
        rows.append(r)
        print(f"{batch:>22} {r['compile_s']:>9.1f} {r['ms_per_refit']:>11.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "versions": runs.versions(),
                       "command": "python -m brax_safe.tools.layer_costs "
                                  + " ".join(sys.argv[1:] if argv is None else argv),
                       "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
