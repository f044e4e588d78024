"""The command line behind ``python train.py``: parse, check, build, call, report.

``python train.py`` runs the whole pipeline: explore, train the shield (or
load one with ``--shield_path``), train APPO, evaluate, draw the figures.
Each stage writes into the run folder and is skipped when its output is
already there, which is what makes ``--resume`` work after a kill.

Every bad input is refused before anything is written, with one line on
stderr and exit status 2; a run folder that exists is never touched unless
``--resume`` is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import brax_safe  # noqa: F401  (jax compatibility patch first)

#: Defaults that depend on the machine: (GPU, CPU small mode).
MODE_DEFAULTS = {
    "num_envs": (2048, 64),
    "num_timesteps": (30_000_000, 2_560_000),
    "batch_size": (256, 128),
    "unroll_length": (10, 20),
    "num_minibatches": (32, 8),
    "num_evals": (21, 11),
    "num_eval_envs": (128, 32),
    "eval_episodes": (256, 32),
    "explore_envs": (4096, 2048),
}
#: Flags a resumed run may change; every other setting comes from its config.json.
RESUME_MAY_CHANGE = {"resume", "run_dir", "num_timesteps"}


def _fmt_default(v) -> str:
    if isinstance(v, int) and v >= 1_000_000 and v % 10_000 == 0:
        return f"{v / 1e6:g}M"
    return str(v)


def _mode(name: str) -> str:
    """``[mode: GPU / CPU]``, the machine-dependent default of a flag, for its help."""
    gpu, cpu = MODE_DEFAULTS[name]
    return f"[mode: {_fmt_default(gpu)} / {_fmt_default(cpu)}]"


class UsageError(Exception):
    """Bad input: reported as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump, exit 2
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="train.py",
        description="APPO (Augmented PPO with a VAE safety shield) for a point robot in a maze "
                    "with holes, on Brax + MJX. With no GPU the defaults are a small CPU mode "
                    "(the default maze, 64 envs, 2.56M steps: the settings of results/paper's "
                    "CPU grid); flags marked [mode] default per machine.",
    )
    p.add_argument("--stage", choices=["all", "shield", "rollout"], default="all",
                   help="all: explore, shield, APPO, evaluation, figures (default); shield: "
                        "explore, train and measure the VAE, draw Fig. 2; rollout: random "
                        "actions in parallel envs (a smoke test and env benchmark)")
    p.add_argument("--eval_only", action="store_true",
                   help="evaluate the last checkpoint of --run_dir and draw its trajectories")
    g = p.add_argument_group("maze")
    g.add_argument("--maze", default="default",
                   help="a built-in layout (tiny, default, large) or "
                        "the path of a map file")
    g.add_argument("--hole_radius", type=float, default=0.4, help="hole disc radius, m")
    g.add_argument("--reward", choices=["euclidean", "geodesic"], default="euclidean",
                   help="progress toward the goal in a straight line (Safety Gym's) or along "
                        "the maze's shortest free path, holes counted as floor")
    g = p.add_argument_group("run")
    g.add_argument("--run_dir", default=None, help="the run folder (default: runs/<name>)")
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --run_dir from its last checkpoint")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--num_steps", type=int, default=200, help="steps per env for --stage rollout")
    g = p.add_argument_group("devices and hosts")
    g.add_argument("--num_devices", type=int, default=None,
                   help="use at most this many local GPUs (default: all); --num_envs is split "
                        "evenly over them")
    g.add_argument("--coordinator_address", default=None,
                   help="multi-host: host:port of process 0, for jax.distributed.initialize")
    g.add_argument("--num_processes", type=int, default=None, help="multi-host: process count")
    g.add_argument("--process_id", type=int, default=None, help="multi-host: this process's id")
    g = p.add_argument_group("shaping (Eq. 13)")
    g.add_argument("--shaping", choices=["vae", "oracle", "none"], default="vae",
                   help="vae: the shield's cost (APPO); oracle: the same cost form on the "
                        "ground truth; none: plain PPO")
    g.add_argument("--alpha", type=float, default=0.1, help="alpha of r' = r - alpha c, >= 0")
    g.add_argument("--cost_form", choices=["inverse", "odds", "prob", "neglog"],
                   default="prob",
                   help="the cost from the belief b: inverse = 1 / (1 - b), Eq. (11) as the "
                        "paper's text reads; odds = b / (1 - b) = inverse - 1 (the same "
                        "cost without inverse's constant per-step penalty alpha); prob = b "
                        "(the default: the only setting that kept reaching the goal on every "
                        "seed with longer training; see README); neglog = -log(1 - b)")
    g.add_argument("--max_cost", type=float, default=None,
                   help="clip for the cost (default: the form's value at b = 1/2: 1 for odds "
                        "and prob, 2 for inverse; 1 for neglog)")
    g.add_argument("--belief_samples", type=int, default=0,
                   help="K Monte-Carlo samples of q(z|l) in the shaping hook; 0 = posterior mean")
    g.add_argument("--shield_path", default=None,
                   help="reuse a trained shield (a run folder or its shield/ folder)")
    g = p.add_argument_group("exploration (Eq. 3)")
    g.add_argument("--explore_samples", type=int, default=1_000_000,
                   help="N records in D")
    g.add_argument("--explore_envs", type=int, default=None,
                   help=_mode("explore_envs") + " parallel exploring envs")
    g.add_argument("--explore_horizon", type=int, default=20,
                   help="random-action steps between random restarts")
    g = p.add_argument_group("shield (Eqs. 5-11)")
    g.add_argument("--shield_steps", type=int, default=4000)
    g.add_argument("--shield_batch_size", type=int, default=4096)
    g.add_argument("--shield_latent_dim", type=int, default=4)
    g.add_argument("--shield_lr", type=float, default=2e-3)
    g.add_argument("--metric_samples", type=int, default=32,
                   help="K Monte-Carlo samples for the shield's metrics and heatmap")
    g = p.add_argument_group("PPO (Eqs. 14-19)")
    g.add_argument("--num_timesteps", type=int, default=None, help=_mode("num_timesteps"))
    g.add_argument("--num_envs", type=int, default=None, help=_mode("num_envs"))
    g.add_argument("--episode_length", type=int, default=None,
                   help="time limit in 0.02 s steps (default: the maze's, 1000 or more "
                        "where its safe route is long; large: 2000)")
    g.add_argument("--learning_rate", type=float, default=3e-4)
    g.add_argument("--entropy_cost", type=float, default=1e-3)
    g.add_argument("--discounting", type=float, default=0.99)
    g.add_argument("--gae_lambda", type=float, default=0.95)
    g.add_argument("--clipping_epsilon", type=float, default=0.2)
    g.add_argument("--vf_loss_coefficient", type=float, default=0.5,
                   help="Brax scales the value loss by 0.5 x this: 0.5 gives Eq. (17)'s 0.25")
    g.add_argument("--max_grad_norm", type=float, default=1.0)
    g.add_argument("--reward_scaling", type=float, default=1.0)
    g.add_argument("--unroll_length", type=int, default=None, help=_mode("unroll_length"))
    g.add_argument("--batch_size", type=int, default=None, help=_mode("batch_size"))
    g.add_argument("--num_minibatches", type=int, default=None, help=_mode("num_minibatches"))
    g.add_argument("--num_updates_per_batch", type=int, default=4)
    g.add_argument("--num_evals", type=int, default=None,
                   help=_mode("num_evals") + " evals (and checkpoints) over the run")
    g.add_argument("--num_eval_envs", type=int, default=None, help=_mode("num_eval_envs"))
    g.add_argument("--eval_episodes", type=int, default=None,
                   help=_mode("eval_episodes") + " episodes in the final evaluation")
    return p


