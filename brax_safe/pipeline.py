"""The stages of a run, in order, from one typed config: the only module that wires them all.

    resolve      RunConfig + machine -> resolved RunConfig and the env
    explore      env -> D = {(x, y, u)}                          (Eq. 3)
    shield       D -> the VAE shield, its quality and Fig. 2      (Eqs. 5-11)
    train        env + cost hook -> APPO policy, checkpoints      (Eqs. 13-19)
    evaluate     policy -> success, holes, Figs. 1 / 3
    summarize    summary.json, learning curves

:func:`run` runs them into a run folder (``brax_safe.runs.RunDir``); each
stage is skipped when its output is already there, which is what makes a
resume work after a kill. :func:`eval_only` evaluates a saved run.

Bad input raises :class:`brax_safe.config.ConfigError` (or the maze's,
shield's and run folder's own errors) before anything is written; the CLI
turns each into one line and exit status 2. A non-finite loss, parameter or
eval metric raises :class:`NonFiniteError` (exit 3): that checkpoint is not
written, and the last good one stays the resume point.
"""

from __future__ import annotations

import math
import os
import time

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np

import brax_safe
import envs
from brax_safe import appo, evaluate, explore, lagrangian, plots, runs, safety_filter, shaping
from brax_safe import shield as sh
from brax_safe import tensorboard as tb
from brax_safe.config import ConfigError, RunConfig, resolve
from brax_safe.progress import Progress, table
from envs.maze import MazeError


class NonFiniteError(RuntimeError):
    """Training produced a NaN or an infinity: the run stops (exit 3)."""


# -- resolve ---------------------------------------------------------------------------


def build_env(cfg: RunConfig):
    """The env of ``cfg`` through Brax's registry, so every registered variant trains.

    Raises:
      ConfigError: an unknown env name or settings the env refuses.
      MazeError: a bad maze.
    """
    name = cfg.env.env
    if name not in envs.ENV_NAMES:
        raise ConfigError(f"--env: unknown env {name!r}; use one of {', '.join(envs.ENV_NAMES)}")
    kw = {"hole_radius": cfg.env.hole_radius, "reward": cfg.env.reward,
          "timestep": cfg.env.timestep,
          "turn_servo": cfg.env.turn_servo, "episode_length": cfg.ppo.episode_length}
    if cfg.env.maze is not None:
        kw["maze"] = cfg.env.maze
    try:
        return brax.envs.get_environment(name, **kw)
    except MazeError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None


def prepare(cfg: RunConfig, platform: str | None = None):
    """Resolves ``cfg`` on this machine and builds its env: ``(cfg, env)``.

    Fills the machine's defaults, then what the env decides (its maze and
    time limit), and checks that PPO can run on the devices in use.
    """
    cfg = resolve(cfg, platform or jax.default_backend())
    env = build_env(cfg)
    cfg = cfg.replace(maze=env.maze.source, episode_length=env.episode_length)
    local = jax.local_device_count()
    if cfg.run.num_devices is not None:
        if cfg.run.num_devices > local:
            raise ConfigError(f"--num_devices {cfg.run.num_devices}: only {local} local "
                              "devices are visible")
        local = cfg.run.num_devices
    cfg.ppo.validate(device_count=local * jax.process_count())
    if cfg.shaping.cost_limit is not None and local * jax.process_count() > 1:
        raise ConfigError("--cost_limit runs on one device (each device would keep its own "
                          "multiplier): add --num_devices 1")
    return cfg, env


# -- the shield -----------------------------------------------------------------------


def explore_stage(env, cfg: RunConfig, run: runs.RunDir) -> explore.Exploration:
    """Collects D (Eq. 3) and saves it as ``exploration.npz``."""
    e = cfg.explore
    t0 = time.time()
    bar = Progress(e.explore_samples, "explore")
    data = explore.explore(env, e.explore_samples, e.explore_envs, seed=cfg.run.seed,
                           horizon=e.explore_horizon, progress=lambda d, n: bar.update(d))
    bar.close()
    data.save(run.exploration)
    print(f"explored {len(data):,} steps in {time.time() - t0:.1f} s: {data.unsafe.sum():.0f} "
          f"unsafe ({100 * data.unsafe_fraction:.2f}%), saved to exploration.npz")
    return data


