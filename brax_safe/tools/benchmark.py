"""Throughput benchmarks that print tables: ``python -m brax_safe.tools.benchmark --help``.

The rows at each num_envs, so that each layer's cost is read off its
neighbour:

- ``env``: the env alone, a jitted ``lax.scan`` of random-action steps;
- ``env_hook``: through the shaping wrapper with the VAE hook (Eq. 13);
- ``env_hook_filter``: and the VAE safety filter before it;
- ``rollout``: PPO's rollout, the whole training wrapper stack with the
  policy network's inference and sampling;
- ``rollout_online``: the same with train.py's default layers, the online shield
  learning (its records and refits) behind its filter;
- ``ppo``, ``appo``, ``appo_filter``: Brax's PPO training with no shaping,
  with the VAE hook, and with the hook and the filter;
- ``eval``: one periodic eval of train.py's default (its 256 episodes at the
  GPU's settings), untrained, so that every episode runs to its time limit;
- ``anchor``: stock Brax PPO on a minimal MJX point mass (``--anchor DIR``
  holding ``stock_point.py``), the ceiling of Brax + MJX on this kind of
  robot.

Env timings are taken after compilation, with ``block_until_ready`` around
the timed region. Training throughput is Brax's own ``training/sps`` of the
epochs after the first (it times the training epoch and leaves the evals
out); compile time is the first epoch's time minus a steady epoch's. Each
row runs in its own process, so its peak GPU memory is its own. With
``--jobs N`` every row is first run N at a time into a temporary
compilation cache (compiling is CPU work), then each is timed alone from
that cache. :func:`breakdown` splits a training step's time into physics,
hook, filter, policy and wrappers, and the learner. Nothing here is a test:
speed targets are reported, not asserted.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":  # a run's entry point: jax's switches before jax (brax_safe.runtime)
    from brax_safe import runtime as _runtime

    _runtime.before_jax(sys.argv[1:])

import argparse
import json
import os
import re
import subprocess
import time

from brax_safe import config as C
from brax_safe import runtime, tools


def _peak_memory_bytes() -> int | None:
    import jax

    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:
        return None
    return stats.get("peak_bytes_in_use")


def _setup(maze: str, overrides: dict | None, num_envs: int):
    """(cfg, env) at train.py's GPU defaults with ``overrides`` (train.py's flags), resolved
    as train.py resolves them (``config.resolve``: the batch grows with num_envs where it is
    not given, so that each env fills one unroll)."""
    from brax_safe import layers

    cfg = C.resolve(C.DEFAULTS.replace(maze=maze, **(overrides or {}))
                    .replace(num_envs=num_envs), "gpu")
    return cfg, layers.build_env(cfg)


def _bench_shield(maze):
    """A VAE of the shield's shape at its initial weights: the same compute
    per step as a trained one (every cost form is the same MLP call plus an
    elementwise map; the filter reads a belief map of the same size). No
    training step, so its weights, and with them the compiled programs, are
    the same in every process: the warm-up pass's compilation cache serves
    the timed pass."""
    import numpy as np

    from brax_safe import shield as sh

    rng = np.random.default_rng(0)
    xmin, xmax, ymin, ymax = maze.extents
    xy = rng.uniform([xmin, ymin], [xmax, ymax], size=(4096, 2)).astype(np.float32)
    unsafe = np.asarray(maze.in_hole(xy), np.float32)
    return sh.train_shield(xy, unsafe, maze, sh.VAEConfig(steps=0, batch_size=1024))


def _layers(what: str, cfg, env):
    """The row's ``layers.Layers``: the VAE hook for *hook*/appo rows, the VAE safety
    filter for *filter rows, else the no-op hook and no filter; ``appo_online`` is
    train.py's default, the online shield from its prior behind its filter."""
    from brax_safe import layers

    if what == "appo_online":
        from brax_safe import shield as sh

        cfg = cfg.replace(shaping="vae", safety_filter="vae", shield="online")
        prior = sh.prior_shield(env.maze, sh.VAEConfig.from_config(cfg.shield, cfg.run.seed))
        online = layers.build_online(env, cfg, prior)
        return layers.build(cfg, env, prior, online)
    use_hook = what in ("env_hook", "env_hook_filter", "rollout", "appo", "appo_filter")
    use_filter = what in ("env_hook_filter", "rollout", "appo_filter")
    shield = _bench_shield(env.maze) if (use_hook or use_filter) else None
    cfg = cfg.replace(shaping="vae" if use_hook else "none",
                      safety_filter="vae" if use_filter else "none")
    return layers.build(cfg, env, shield)