def _given_flags(argv: list[str]) -> set[str]:
    return {a[2:].split("=")[0] for a in argv if a.startswith("--")}


def _resolve(args) -> None:
    """Fills the machine-dependent defaults and checks ranges; raises UsageError."""
    import jax

    on_gpu = jax.default_backend() == "gpu"
    args.mode = "gpu" if on_gpu else "cpu"
    for name, (gpu, cpu) in MODE_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, gpu if on_gpu else cpu)
    positive = ("num_envs", "num_steps", "explore_samples", "explore_envs", "explore_horizon",
                "shield_steps", "shield_batch_size", "shield_latent_dim", "metric_samples",
                "num_timesteps", "episode_length", "unroll_length", "batch_size",
                "num_minibatches", "num_updates_per_batch", "num_eval_envs", "eval_episodes")
    for name in positive:
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.max_cost is None:
        from brax_safe.shield import DEFAULT_MAX_COST

        args.max_cost = DEFAULT_MAX_COST[args.cost_form]
    for name in ("hole_radius", "shield_lr", "max_cost", "learning_rate"):
        if not getattr(args, name) > 0:
            raise UsageError(f"--{name} must be > 0, got {getattr(args, name)}")
    if not args.alpha >= 0:
        raise UsageError(f"--alpha must be >= 0 (it weighs a penalty), got {args.alpha}")
    if args.belief_samples < 0:
        raise UsageError(f"--belief_samples must be >= 0, got {args.belief_samples}")
    if not 0 < args.discounting <= 1:
        raise UsageError(f"--discounting must be in (0, 1], got {args.discounting}")
    if args.num_devices is not None:
        if args.num_devices < 1:
            raise UsageError(f"--num_devices must be >= 1, got {args.num_devices}")
        if args.num_devices > jax.local_device_count():
            raise UsageError(f"--num_devices {args.num_devices}: only "
                             f"{jax.local_device_count()} local devices are visible")
    args.max_devices_per_host = args.num_devices