def shield_stage(env, cfg: RunConfig, run: runs.RunDir, writer) -> sh.Shield:
    """Explores, trains the VAE, measures it and draws Fig. 2, all in the run folder."""
    t0 = time.time()
    data = explore_stage(env, cfg, run)
    explore_s = time.time() - t0
    s = cfg.shield
    config = sh.VAEConfig(latent_dim=s.shield_latent_dim, learning_rate=s.shield_lr,
                          batch_size=s.shield_batch_size, steps=s.shield_steps,
                          seed=cfg.run.seed)
    bar = Progress(config.steps, "shield ")

    def log(step, m):
        bar.update(step, loss=m["loss"], elbo=m["elbo"])
        writer.scalars(step, {tb.SHIELD_LOSS: m["loss"], tb.SHIELD_ELBO: m["elbo"],
                              tb.SHIELD_KL: m["kl"], tb.SHIELD_POSTERIOR_KL: m["posterior_kl"]})

    shield = sh.train_shield(data.xy, data.unsafe, env.maze, config, log_fn=log,
                             log_every=min(250, config.steps))
    bar.close()
    shield.info["explore_seconds"] = round(explore_s, 2)
    measure_shield(shield, cfg, run, writer, step=config.steps,
                   extra={"explore_seconds": round(explore_s, 2), "num_records": len(data),
                          "unsafe_fraction": data.unsafe_fraction})
    shield.save(run.shield_dir)  # last: its presence marks the stage done
    return shield


def _fmt(x, fmt: str) -> str:
    """A metric for a table; a maze with no holes has no AUROC and no belief in holes."""
    return "- (no holes)" if x is None or x != x else format(x, fmt)


def measure_shield(shield: sh.Shield, cfg: RunConfig, run: runs.RunDir, writer, step: int,
                   extra: dict | None = None) -> dict:
    """Quality vs ground truth, the heatmap (Fig. 2) and a printed table.

    Writes ``shield_metrics.json`` (the metrics plus ``extra``).
    """
    sc = cfg.shaping
    metrics, grid = sh.evaluate_shield(shield, num_samples=cfg.shield.metric_samples,
                                       seed=cfg.run.seed)
    metrics.update(cost_form=sc.cost_form, max_cost=sc.clip,
                   train_seconds=shield.info.get("train_seconds"),
                   maze=shield.maze.source, maze_fingerprint=shield.maze.fingerprint,
                   **(extra or {}))
    runs.write_json(run.shield_metrics, metrics)
    writer.scalars(step, {tb.SHIELD_AUROC: metrics["auroc"], tb.SHIELD_BRIER: metrics["brier"],
                          tb.SHIELD_ECE: metrics["ece"]})
    cost = np.asarray(sh.cost_from_belief(grid["belief"], sc.cost_form, sc.clip))
    img = plots.plot_shield(
        shield.maze, grid, cost, run.shield_heatmap,
        title=f"maze {shield.maze.source}: AUROC {_fmt(metrics['auroc'], '.3f')}, "
              f"cost = {sc.cost_form}, clip {sc.clip:g}", max_cost=sc.clip)
    writer.image(tb.IMG_HEATMAP, img, step)
    writer.flush()
    print(table([
        (f"AUROC (MC, K={cfg.shield.metric_samples})", _fmt(metrics["auroc"], ".4f")),
        ("AUROC (posterior mean)", _fmt(metrics["auroc_posterior_mean"], ".4f")),
        ("Brier score", _fmt(metrics["brier"], ".4f")),
        ("calibration error", _fmt(metrics["ece"], ".4f")),
        ("mean belief in holes", _fmt(metrics["belief_in_holes"], ".3f")),
        ("mean belief on floor", _fmt(metrics["belief_on_floor"], ".3f")),
    ], title="shield quality vs ground truth (shield_metrics.json)"))
    return metrics


def needs_shield(cfg: RunConfig) -> bool:
    """The VAE shaping and the VAE safety filter both need the shield."""
    return cfg.shaping.shaping == "vae" or cfg.filter.safety_filter == "vae"


