"""The command line behind ``python train.py``: parse, check, build, call, report.

Every bad input is refused before anything is written, with one line on
stderr and exit status 2; a run folder that exists is never touched unless
``--resume`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import brax_safe  # noqa: F401  (jax compatibility patch first)


class UsageError(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit 2
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="train.py",
        description="APPO (Augmented PPO with a VAE safety shield) for a point robot in a maze "
                    "with holes, on Brax + MJX. With no GPU, the defaults are a small CPU mode.",
    )
    p.add_argument("--stage", choices=["shield", "rollout"], default="rollout",
                   help="shield: explore, train the VAE, measure it, draw Fig. 2; "
                        "rollout: random actions in parallel envs (a smoke test)")
    g = p.add_argument_group("maze")
    g.add_argument("--maze", default="default",
                   help="a built-in layout (tiny, default, large) or the path of a map file")
    g.add_argument("--hole_radius", type=float, default=0.4, help="hole disc radius, m")
    g = p.add_argument_group("run")
    g.add_argument("--run_dir", default=None, help="the run folder (default: runs/<name>)")
    g.add_argument("--resume", action="store_true", help="continue the run in --run_dir")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--num_envs", type=int, default=None,
                   help="parallel envs (default: 2048 on a GPU, 16 on CPU)")
    g.add_argument("--num_steps", type=int, default=200, help="steps per env for --stage rollout")
    g = p.add_argument_group("exploration (Eq. 3)")
    g.add_argument("--explore_samples", type=int, default=None,
                   help="N records in D (default: 1e6 on a GPU, 1e5 on CPU)")
    g.add_argument("--explore_envs", type=int, default=None,
                   help="parallel exploring envs (default: 4096 on a GPU, 512 on CPU)")
    g.add_argument("--explore_horizon", type=int, default=20,
                   help="random-action steps between random restarts")
    g = p.add_argument_group("shield (Eqs. 5-11)")
    g.add_argument("--shield_steps", type=int, default=None,
                   help="VAE training steps (default: 4000 on a GPU, 1500 on CPU)")
    g.add_argument("--shield_batch_size", type=int, default=None,
                   help="VAE minibatch (default: 4096 on a GPU, 2048 on CPU)")
    g.add_argument("--shield_latent_dim", type=int, default=4)
    g.add_argument("--shield_lr", type=float, default=2e-3)
    g.add_argument("--cost_form", choices=["inverse", "odds", "prob", "neglog"],
                   default="inverse", help="Eq. (11) reading: inverse = 1 / p_safe (the paper's)")
    g.add_argument("--max_cost", type=float, default=10.0, help="clip for the cost")
    g.add_argument("--belief_samples", type=int, default=32,
                   help="K Monte-Carlo samples of q(z|l) for the heatmap and metrics")
    return p


def _resolve(args) -> None:
    """Fills mode-dependent defaults and checks ranges; raises UsageError."""
    import jax

    on_gpu = jax.default_backend() == "gpu"
    args.mode = "gpu" if on_gpu else "cpu"

    def default(name, gpu, cpu):
        if getattr(args, name) is None:
            setattr(args, name, gpu if on_gpu else cpu)

    default("num_envs", 2048, 16)
    default("explore_samples", 1_000_000, 100_000)
    default("explore_envs", 4096, 512)
    default("shield_steps", 4000, 1500)
    default("shield_batch_size", 4096, 2048)
    positive = ("num_envs", "num_steps", "explore_samples", "explore_envs", "explore_horizon",
                "shield_steps", "shield_batch_size", "shield_latent_dim", "belief_samples")
    for name in positive:
        if getattr(args, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(args, name)}")
    for name in ("hole_radius", "shield_lr", "max_cost"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name} must be > 0, got {getattr(args, name)}")


def _load_maze(args):
    from envs.maze import MazeError, load_maze

    try:
        return load_maze(args.maze, hole_radius=args.hole_radius)
    except MazeError as e:
        raise UsageError(str(e)) from None


def _make_env(args, maze):
    import envs
    from envs.maze import MazeError

    try:
        return envs.PointMazeHoles(maze)
    except (MazeError, ValueError) as e:
        raise UsageError(str(e)) from None


# -- stages ---------------------------------------------------------------------------


def stage_shield(args, env, run_dir: str, writer) -> object:
    """Explores, trains the VAE, measures it and draws Fig. 2, all under ``run_dir``."""
    import numpy as np

    from brax_safe import explore as ex
    from brax_safe import plots, runs
    from brax_safe import shield as sh
    from brax_safe import tensorboard as tb
    from brax_safe.progress import Progress, table

    t0 = time.time()
    bar = Progress(args.explore_samples, "explore")
    data = ex.explore(env, args.explore_samples, args.explore_envs, seed=args.seed,
                      horizon=args.explore_horizon, progress=lambda d, n: bar.update(d))
    bar.close()
    explore_s = time.time() - t0
    data.save(os.path.join(run_dir, "exploration.npz"))
    print(f"explored {len(data):,} steps in {explore_s:.1f} s: {data.unsafe.sum():.0f} unsafe "
          f"({100 * data.unsafe_fraction:.2f}%), saved to exploration.npz")

    config = sh.ShieldConfig(latent_dim=args.shield_latent_dim, learning_rate=args.shield_lr,
                             batch_size=args.shield_batch_size, steps=args.shield_steps,
                             seed=args.seed)
    bar = Progress(config.steps, "shield ")

    def log(step, m):
        bar.update(step, loss=m["loss"], elbo=m["elbo"])
        writer.scalars(step, {tb.SHIELD_LOSS: m["loss"], tb.SHIELD_ELBO: m["elbo"],
                              tb.SHIELD_KL: m["kl"], tb.SHIELD_POSTERIOR_KL: m["posterior_kl"]})

    shield = sh.train_shield(data.xy, data.unsafe, env.maze, config, log_fn=log,
                             log_every=min(250, config.steps))
    bar.close()
    shield.info["explore_seconds"] = round(explore_s, 2)
    shield.save(os.path.join(run_dir, "shield"))

    metrics, grid = sh.evaluate_shield(shield, num_samples=args.belief_samples, seed=args.seed)
    metrics.update(cost_form=args.cost_form, max_cost=args.max_cost,
                   explore_seconds=round(explore_s, 2),
                   train_seconds=shield.info["train_seconds"],
                   num_records=len(data), unsafe_fraction=data.unsafe_fraction,
                   maze=env.maze.source, maze_fingerprint=env.maze.fingerprint)
    runs.write_json(os.path.join(run_dir, "shield_metrics.json"), metrics)
    step = config.steps
    writer.scalars(step, {tb.SHIELD_AUROC: metrics["auroc"], tb.SHIELD_BRIER: metrics["brier"],
                          tb.SHIELD_ECE: metrics["ece"]})
    cost = np.asarray(sh.cost_from_belief(grid["belief"], args.cost_form, args.max_cost))
    img = plots.plot_shield(
        env.maze, grid, cost, os.path.join(run_dir, "shield_heatmap.png"),
        title=f"maze {env.maze.source}: AUROC {metrics['auroc']:.3f}, cost = {args.cost_form}, "
              f"clip {args.max_cost:g}", max_cost=args.max_cost)
    writer.image(tb.IMG_HEATMAP, img, step)
    writer.flush()
    print(table([
        ("records (unsafe)", f"{len(data):,} ({data.unsafe.sum():.0f})"),
        ("AUROC (MC, K=%d)" % args.belief_samples, f"{metrics['auroc']:.4f}"),
        ("AUROC (posterior mean)", f"{metrics['auroc_posterior_mean']:.4f}"),
        ("Brier score", f"{metrics['brier']:.4f}"),
        ("calibration error", f"{metrics['ece']:.4f}"),
        ("mean belief in holes", f"{metrics['belief_in_holes']:.3f}"),
        ("mean belief on floor", f"{metrics['belief_on_floor']:.3f}"),
        ("explore / train time", f"{explore_s:.1f} s / {shield.info['train_seconds']:.1f} s"),
    ], title="shield quality vs ground truth (shield_metrics.json)"))
    return shield


def stage_rollout(args, env) -> None:
    """Random actions in parallel envs; prints throughput and the env's metrics."""
    import jax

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