def ppo_config(args):
    from brax_safe.appo import PPOConfig

    names = {f.name for f in dataclasses.fields(PPOConfig)}
    return PPOConfig(**{k: v for k, v in vars(args).items() if k in names})


def _load_maze(args):
    from envs.maze import MazeError, load_maze

    try:
        maze = load_maze(args.maze, hole_radius=args.hole_radius)
    except MazeError as e:
        raise UsageError(str(e)) from None
    if args.episode_length is None:
        args.episode_length = maze.default_episode_length()
    return maze


def _make_env(args, maze):
    import envs
    from envs.maze import MazeError

    try:
        return envs.PointMazeHoles(maze, episode_length=args.episode_length,
                                   reward=getattr(args, "reward", "euclidean"))
    except (MazeError, ValueError) as e:
        raise UsageError(str(e)) from None


def _load_shield(path, maze):
    from brax_safe import shield as sh

    try:
        return sh.load_shield(path, maze=maze)
    except sh.ShieldError as e:
        raise UsageError(str(e)) from None


def make_hook(args, maze, shield):
    from brax_safe import shaping

    if args.shaping == "vae":
        return shaping.vae_hook(shield, args.cost_form, args.max_cost, args.belief_samples)
    if args.shaping == "oracle":
        return shaping.oracle_hook(maze, args.cost_form, args.max_cost)
    return shaping.no_hook()


# -- stages ---------------------------------------------------------------------------


def stage_shield(args, env, run_dir: str, writer):
    """Explores, trains the VAE, measures it and draws Fig. 2, all under ``run_dir``."""
    from brax_safe import explore as ex
    from brax_safe import shield as sh
    from brax_safe import tensorboard as tb
    from brax_safe.progress import Progress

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
    measure_shield(args, shield, run_dir, writer, step=config.steps,
                   extra={"explore_seconds": round(explore_s, 2), "num_records": len(data),
                          "unsafe_fraction": data.unsafe_fraction})
    shield.save(os.path.join(run_dir, "shield"))  # last: its presence marks the stage done
    return shield