def get_shield(env, cfg: RunConfig, run: runs.RunDir, writer) -> sh.Shield | None:
    """The run's shield: its own (resume), a copy of ``--shield_path``, or a new one.

    None when neither the shaping nor the safety filter needs one.
    """
    if not needs_shield(cfg):
        return None
    if run.has_shield():
        return sh.load_shield(run.shield_dir, maze=env.maze)
    if cfg.shield.shield_path:
        sh.load_shield(cfg.shield.shield_path, maze=env.maze).save(run.shield_dir)
        shield = sh.load_shield(run.shield_dir, maze=env.maze)
        print(f"shield: {cfg.shield.shield_path} (copied into the run folder)")
        measure_shield(shield, cfg, run, writer, step=0)
        return shield
    return shield_stage(env, cfg, run, writer)


def make_hook(cfg: RunConfig, maze, shield: sh.Shield | None) -> shaping.Hook:
    """The cost hook of ``--shaping`` (Eq. 11's cost, or none)."""
    sc = cfg.shaping
    if sc.shaping == "vae":
        return shaping.vae_hook(shield, sc.cost_form, sc.clip, sc.belief_samples)
    if sc.shaping == "oracle":
        return shaping.oracle_hook(maze, sc.cost_form, sc.clip)
    if sc.shaping == "cost":
        return shaping.cost_hook()
    return shaping.no_hook()


def make_safety_layer(cfg: RunConfig, env, shield: sh.Shield | None):
    """The safety filter of ``--safety_filter`` (``safety_filter.SafetyFilter``), or None.

    Raises:
      ConfigError: the env lacks the robot model the filter reads.
    """
    f = cfg.filter
    if f.safety_filter == "none":
        return None
    try:
        return safety_filter.build(env, f.safety_filter, f.filter_threshold, f.filter_margin,
                                   f.filter_points, f.intervention_penalty, shield=shield)
    except safety_filter.FilterError as e:
        raise ConfigError(str(e)) from None


# -- training -------------------------------------------------------------------------


def make_lagrangian(cfg: RunConfig, totals: appo.TrainingTotals):
    """``(PIDLagrangian, start state)`` of ``--cost_limit``, or None for a fixed alpha.

    A resumed run starts from its checkpoint's state (``totals.lagrange``).
    """
    sc = cfg.shaping
    if sc.cost_limit is None:
        return None
    pid = lagrangian.PIDLagrangian(sc.cost_limit, kp=sc.lagrangian_kp, ki=sc.lagrangian_ki,
                                   kd=sc.lagrangian_kd, ema=sc.lagrangian_ema)
    return pid, (totals.lagrange or pid.init(sc.alpha))



def _first_nonfinite(row: dict) -> tuple[str, float] | None:
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            return k, v
    return None


class TrainLogger:
    """``appo.train``'s callbacks: the NaN guard, checkpoints, TensorBoard, metrics.jsonl.

    ``on_params`` checks the parameters and writes the epoch's checkpoint
    (still incomplete); ``on_eval`` checks the losses and eval metrics, then
    completes the checkpoint with the training totals, logs the row and
    updates the progress bar. On the first non-finite value it discards that
    checkpoint and raises :class:`NonFiniteError`, so the last good checkpoint
    stays the resume point.
    """

    def __init__(self, run: runs.RunDir, writer, ppo_cfg, obs_size: int, action_size: int,
                 bar: Progress | None = None):
        self.run, self.writer, self.cfg = run, writer, ppo_cfg
        self.obs_size, self.action_size, self.bar = obs_size, action_size, bar
        self.pending: set[int] = set()
        self.bad_params: dict[int, str] = {}
        self.t0 = time.time()

    def on_params(self, step: int, params) -> None:
        leaves = jax.tree_util.tree_leaves(params)
        finite = bool(jax.device_get(jnp.all(jnp.stack(
            [jnp.all(jnp.isfinite(x)) for x in leaves]))))
        if not finite:
            self.bad_params[step] = "the policy or value parameters"
            return
        appo.save_checkpoint(self.run, step, params, self.cfg, self.obs_size, self.action_size)
        self.pending.add(step)

    def on_eval(self, step: int, row: dict, totals: appo.TrainingTotals) -> None:
        bad = self.bad_params.get(step)
        hit = _first_nonfinite({k: v for k, v in row.items() if k not in ("step", "wall_s")})
        if bad or hit:
            if step in self.pending:
                self.run.discard_checkpoint(step)
            what = bad or f"{hit[0]} = {hit[1]}"
            last = self.run.latest_checkpoint()
            where = (f"the last good checkpoint is step {last[0]:,} (--resume continues from "
                     "it)" if last else "no checkpoint was written")
            raise NonFiniteError(f"non-finite values at step {step:,} ({what}); stopped, "
                                 f"{where}")
        if step in self.pending:
            self.pending.discard(step)
            self.run.mark_complete(step, {**totals.as_meta(),
                                          "wall_seconds": round(time.time() - self.t0, 2)})
        self.writer.scalars(step, {k: v for k, v in row.items() if k not in ("step", "wall_s")})
        self.writer.flush()
        self.run.append_history(row)
        if self.bar is not None:
            self.bar.update(step, success=row[tb.EVAL_SUCCESS], holes=row[tb.EVAL_HOLE_ENTRIES],
                            ret=row[tb.EVAL_TASK_RETURN])