def _untrained_policy(cfg, env, key):
    """``(PPO's networks, (normalizer, policy parameters))`` of ``cfg`` at their freshly
    initialised values: the parameters an inference function or an evaluator takes."""
    import jax
    from brax.training.acme import running_statistics

    nets = cfg.ppo.network_factory()(env.observation_size, env.action_size,
                                     preprocess_observations_fn=running_statistics.normalize)
    normalizer = running_statistics.init_state(
        jax.ShapeDtypeStruct((env.observation_size,), jax.numpy.float32))
    return nets, (normalizer, nets.policy_network.init(key))


def _timed(fn, state, key, repeats: int):
    """(compile_s, median run s) of the jitted ``fn(state, key)``, after a warm-up."""
    import jax

    t0 = time.time()
    compiled = jax.jit(fn).lower(state, key).compile()
    compile_s = time.time() - t0
    state, _ = jax.block_until_ready(compiled(state, key))  # warm-up
    times = []
    for i in range(repeats):
        t0 = time.time()
        state, _ = jax.block_until_ready(compiled(state, jax.random.fold_in(key, i)))
        times.append(time.time() - t0)
    return compile_s, sorted(times)[len(times) // 2]


def bench_env(what: str, num_envs: int, steps: int = 1000, maze: str = "default",
              overrides: dict | None = None, repeats: int = 3) -> dict:
    """The env's step without the learner: a jitted ``lax.scan`` of ``steps`` steps.

    - ``env``: the env alone (``jax.vmap(env.step)``), random actions;
    - ``env_hook``: through the shaping wrapper with the VAE hook (Eq. 13);
    - ``env_hook_filter``: and the VAE safety filter before it;
    - ``rollout``: what PPO's rollout runs, the whole training wrapper stack
      (filter, hook, episode, fresh-start auto-reset) with the policy
      network's inference and sampling (``brax.training.acting.actor_step``),
      at freshly initialised parameters;
    - ``rollout_online``: the same through train.py's default layers (``appo_online``'s:
      the online shield recording every step and refitting at its checks).
    """
    import jax
    from brax.envs.wrappers import training as brax_training
    from brax.training import acting
    from brax.training.agents.ppo import networks as ppo_networks

    from brax_safe import shaping

    cfg, env = _setup(maze, overrides, num_envs)
    lay = _layers("appo_online" if what == "rollout_online" else what, cfg, env)
    key = jax.random.PRNGKey(0)
    if what in ROLLOUT_ROWS:
        stagger = what == "rollout_online" and bool(cfg.env.stagger_episodes)
        wrapped = lay.wrap_env_fn(stagger=stagger)(env, episode_length=env.episode_length)
        k_pol, k_val = jax.random.split(key)
        nets, params = _untrained_policy(cfg, env, k_pol)
        policy = ppo_networks.make_inference_fn(nets)(params, deterministic=False)

        def one(state, k):
            state, _ = acting.actor_step(wrapped, state, policy, k,
                                         extra_fields=("truncation", "episode_metrics",
                                                       "episode_done"))
            return state
    else:
        if what == "env":
            wrapped = brax_training.VmapWrapper(env)
        else:
            inner = brax_training.VmapWrapper(env)
            wrapped = shaping.ShapingWrapper(lay.filter.wrap(inner) if lay.filter else inner,
                                             lay.hook, lay.alpha)

        def one(state, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            return wrapped.step(state, a)

    def run(state, key):
        def body(state, k):
            state = one(state, k)
            return state, state.reward.sum()

        state, total = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, total.sum()

    if what in ROLLOUT_ROWS:
        # In Brax's pmap axis on one device, as PPO's pmapped epoch runs it (the curriculum
        # sums over the axis). Not a vmap of one: under a vmap the online shield's
        # lax.conds (its refit, its field after a fall) become selects that run every step.
        import numpy as np
        from jax.sharding import Mesh, PartitionSpec

        from brax_safe import brax_adapter

        mesh = Mesh(np.array(jax.devices()[:1]), (brax_adapter.PMAP_AXIS,))
        run = jax.shard_map(run, mesh=mesh, in_specs=PartitionSpec(),
                            out_specs=PartitionSpec(), check_vma=False)

    state = jax.jit(wrapped.reset)(jax.random.split(key, num_envs))
    compile_s, run_s = _timed(run, state, key, repeats)
    return {"what": what, "num_envs": num_envs, "timestep": cfg.env.timestep,
            "n_frames": int(round(0.02 / cfg.env.timestep)), "compile_s": round(compile_s, 2),
            "steps_per_s": num_envs * steps / run_s, "peak_memory_bytes": _peak_memory_bytes()}


def bench_train(what: str, num_envs: int, maze: str = "default", epochs: int = 3,
                iterations_per_epoch: int = 4, overrides: dict | None = None) -> dict:
    """Brax PPO training steps/s after compilation, compile time and peak memory.

    ``what``: ``ppo`` (plain PPO), ``appo`` (the VAE hook at train.py's
    default cost), ``appo_filter`` (and the VAE safety filter) or ``appo_online``
    (train.py's default: the online shield learning behind its filter). The PPO
    settings are train.py's GPU defaults (``brax_safe.config``) with
    ``overrides``; batch_size grows with num_envs where needed so that
    num_envs divides the batch.
    """
    import dataclasses

    from brax_safe import appo
    from brax_safe import tensorboard as tb

    base, env = _setup(maze, overrides, num_envs)
    lay = _layers(what, base, env)
    p = base.ppo
    batch = p.batch_size
    steps = epochs * iterations_per_epoch * batch * p.num_minibatches * p.unroll_length
    cfg = dataclasses.replace(p, num_evals=epochs + 1,
                              num_timesteps=steps, episode_length=env.episode_length)
    cfg.validate()
    stamps = []

    def on_eval(step, row, totals, carried):
        stamps.append((time.time(), int(step), float(row[tb.SPS] or 0.0)))

    t0 = time.time()
    evaluator = lay.evaluator(appo.make_inference(cfg, env.observation_size, env.action_size),
                              cfg.num_eval_envs, cfg.deterministic_eval)
    appo.train(env, lay.wrap_env_fn(stagger=base.env.stagger_episodes), evaluator, cfg,
               alpha=lay.alpha, on_eval=on_eval, carried=lay.carried())
    total = time.time() - t0
    steps_per_epoch = stamps[1][1] - stamps[0][1]
    steady = [s for _, _, s in stamps[2:]]
    sps = sorted(steady)[len(steady) // 2]
    first_epoch = steps_per_epoch / stamps[1][2]
    return {"what": what, "num_envs": num_envs, "batch_size": batch,
            "num_minibatches": p.num_minibatches, "unroll_length": p.unroll_length,
            "timestep": base.env.timestep,
            "steps_per_s": sps, "compile_s": round(first_epoch - steps_per_epoch / sps, 2),
            "time_to_first_epoch_s": round(stamps[1][0] - t0, 2), "total_s": round(total, 2),
            "peak_memory_bytes": _peak_memory_bytes()}


def bench_eval(num_envs: int, maze: str = "default", overrides: dict | None = None,
               repeats: int = 3, steps_per_loop: int = 1) -> dict:
    """One periodic eval of train.py's default (the online shield behind its filter): its
    ``num_eval_envs`` episodes from freshly initialised parameters, which reach no goal and
    so run the whole episode: what each eval costs before the policy solves the maze.
    ``num_envs`` is the training fleet's (its settings); ``steps_per_s`` counts eval steps;
    ``steps_per_loop``: the eval loop's steps a pass (``evaluate.Evaluator``)."""
    import jax

    from brax_safe import appo

    cfg, env = _setup(maze, overrides, num_envs)
    lay = _layers("appo_online", cfg, env)
    evaluator = lay.evaluator(appo.make_inference(cfg.ppo, env.observation_size,
                                                  env.action_size),
                              cfg.ppo.num_eval_envs, cfg.ppo.deterministic_eval,
                              steps_per_loop=steps_per_loop)
    _, params = _untrained_policy(cfg, env, jax.random.PRNGKey(0))
    state = lay.carried().online
    t0 = time.time()
    res = evaluator(params, 0, state)  # compiles
    compile_s = time.time() - t0
    times = []
    for i in range(repeats):
        t0 = time.time()
        res = evaluator(params, i + 1, state)
        times.append(time.time() - t0)
    sec = sorted(times)[len(times) // 2]
    episodes, steps = res["num_episodes"], res["steps_run"]
    return {"what": "eval", "num_envs": num_envs, "episodes": episodes, "steps_run": steps,
            "steps_per_loop": steps_per_loop,
            "seconds_per_eval": round(sec, 4), "compile_s": round(compile_s - sec, 2),
            "steps_per_s": episodes * steps / sec, "peak_memory_bytes": _peak_memory_bytes()}


#: The row's process asks the kernel to kill it when the benchmark dies (Linux's
#: PR_SET_PDEATHSIG, which lasts through the exec), so that a ``timeout`` on the benchmark
#: leaves no row running and holding the GPU's memory (call 24: one such row kept 129 GiB
#: of an H200 and the next rows ran out of memory).
_DIE_WITH_PARENT = ("import ctypes, os, sys; ctypes.CDLL(None).prctl(1, 9); "
                    "os.execvp(sys.argv[1], sys.argv[1:])")


def dying_with_parent(cmd: list[str]) -> list[str]:
    """``cmd`` run so that it dies with this process (on Linux; elsewhere ``cmd``)."""
    if not sys.platform.startswith("linux"):
        return cmd
    return [sys.executable, "-c", _DIE_WITH_PARENT, *cmd]


def bench_anchor(num_envs: int, anchor: str, steps: int, environ: dict | None = None) -> dict:
    """The stock Brax PPO anchor (``stock_point.py``), in its own process."""
    cmd = [sys.executable, os.path.join(anchor, "stock_point.py"), "--num_envs", str(num_envs),
           "--steps", str(steps), "--batch_size", "2048", "--minibatches", "8", "--evals", "6"]
    out = subprocess.run(dying_with_parent(cmd), capture_output=True, text=True, cwd=anchor,
                         env=environ)
    for line in out.stdout.splitlines():
        if line.startswith("env_steps_per_s"):
            return {"what": "anchor", "num_envs": num_envs, "steps_per_s": float(line.split()[1]),
                    "compile_s": None, "peak_memory_bytes": None,
                    "command": " ".join(["python stock_point.py"] + cmd[2:])}
    return {"what": "anchor", "num_envs": num_envs, "error": error_line(out.stderr)}


_EXCEPTION = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit)\b.*")


def error_line(stderr: str) -> str:
    """What a row's process died of: its traceback's last exception line (jax's note on
    the frames it hid comes after it, and says nothing), else its last line."""
    lines = [line.strip() for line in stderr.strip().splitlines() if line.strip()]
    found = [line for line in lines if _EXCEPTION.match(line)]
    return (found or lines or ["no output"])[-1][:300]


def _in_subprocess(what: str, num_envs: int, args, train_flags: list[str],
                   env: dict | None = None) -> dict:
    """One row in its own process (its own peak GPU memory); ``env``: extra variables."""
    environ = dict(os.environ, **(env or {}))
    if what == "anchor":
        return bench_anchor(num_envs, args.anchor, args.anchor_steps, environ)
    cmd = [sys.executable, "-m", "brax_safe.tools.benchmark", "--one", what, "--num_envs",
           str(num_envs), "--maze", args.maze, "--steps", str(args.steps), "--iterations",
           str(args.iterations), "--eval_steps_per_loop", str(args.eval_steps_per_loop),
           *train_flags]
    t0 = time.time()
    out = subprocess.run(dying_with_parent(cmd), capture_output=True, text=True, env=environ)
    for line in out.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            row = json.loads(line)
            row["process_s"] = round(time.time() - t0, 1)
            return row
    return {"what": what, "num_envs": num_envs, "error": error_line(out.stderr)}


def _warm_up(todo: list[tuple[str, int]], args, train_flags: list[str], cache: str) -> dict:
    """Every row at once, ``args.jobs`` at a time, to fill the compilation cache.

    Compiling is CPU work and the rows' programs are independent, so they
    compile side by side; their timings are thrown away (the rows share the
    GPU here). Returns each row's compile seconds, as measured cold with
    the others compiling beside it.
    """
    from concurrent.futures import ThreadPoolExecutor

    env = {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
           "XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 / args.jobs:.3f}"}
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(lambda t: _in_subprocess(t[0], t[1], args, train_flags, env), todo))
    return {(r["what"], r["num_envs"]): r for r in rows}


def _fmt_row(r: dict) -> str:
    if "error" in r:
        return f"{r['what']:15} {r['num_envs']:>8}  failed: {r['error']}"
    mem = r.get("peak_memory_bytes")
    mem = f"{mem / 2**30:.2f}" if mem else "-"
    comp = "-" if r.get("compile_s") is None else f"{r['compile_s']:.1f}"
    return f"{r['what']:15} {r['num_envs']:>8} {comp:>9} {r['steps_per_s']:>14,.0f} {mem:>9}"


ROLLOUT_ROWS = ("rollout", "rollout_online")
ENV_ROWS = ["env", "env_hook", "env_hook_filter", *ROLLOUT_ROWS]
TRAIN_ROWS = ["ppo", "appo", "appo_filter", "appo_online"]
WHAT = ENV_ROWS + TRAIN_ROWS + ["eval", "anchor"]


def breakdown(rows: list[dict]) -> list[dict]:
    """Where a training step's time goes, per env step (us), at each num_envs.

    From the rows' rates: the physics (1 / env), the VAE hook and the safety
    filter (the differences of their rows), the rest of the rollout (policy
    inference and sampling, the episode and auto-reset wrappers: rollout -
    env_hook_filter), and the learner (everything in a training step that is
    not the rollout: appo_filter - rollout, which holds the SGD passes, the
    shuffles and GAE; without an appo_filter row, plain PPO's step less its
    rollout, ppo - env - the policy and wrappers); with appo_online, the online
    shield (its records and refits: what train.py's default adds beyond the hook
    and the filter) and the safety layers' share of the default's step.
    """
    out = []
    for n in sorted({r["num_envs"] for r in rows}):
        us = {r["what"]: 1e6 / r["steps_per_s"] for r in rows
              if r["num_envs"] == n and "steps_per_s" in r}
        if not all(k in us for k in ["env", "env_hook", "env_hook_filter", "rollout"]):
            continue
        if "appo_filter" not in us and not {"ppo", "appo_online"} <= set(us):
            continue
        parts = {"physics": us["env"], "vae_hook": us["env_hook"] - us["env"],
                 "safety_filter": us["env_hook_filter"] - us["env_hook"],
                 "policy_and_wrappers": us["rollout"] - us["env_hook_filter"]}
        if "appo_filter" in us:
            parts["learner"] = us["appo_filter"] - us["rollout"]
            total = us["appo_filter"]
        else:
            parts["learner"] = us["ppo"] - us["env"] - parts["policy_and_wrappers"]
            total = us["appo_online"]
        row = {"num_envs": n, "total_us": total, **{k: round(v, 4) for k, v in parts.items()}}
        if "appo_online" in us:
            layers = sum(parts.values())
            row["online_shield"] = round(us["appo_online"] - layers, 4)
            if "ppo" in us:
                row["safety_share"] = round(1 - us["ppo"] / us["appo_online"], 3)
        out.append(row)
    return out


def _write(args, argv, device, rows, t_start) -> list[dict]:
    """The JSON so far (after every row, so a stopped benchmark keeps its rows)."""
    from brax_safe import runs

    parts = breakdown(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, "versions": runs.versions(),
                       "whole_table_s": round(time.time() - t_start, 1),
                       "command": "python -m brax_safe.tools.benchmark " + " ".join(argv),
                       "rows": rows, "breakdown": parts}, f, indent=2)
    return parts


def main(argv=None) -> int:
    runtime.setup()
    p = tools.Parser("benchmark",
        description="Throughput rows; any further flags are train.py's (e.g. --timestep 0.01 "
                    "--batch_size 1024) and apply to every row but the anchor.")
    p.add_argument("--what", nargs="+", choices=WHAT, default=WHAT[:-1])
    p.add_argument("--one", choices=WHAT, default=None,
                   help=argparse.SUPPRESS)  # one measurement, as JSON (the subprocess)
    p.add_argument("--num_envs", type=int, nargs="+", default=[512, 2048, 8192, 16384])
    p.add_argument("--iterations", type=int, default=4,
                   help="PPO iterations per timed training epoch (3 epochs are run)")
    p.add_argument("--steps", type=int, default=1000, help="env steps of the env rows")
    p.add_argument("--maze", default="default")
    p.add_argument("--eval_steps_per_loop", type=int, default=1,
                   help="the eval row's env steps in each pass of its loop")
    p.add_argument("--anchor", default=None,
                   help="folder of stock_point.py (the stock Brax anchor; its row needs it)")
    p.add_argument("--anchor_steps", type=int, default=30_000_000)
    p.add_argument("--jobs", type=int, default=1,
                   help="compile the rows this many at a time first (a warm-up pass into a "
                        "temporary compilation cache), then time each alone; compile s is then "
                        "the cold compile beside the others")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    argv = sys.argv[1:] if argv is None else list(argv)
    args, train_flags = p.parse_known_args(argv)
    from brax_safe import cli

    try:
        overrides, _ = cli.parse_flags(train_flags)
        C.DEFAULTS.replace(**overrides).validate()
    except SystemExit:
        return 2
    except C.ConfigError as e:
        print(f"python -m brax_safe.tools.benchmark: error: {e}", file=sys.stderr)
        return 2
    if "anchor" in args.what and not args.anchor:
        p.error("the anchor row needs --anchor DIR (the folder of stock_point.py)")
    if args.one:
        n = args.num_envs[0]
        if args.one in ENV_ROWS:
            r = bench_env(args.one, n, args.steps, args.maze, overrides)
        elif args.one == "eval":
            r = bench_eval(n, args.maze, overrides, steps_per_loop=args.eval_steps_per_loop)
        else:
            r = bench_train(args.one, n, args.maze, iterations_per_epoch=args.iterations,
                            overrides=overrides)
        print(json.dumps(r))
        return 0
    import tempfile

    import jax

    rows = []
    device = jax.devices()[0].device_kind
    print(f"device: {device}, jax {jax.__version__}", flush=True)
    todo = [(what, n) for n in args.num_envs for what in args.what]
    t_start = time.time()
    with tempfile.TemporaryDirectory(prefix="brax-safe-bench-") as cache:
        cold, env = {}, None
        if args.jobs > 1:
            cold = _warm_up(todo, args, train_flags, cache)
            env = {"JAX_COMPILATION_CACHE_DIR": cache}
            print(f"compiled {len(todo)} rows, {args.jobs} at a time, in "
                  f"{time.time() - t_start:.0f} s; timing each alone:", flush=True)
        print(f"{'what':15} {'num_envs':>8} {'compile s':>9} {'env steps/s':>14} "
              f"{'peak GiB':>9}")
        for what, n in todo:
            r = _in_subprocess(what, n, args, train_flags, env)
            r["device"] = device
            first = cold.get((what, n))
            if first is not None and r.get("compile_s") is not None:
                r["warm_compile_s"] = r["compile_s"]
                r["compile_s"] = first.get("compile_s")  # cold, beside the other compiles
            rows.append(r)
            print(_fmt_row(r), flush=True)
            _write(args, argv, device, rows, t_start)
    print(f"whole table: {time.time() - t_start:.0f} s")
    parts = _write(args, argv, device, rows, t_start)
    if parts:
        print("per env step, us: " + " | ".join(f"{k}" for k in parts[0] if k != "num_envs"))
        for b in parts:
            print(f"{b['num_envs']:>8}: " + " | ".join(f"{v:.3f}" for k, v in b.items()
                                                       if k != "num_envs"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