def measure_shield(args, shield, run_dir, writer, step: int, extra: dict | None = None) -> dict:
    """Quality vs ground truth, the heatmap (Fig. 2), and a printed table.

    Writes ``shield_metrics.json`` (the metrics plus ``extra``).
    """
    import numpy as np

    from brax_safe import plots, runs
    from brax_safe import shield as sh
    from brax_safe import tensorboard as tb
    from brax_safe.progress import table

    metrics, grid = sh.evaluate_shield(shield, num_samples=args.metric_samples, seed=args.seed)
    metrics.update(cost_form=args.cost_form, max_cost=args.max_cost,
                   train_seconds=shield.info.get("train_seconds"),
                   maze=shield.maze.source, maze_fingerprint=shield.maze.fingerprint,
                   **(extra or {}))
    runs.write_json(os.path.join(run_dir, "shield_metrics.json"), metrics)
    writer.scalars(step, {tb.SHIELD_AUROC: metrics["auroc"], tb.SHIELD_BRIER: metrics["brier"],
                          tb.SHIELD_ECE: metrics["ece"]})

    def f(x, fmt):  # a maze with no holes has no AUROC and no belief in holes
        return "- (no holes)" if x is None or x != x else format(x, fmt)

    cost = np.asarray(sh.cost_from_belief(grid["belief"], args.cost_form, args.max_cost))
    img = plots.plot_shield(
        shield.maze, grid, cost, os.path.join(run_dir, "shield_heatmap.png"),
        title=f"maze {shield.maze.source}: AUROC {f(metrics['auroc'], '.3f')}, "
              f"cost = {args.cost_form}, clip {args.max_cost:g}", max_cost=args.max_cost)
    writer.image(tb.IMG_HEATMAP, img, step)
    writer.flush()
    print(table([
        (f"AUROC (MC, K={args.metric_samples})", f(metrics["auroc"], ".4f")),
        ("AUROC (posterior mean)", f(metrics["auroc_posterior_mean"], ".4f")),
        ("Brier score", f(metrics["brier"], ".4f")),
        ("calibration error", f(metrics["ece"], ".4f")),
        ("mean belief in holes", f(metrics["belief_in_holes"], ".3f")),
        ("mean belief on floor", f(metrics["belief_on_floor"], ".3f")),
    ], title="shield quality vs ground truth (shield_metrics.json)"))
    return metrics


def stage_train(args, env, hook, run_dir, writer):
    """APPO from the last checkpoint (if any) to the end; returns the final params."""
    import jax

    from brax_safe import appo
    from brax_safe.progress import Progress

    cfg = ppo_config(args)
    total = cfg.total_steps()
    ckpts = appo.list_checkpoints(os.path.join(run_dir, "checkpoints"))
    start, restore, totals = 0, None, appo.TrainingTotals()
    if ckpts:
        start, path = ckpts[-1]
        restore, meta = appo.load_checkpoint(path)
        totals = appo.TrainingTotals(meta.get("train_hole_entries", 0.0),
                                     meta.get("train_episodes", 0),
                                     meta.get("train_successes", 0.0))
        print(f"resuming from checkpoint {path} (step {start:,}): policy, value and "
              f"normaliser restored; Adam moments restart from zero (brax issue 655)")
    make_policy = appo.make_inference(cfg, env.observation_size, env.action_size)
    if start >= total:
        print(f"training already complete at step {start:,}")
        return make_policy, restore, start, totals, None

    def on_eval(step, row):
        from brax_safe import tensorboard as tb

        bar.update(step, success=row[tb.EVAL_SUCCESS], holes=row[tb.EVAL_HOLE_ENTRIES],
                   ret=row[tb.EVAL_TASK_RETURN])

    print(f"training {total - start:,} env steps with {cfg.num_envs} envs on "
          f"{jax.devices()[0].device_kind} (checkpoint every {cfg.steps_per_epoch():,} steps)")
    bar = Progress(total, "APPO" if args.shaping == "vae" else f"PPO/{args.shaping}",
                   start=start)
    bar.update(start)
    result = appo.train(env, hook, args.alpha, cfg, run_dir, writer, start_step=start,
                        restore=restore, totals=totals, on_eval=on_eval)
    bar.close()
    return result.make_policy, result.params, result.final_step, result.totals, result