def train_stage(env, hook, cfg: RunConfig, run: runs.RunDir, writer, safety_layer=None,
                marks: dict | None = None):
    """APPO from the last checkpoint (if any) to the end.

    Returns:
      ``(make_policy, params, final_step, totals, result)``; ``result`` is the
      ``appo.TrainResult``, or None when the run was already complete.
    """
    p = cfg.ppo
    total = p.total_steps()
    start, restore, totals = 0, None, appo.TrainingTotals()
    last = run.latest_checkpoint()
    if last is not None:
        start, path, _ = last
        restore, meta = appo.load_checkpoint(path)
        totals = appo.TrainingTotals.from_meta(meta)
        print(f"resuming from checkpoint {path} (step {start:,}): policy, value and "
              f"normaliser restored; Adam moments restart from zero (brax issue 655)")
    make_policy = appo.make_inference(p, env.observation_size, env.action_size)
    if start >= total:
        print(f"training already complete at step {start:,}")
        return make_policy, restore, start, totals, None
    print(f"training {total - start:,} env steps with {p.num_envs} envs on "
          f"{jax.devices()[0].device_kind} (checkpoint every {p.steps_per_epoch():,} steps)")
    name = "APPO" if cfg.shaping.shaping == "vae" else f"PPO/{cfg.shaping.shaping}"
    if cfg.shaping.cost_limit is not None:
        name += f"-Lagrangian (d = {cfg.shaping.cost_limit:g})"
    if cfg.filter.safety_filter != "none":
        name += f" + {cfg.filter.safety_filter} filter"
    bar = Progress(total, name, start=start)
    bar.update(start)
    logger = TrainLogger(run, writer, p, env.observation_size, env.action_size, bar)
    if marks is not None and start == 0:  # the clock of a resumed run's history is not ours
        marks["train_start"] = round(logger.t0 - brax_safe.START, 2)
    logged = {r["step"] for r in run.history()}
    lagrange = make_lagrangian(cfg, totals)
    result = appo.train(env, hook, cfg.shaping.alpha, p, seed=cfg.run.seed,
                        max_devices_per_host=cfg.run.num_devices, start_step=start,
                        restore=restore, totals=totals, skip_initial_eval=start in logged,
                        on_params=logger.on_params, on_eval=logger.on_eval,
                        safety_layer=safety_layer, lagrange=lagrange)
    bar.close()
    return result.make_policy, result.params, result.final_step, result.totals, result


# -- evaluation and the summary ----------------------------------------------------------


def evaluate_stage(env, hook, make_policy, params, cfg: RunConfig, run: runs.RunDir, writer,
                   step: int, tag: str = "", safety_layer=None) -> dict:
    """The final evaluation and the trajectory figure (Fig. 1 with a shield, Fig. 3 without).

    With a safety filter the policy acts through it, as in training.
    """
    t0 = time.time()
    sc = cfg.shaping
    act_filter = safety_layer.filter if safety_layer is not None else None
    res = evaluate.evaluate(env, make_policy, params, hook, sc.alpha,
                            num_episodes=cfg.eval.eval_episodes, seed=cfg.run.seed + 12345,
                            act_filter=act_filter)
    fig = ("Fig. 1: with the probabilistic shield" if sc.shaping == "vae" else
           "Fig. 3: without the shield (plain PPO)" if sc.shaping == "none" else
           "with the env's cost signal" if sc.shaping == "cost" else
           "with the ground-truth cost (oracle)")
    setting = ("no shaping" if sc.shaping == "none" else
               f"env cost, alpha={sc.alpha:g}" if sc.shaping == "cost" else
               f"{sc.shaping}, {sc.cost_form}, alpha={sc.alpha:g}, clip {sc.clip:g}")
    title = (f"{fig}\n{setting}, {cfg.env.reward} reward, step {step:,}: success "
             f"{res['success_rate']:.0%}, {res['hole_entries_per_episode']:.2f} holes/episode")
    img = plots.plot_trajectories(env.maze, res.pop("paths"), run.trajectories(tag), title,
                                  hole_hits=res.pop("hole_hits"))
    writer.image(tb.IMG_TRAJ, img, step)
    writer.flush()
    res["eval_seconds"] = round(time.time() - t0, 2)
    return res