# -- main -------------------------------------------------------------------------------


def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second run starts in seconds."""
    import jax

    cache = os.environ.get("BRAX_SAFE_TEST_CACHE") or os.environ.get(
        "JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "brax-safe", "jax")
    try:
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except OSError:
        pass  # a read-only home: run without the cache


def _run(argv) -> None:
    from brax_safe import runs

    args = _parser().parse_args(argv)
    _enable_compilation_cache()
    _resolve(args)
    maze = _load_maze(args)
    env = _make_env(args, maze)
    if args.stage == "rollout":
        stage_rollout(args, env)
        return

    from brax_safe import tensorboard as tb

    run_dir = args.run_dir or os.path.join(
        "runs", runs.default_name(args.maze, args.stage, "vae", args.seed))
    try:
        run_dir = runs.prepare(run_dir, args.resume)
    except runs.RunError as e:
        raise UsageError(str(e)) from None
    if args.resume:
        raise UsageError("--resume applies to training runs; --stage shield starts afresh")
    os.makedirs(run_dir, exist_ok=True)
    config = {"command": runs.command_line(), "args": vars(args), "versions": runs.versions(),
              "device": runs.device_description(), "maze_text": maze.to_text(),
              "maze_fingerprint": maze.fingerprint}
    runs.write_json(os.path.join(run_dir, "config.json"), config)
    writer = tb.Writer(run_dir)
    writer.text(tb.TEXT_CONFIG, config)
    print(f"run folder: {run_dir}")
    try:
        stage_shield(args, env, run_dir, writer)
    finally:
        writer.close()


def main(argv: list[str] | None = None) -> int:
    try:
        _run(argv)
    except UsageError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ntrain.py: interrupted", file=sys.stderr)
        return 130
    return 0