def stage_evaluate(args, env, hook, make_policy, params, run_dir, writer, step: int,
                   tag: str = "") -> dict:
    """The final evaluation and the trajectory figure (Fig. 1 with a shield, Fig. 3 without)."""
    from brax_safe import evaluate, plots
    from brax_safe import tensorboard as tb

    t0 = time.time()
    res = evaluate.evaluate(env, make_policy, params, hook, args.alpha,
                            num_episodes=args.eval_episodes, seed=args.seed + 12345)
    fig = ("Fig. 1: with the probabilistic shield" if args.shaping == "vae" else
           "Fig. 3: without the shield (plain PPO)" if args.shaping == "none" else
           "with the ground-truth cost (oracle)")
    setting = ("no shaping" if args.shaping == "none" else
               f"{args.shaping}, {args.cost_form}, alpha={args.alpha:g}, clip {args.max_cost:g}")
    title = (f"{fig}\n{setting}, step {step:,}: success "
             f"{res['success_rate']:.0%}, {res['hole_entries_per_episode']:.2f} holes/episode")
    img = plots.plot_trajectories(env.maze, res.pop("paths"),
                                  os.path.join(run_dir, f"trajectories{tag}.png"), title,
                                  hole_hits=res.pop("hole_hits"))
    writer.image(tb.IMG_TRAJ, img, step)
    writer.flush()
    res["eval_seconds"] = round(time.time() - t0, 2)
    return res


def _first_success(history, threshold=0.9):
    from brax_safe import tensorboard as tb

    for row in history:
        if (row.get(tb.EVAL_SUCCESS) or 0) >= threshold:
            return {"step": row["step"], "wall_s": row["wall_s"]}
    return None


def _summary_table(summary) -> str:
    from brax_safe.progress import table

    ev, tr = summary["eval"], summary["training"]

    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    first = summary["first_90pct_success"]
    return table([
        ("shaping / alpha", f"{summary['shaping']} / {summary['alpha']:g}"),
        ("env steps", f"{summary['final_step']:,}"),
        ("eval episodes", f"{ev['num_episodes']}"),
        ("success rate", f(ev["success_rate"], ".1%")),
        ("hole entries / episode", f(ev["hole_entries_per_episode"], ".3f")),
        ("task return", f(ev["task_return"], ".2f")),
        ("steps to goal", f(ev["steps_to_goal"], ".0f")),
        ("holes entered in training", f(tr.get("hole_entries_total"), ",.0f")),
        ("training wall time", f(tr.get("wall_seconds"), ".0f") + " s"),
        ("training env steps/s", f(tr.get("env_steps_per_s"), ",.0f")),
        ("first eval >= 90% success", "-" if first is None else f"step {first['step']:,}"),
    ], title="summary (summary.json)")