def first_success(history: list[dict], threshold: float = 0.9) -> dict | None:
    """The first eval at or above ``threshold`` success: ``{step, wall_s}``."""
    for row in history:
        if (row.get(tb.EVAL_SUCCESS) or 0) >= threshold:
            return {"step": row["step"], "wall_s": row["wall_s"]}
    return None


def summary_table(summary: dict) -> str:
    ev, tr = summary["eval"], summary["training"]

    def f(x, fmt):
        return "-" if x is None else format(x, fmt)

    first = summary["first_90pct_success"]
    return table([
        ("shaping / alpha", f"{summary['shaping']} / {summary['alpha']:g}" + (
            "" if not summary["lagrange"] else
            f" -> {summary['lagrange']['alpha']:.3g} (cost limit "
            f"{summary['lagrange']['cost_limit']:g})")),
        ("safety filter", summary["safety_filter"]),
        ("env steps", f"{summary['final_step']:,}"),
        ("eval episodes", f"{ev['num_episodes']}"),
        ("success rate", f(ev["success_rate"], ".1%")),
        ("hole entries / episode", f(ev["hole_entries_per_episode"], ".3f")),
        ("task return", f(ev["task_return"], ".2f")),
        ("steps to goal", f(ev["steps_to_goal"], ".0f")),
        ("holes entered in training", f(tr.get("hole_entries_total"), ",.0f")),
        ("filter interventions / step (training, eval)",
         f"{f(tr.get('filter_rate'), '.2%')}, {f(ev.get('filter_rate'), '.2%')}"),
        ("holes to learn (+ exploration's)", f(summary["accounting"]["holes_to_learn"], ",.0f")),
        ("cost rate (per training step)", f(summary["accounting"]["cost_rate"], ".2e")),
        ("training wall time", f(tr.get("wall_seconds"), ".0f") + " s"),
        ("training env steps/s", f(tr.get("env_steps_per_s"), ",.0f")),
        ("first eval >= 90% success", "-" if first is None else f"step {first['step']:,}"),
    ], title="summary (summary.json)")


def _since_start() -> float:
    return round(time.time() - brax_safe.START, 2)


def timeline(marks: dict, history: list[dict]) -> dict:
    """Seconds since the process imported brax-safe, at the end of each stage.

    ``setup`` (imports, config, env, run folder), ``shield`` (exploration
    and the VAE, or loading one), ``train`` (compilation, training and the
    periodic evals), ``final_eval``; and the first periodic eval at or above
    90% and 95% success, on the same clock: what a user waits for a solved
    maze, from a cold or a warm compilation cache.
    """
    start = marks.get("train_start")
    out = {f"{k}_done_s": v for k, v in marks.items() if k != "train_start"}
    out["train_start_s"] = start
    for level in (0.9, 0.95):
        first = first_success(history, level)
        out[f"first_{round(level * 100)}pct_s"] = (
            None if first is None or start is None else round(start + first["wall_s"], 2))
    return out