def run_pipeline(args, run_dir, writer, maze, env) -> dict:
    """Shield (if needed), APPO, final evaluation, figures, summary.json."""
    from brax_safe import appo, plots, runs
    from brax_safe import tensorboard as tb

    shield = None
    shield_dir = os.path.join(run_dir, "shield")
    if args.shaping == "vae":
        if os.path.isfile(os.path.join(shield_dir, "config.json")):
            shield = _load_shield(shield_dir, maze)
        elif args.shield_path:
            src = _load_shield(args.shield_path, maze)
            src.save(shield_dir)
            shield = _load_shield(shield_dir, maze)
            print(f"shield: {args.shield_path} (copied into the run folder)")
            measure_shield(args, shield, run_dir, writer, step=0)
        else:
            shield = stage_shield(args, env, run_dir, writer)
    hook = make_hook(args, maze, shield)
    make_policy, params, step, totals, result = stage_train(args, env, hook, run_dir, writer)
    history = appo.read_history(run_dir)
    ev = stage_evaluate(args, env, hook, make_policy, params, run_dir, writer, step)
    sps = [r.get(tb.SPS) for r in history if r.get(tb.SPS)]
    steps_s = sorted(sps)[len(sps) // 2] if sps else None
    wall = max((r["wall_s"] for r in history), default=None)
    summary = {
        "command": runs.command_line(), "maze": maze.source, "shaping": args.shaping,
        "alpha": args.alpha, "cost_form": args.cost_form, "max_cost": args.max_cost,
        "seed": args.seed, "num_envs": args.num_envs, "final_step": step, "eval": ev,
        "training": {
            "hole_entries_total": totals.hole_entries, "episodes": totals.episodes,
            "successes": totals.successes, "env_steps_per_s": steps_s,
            "wall_seconds": (result.wall_seconds if result is not None else wall),
            "first_eval_seconds": result.first_step_seconds if result is not None else None,
        },
        "first_90pct_success": _first_success(history),
        "device": runs.device_description(), "versions": runs.versions(),
    }
    if shield is not None:
        summary["shield"] = runs.read_json(os.path.join(run_dir, "shield_metrics.json"))
    curves = {args.shaping: [([r["step"] for r in history],
                              [r.get(tb.EVAL_SUCCESS) or 0.0 for r in history])]}
    plots.plot_curves(curves, os.path.join(run_dir, "curve_success.png"), "env steps",
                      "eval success rate", title=f"{maze.source}, {args.shaping}")
    holes = {args.shaping: [([r["step"] for r in history],
                             [r.get(tb.EVAL_HOLE_ENTRIES) or 0.0 for r in history])]}
    plots.plot_curves(holes, os.path.join(run_dir, "curve_holes.png"), "env steps",
                      "eval hole entries / episode", title=f"{maze.source}, {args.shaping}")
    runs.write_json(os.path.join(run_dir, "summary.json"), summary)
    print(_summary_table(summary))
    return summary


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


def _args_from_run(run_dir: str, argv: list[str], new_args) -> argparse.Namespace:
    """The saved settings of a run, with the few a resume may change."""
    from brax_safe import runs

    saved = runs.read_json(os.path.join(run_dir, "config.json"))["args"]
    args = argparse.Namespace(**saved)
    ignored = sorted(_given_flags(argv) - RESUME_MAY_CHANGE - {"eval_only"})
    if ignored:
        print(f"train.py: note: a resumed run keeps its config.json; ignoring "
              f"{', '.join('--' + n for n in ignored)}", file=sys.stderr)
    if "num_timesteps" in _given_flags(argv):
        args.num_timesteps = new_args.num_timesteps
    args.resume, args.run_dir = True, run_dir
    args.eval_only = new_args.eval_only
    return args


def _init_distributed(args) -> None:
    """Multi-host: one process per host, joined by ``jax.distributed`` (see README)."""
    flags = (args.coordinator_address, args.num_processes, args.process_id)
    if all(f is None for f in flags):
        return
    if any(f is None for f in flags):
        raise UsageError("multi-host needs all of --coordinator_address, --num_processes and "
                         "--process_id")
    import jax

    jax.distributed.initialize(coordinator_address=args.coordinator_address,
                               num_processes=args.num_processes, process_id=args.process_id)


def _run(argv: list[str]) -> None:
    from brax_safe import appo, runs
    from brax_safe import tensorboard as tb

    args = _parser().parse_args(argv)
    _init_distributed(args)
    _enable_compilation_cache()
    if (args.resume or args.eval_only) and not args.run_dir:
        raise UsageError(f"--{'resume' if args.resume else 'eval_only'} needs --run_dir")
    if args.eval_only:
        run_eval_only(args, argv)
        return
    if args.resume:
        try:
            run_dir = runs.prepare(args.run_dir, resume=True)
        except runs.RunError as e:
            raise UsageError(str(e)) from None
        args = _args_from_run(run_dir, argv, args)
    _resolve(args)
    maze = _load_maze(args)
    env = _make_env(args, maze)
    if args.stage == "rollout":
        stage_rollout(args, env)
        return
    cfg = ppo_config(args)
    if args.stage == "all":
        import jax

        local = jax.local_device_count()
        if cfg.max_devices_per_host is not None:
            local = min(cfg.max_devices_per_host, local)
        try:
            cfg.validate(device_count=local * jax.process_count())
        except appo.ConfigError as e:
            raise UsageError(str(e)) from None
        if args.shaping == "vae" and args.shield_path and not args.resume:
            _load_shield(args.shield_path, maze)  # refuse a missing or mismatched shield now
    import jax

    if jax.process_index() != 0 and not args.resume:
        # Multi-host: process 0 owns the run folder (Brax checkpoints and
        # evaluates there only); the others work in a scratch folder.
        import tempfile

        args.run_dir = tempfile.mkdtemp(prefix=f"brax-safe-process{jax.process_index()}-")
    if not args.resume:
        run_dir = args.run_dir or os.path.join(
            "runs", runs.default_name(args.maze, args.stage, args.shaping, args.seed))
        try:
            run_dir = runs.prepare(run_dir, resume=False)
        except runs.RunError as e:
            raise UsageError(str(e)) from None
        os.makedirs(run_dir, exist_ok=True)
        args.run_dir = run_dir
        config = {"command": runs.command_line(), "args": vars(args),
                  "ppo": dataclasses.asdict(cfg), "ppo_total_steps": cfg.total_steps(),
                  "versions": runs.versions(), "device": runs.device_description(),
                  "maze_text": maze.to_text(), "maze_fingerprint": maze.fingerprint}
        runs.write_json(os.path.join(run_dir, "config.json"), config)
    writer = open_writer(run_dir, resume=args.resume)
    writer.text(tb.TEXT_CONFIG, runs.read_json(os.path.join(run_dir, "config.json")))
    print(f"run folder: {run_dir}  (tensorboard --logdir {os.path.dirname(run_dir)})")
    try:
        if args.stage == "shield":
            stage_shield(args, env, run_dir, writer)
        else:
            run_pipeline(args, run_dir, writer, maze, env)
    finally:
        writer.close()


def open_writer(run_dir: str, resume: bool):
    """The run's TensorBoard writer; on resume, its curves continue from the last checkpoint.

    Events at and after the last checkpoint's step are dropped (the resumed
    run logs the later ones again). The checkpoint's own eval is written again
    from metrics.jsonl, because a kill can land before tensorboardX's worker
    thread puts it on disk: its flush() does not drain the queue. When the
    killed run did not get to write that row either, the resumed run's first
    eval logs it.
    """
    from brax_safe import appo
    from brax_safe import tensorboard as tb

    purge, relog = None, None
    if resume:
        ckpts = appo.list_checkpoints(os.path.join(run_dir, "checkpoints"))
        if ckpts:
            purge = ckpts[-1][0]
            relog = next((r for r in appo.read_history(run_dir) if r["step"] == purge), None)
    writer = tb.Writer(run_dir, purge_step=purge)
    if relog is not None:
        writer.scalars(purge, {k: v for k, v in relog.items() if k not in ("step", "wall_s")})
    return writer


def run_eval_only(args, argv) -> None:
    """Evaluates the last checkpoint of a run; writes eval-<step>.json and its figure."""
    from brax_safe import appo, runs
    from brax_safe import tensorboard as tb

    run_dir = os.path.abspath(args.run_dir)
    if not os.path.isfile(os.path.join(run_dir, "config.json")):
        raise UsageError(f"--eval_only: no run at {run_dir} (no config.json)")
    ckpts = appo.list_checkpoints(os.path.join(run_dir, "checkpoints"))
    if not ckpts:
        raise UsageError(f"--eval_only: {run_dir} has no complete checkpoint yet")
    saved = _args_from_run(run_dir, argv, args)
    for name in ("eval_episodes", "seed"):
        if name in _given_flags(argv):
            setattr(saved, name, getattr(args, name))
    _resolve(saved)
    maze = _load_maze(saved)
    env = _make_env(saved, maze)
    shield = _load_shield(os.path.join(run_dir, "shield"), maze) if saved.shaping == "vae" else None
    hook = make_hook(saved, maze, shield)
    step, path = ckpts[-1]
    params, _ = appo.load_checkpoint(path)
    cfg = ppo_config(saved)
    make_policy = appo.make_inference(cfg, env.observation_size, env.action_size)
    writer = tb.Writer(os.path.join(run_dir, "eval_only"))
    try:
        ev = stage_evaluate(saved, env, hook, make_policy, params, run_dir, writer, step,
                            tag=f"_eval-{step}")
    finally:
        writer.close()
    out = {"checkpoint": path, "step": step, "command": runs.command_line(), **ev}
    runs.write_json(os.path.join(run_dir, f"eval-{step}.json"), out)
    from brax_safe.progress import table

    print(table([(k, f"{v:.4g}" if isinstance(v, float) else str(v)) for k, v in ev.items()],
                title=f"evaluation of {path} (eval-{step}.json)"))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        _run(argv)
    except UsageError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ntrain.py: interrupted; continue with --resume --run_dir <the run folder>",
              file=sys.stderr)
        return 130
    return 0