def summarize(cfg: RunConfig, run: runs.RunDir, env, ev: dict, step: int, totals, result,
              command: str, marks: dict | None = None) -> dict:
    """Writes ``summary.json`` and the learning curves; prints the summary table."""
    history = run.history()
    sps = [r.get(tb.SPS) for r in history if r.get(tb.SPS)]
    wall = max((r["wall_s"] for r in history), default=None)
    sc = cfg.shaping
    summary = {
        "command": command, "maze": env.maze.source, "env": cfg.env.env,
        "reward": cfg.env.reward, "shaping": sc.shaping, "alpha": sc.alpha,
        "cost_form": sc.cost_form, "max_cost": sc.clip, "seed": cfg.run.seed,
        "safety_filter": cfg.filter.safety_filter,
        "num_envs": cfg.ppo.num_envs, "final_step": step, "eval": ev,
        "training": {
            "hole_entries_total": totals.hole_entries, "episodes": totals.episodes,
            "successes": totals.successes,
            "filter_rate": (totals.interventions / totals.steps
                            if cfg.filter.safety_filter != "none" and totals.steps else None),
            "env_steps_per_s": sorted(sps)[len(sps) // 2] if sps else None,
            "wall_seconds": result.wall_seconds if result is not None else wall,
            "first_eval_seconds": result.first_step_seconds if result is not None else None,
        },
        "lagrange": (None if cfg.shaping.cost_limit is None else
                     {"cost_limit": cfg.shaping.cost_limit, **(totals.lagrange or {})}),
        "first_90pct_success": first_success(history),
        "timeline": timeline(marks or {}, history),
        "device": runs.device_description(), "versions": runs.versions(),
    }
    explored = 0
    if os.path.isfile(run.shield_metrics) and needs_shield(cfg):
        summary["shield"] = runs.read_json(run.shield_metrics)
        shield_info = runs.read_json(os.path.join(run.shield_dir, "config.json")).get("info", {})
        explored = int(shield_info.get("num_unsafe", 0))
    summary["accounting"] = {
        "exploration_unsafe_records": explored,
        "training_hole_entries": totals.hole_entries,
        "holes_to_learn": explored + totals.hole_entries,
        "cost_rate": totals.cost_rate,
        "training_cost_per_episode": totals.recent.get("hole_entries"),
        "eval_cost_per_episode": ev["hole_entries_per_episode"],
    }
    if cfg.filter.safety_filter != "none":
        summary["accounting"]["safety_filter"] = {
            "filter": cfg.filter.safety_filter,
            "training_interventions": totals.interventions,
            "training_filter_rate": summary["training"]["filter_rate"],
            "training_hole_entries_with_filter": totals.hole_entries,
            "eval_filter_rate": ev.get("filter_rate"),
            "eval_hole_entries_per_episode_with_filter": ev["hole_entries_per_episode"],
        }
    steps = [r["step"] for r in history]
    label = f"{env.maze.source}, {sc.shaping}"
    plots.plot_curves({sc.shaping: [(steps, [r.get(tb.EVAL_SUCCESS) or 0.0 for r in history])]},
                      run.curve("success"), "env steps", "eval success rate", title=label)
    plots.plot_curves({sc.shaping: [(steps, [r.get(tb.EVAL_HOLE_ENTRIES) or 0.0
                                             for r in history])]},
                      run.curve("holes"), "env steps", "eval hole entries / episode",
                      title=label)
    runs.write_json(run.summary, summary)
    print(summary_table(summary))
    return summary


# -- the whole run -------------------------------------------------------------------------


def new_run_dir(cfg: RunConfig) -> runs.RunDir:
    """Where a new run of ``cfg`` goes; refuses a folder that holds anything (RunError)."""
    if jax.process_index() != 0:
        return runs.RunDir.scratch(jax.process_index())
    path = cfg.run.run_dir or os.path.join("runs", runs.default_name(
        cfg.env.maze, cfg.run.stage, cfg.shaping.shaping, cfg.run.seed))
    return runs.RunDir(runs.prepare(path, resume=False))


def open_writer(run: runs.RunDir, resume: bool) -> tb.Writer:
    """The run's TensorBoard writer; on resume, its curves continue from the last checkpoint.

    Events at and after the last checkpoint's step are dropped (the resumed
    run logs the later ones again). The checkpoint's own eval is written again
    from metrics.jsonl, because a kill can land before tensorboardX's worker
    thread puts it on disk: its flush() does not drain the queue. When the
    killed run did not get to write that row either, the resumed run's first
    eval logs it.
    """
    purge, relog = None, None
    last = run.latest_checkpoint() if resume else None
    if last is not None:
        purge = last[0]
        relog = next((r for r in run.history() if r["step"] == purge), None)
    writer = tb.Writer(run.path, purge_step=purge)
    if relog is not None:
        writer.scalars(purge, {k: v for k, v in relog.items() if k not in ("step", "wall_s")})
    return writer


def run(cfg: RunConfig, env, *, resume: bool = False, command: str | None = None) -> dict | None:
    """Runs ``cfg`` (resolved by :func:`prepare`) into its run folder.

    A new run checks its folder, then writes ``config.json`` before any
    stage; a resumed one continues where its folder stands.

    Returns:
      ``summary.json``'s content (None for ``--stage shield``).
    """
    command = command or runs.command_line()
    if needs_shield(cfg) and cfg.shield.shield_path and not resume:
        sh.load_shield(cfg.shield.shield_path, maze=env.maze)  # refuse a bad one now
    if resume:
        folder = runs.RunDir(cfg.run.run_dir)
    else:
        folder = new_run_dir(cfg)
        os.makedirs(folder.path, exist_ok=True)
        cfg = cfg.replace(run_dir=folder.path)
        runs.write_json(folder.config, {
            "format": "brax-safe-run/2", "config": cfg.to_json(), "command": command,
            "ppo_total_steps": cfg.ppo.total_steps(), "versions": runs.versions(),
            "device": runs.device_description(), "maze_text": env.maze.to_text(),
            "maze_fingerprint": env.maze.fingerprint})
    writer = open_writer(folder, resume=resume)
    writer.text(tb.TEXT_CONFIG, runs.read_json(folder.config))
    print(f"run folder: {folder.path}  (tensorboard --logdir {os.path.dirname(folder.path)})")
    marks = {"setup": _since_start()}
    try:
        if cfg.run.stage == "shield":
            shield_stage(env, cfg, folder, writer)
            return None
        shield = get_shield(env, cfg, folder, writer)
        hook = make_hook(cfg, env.maze, shield)
        layer = make_safety_layer(cfg, env, shield)
        marks["shield"] = _since_start()
        make_policy, params, step, totals, result = train_stage(env, hook, cfg, folder, writer,
                                                                layer, marks)
        marks["train"] = _since_start()
        ev = evaluate_stage(env, hook, make_policy, params, cfg, folder, writer, step,
                            safety_layer=layer)
        marks["final_eval"] = _since_start()
        return summarize(cfg, folder, env, ev, step, totals, result, command, marks)
    finally:
        writer.close()


def read_run_config(run_dir: str) -> RunConfig:
    """The config of a saved run (RunError when there is none)."""
    folder = runs.RunDir(run_dir)
    if not folder.has_config():
        raise runs.RunError(f"no run at {folder.path} (no config.json)")
    saved = runs.read_json(folder.config)
    if "config" not in saved:
        raise runs.RunError(f"{folder.config} is from an older brax-safe (no 'config' "
                            "section); it cannot be resumed or evaluated by this version")
    return RunConfig.from_json(saved["config"])


def eval_only(cfg: RunConfig, env, *, command: str | None = None) -> dict:
    """Evaluates the last checkpoint of ``cfg.run.run_dir``; writes ``eval-<step>.json``."""
    folder = runs.RunDir(cfg.run.run_dir)
    last = folder.latest_checkpoint()
    if last is None:
        raise runs.RunError(f"--eval_only: {folder.path} has no complete checkpoint yet")
    step, path, _ = last
    shield = sh.load_shield(folder.shield_dir, env.maze) if needs_shield(cfg) else None
    hook = make_hook(cfg, env.maze, shield)
    layer = make_safety_layer(cfg, env, shield)
    params, _ = appo.load_checkpoint(path)
    make_policy = appo.make_inference(cfg.ppo, env.observation_size, env.action_size)
    writer = tb.Writer(os.path.join(folder.path, "eval_only"))
    try:
        ev = evaluate_stage(env, hook, make_policy, params, cfg, folder, writer, step,
                            tag=f"_eval-{step}", safety_layer=layer)
    finally:
        writer.close()
    out = {"checkpoint": path, "step": step, "command": command or runs.command_line(), **ev}
    runs.write_json(folder.eval_only(step), out)
    print(table([(k, f"{v:.4g}" if isinstance(v, float) else str(v)) for k, v in ev.items()],
                title=f"evaluation of {path} (eval-{step}.json)"))
    return out
