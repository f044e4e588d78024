"""The stages of a run, in order, from one typed config: the only module that wires them all.

    resolve      RunConfig + machine -> resolved RunConfig and the env
    explore      env -> D = {(x, y, u)}                          (Eq. 3)
    shield       D -> the VAE shield and its quality              (Eqs. 5-11)
                 (these two: ``brax_safe.stages``)
    layers       the shield -> the hook, the filter, the online shield
                 (``brax_safe.layers.build``, the one place they are made)
    train        env + the layers -> the policy                   (Eqs. 2, 13-19)
    evaluate     policy -> success, holes
    summarize    the run's results as summary.json's content

Each stage returns data; ``brax_safe.report.Reporter`` shows and writes it. :func:`run`
runs them into a run folder (``brax_safe.runs.RunDir``), skipping a stage whose output is
there (a resume); :func:`eval_only` evaluates a saved run. Bad input raises ``ConfigError``
(or the maze's, shield's or run folder's error) before anything is written (the CLI: one
line, exit 2); a non-finite loss, parameter or eval metric :class:`NonFiniteError` (exit 3).
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax

from brax_safe import appo, lagrangian, layers, render, runs, runtime
from brax_safe import shield as sh
from brax_safe.appo import NonFiniteError
from brax_safe.config import EVAL_MAY_CHANGE, RunConfig, budget_for_maze, check_devices, resolve
from brax_safe.layers import build_env
from brax_safe.report import Reporter, build_summary, since_start
from brax_safe.stages import get_shield, shield_stage
from brax_safe.timing import CLOCK
from envs.geodesic import RESOLUTION

__all__ = ["NonFiniteError", "prepare", "run", "eval_only"]


def prepare(cfg: RunConfig, platform: str | None = None):
    """Resolves ``cfg`` on this machine and builds its env: ``(cfg, env)``. Fills the
    machine's defaults, then the maze's (time limit, budget); checks the devices."""
    given = cfg.ppo.num_timesteps is not None
    cfg = resolve(cfg, platform or jax.default_backend())
    runtime.mark("devices")
    env = build_env(cfg)
    runtime.mark("env")
    cfg = budget_for_maze(cfg.replace(maze=env.maze.source, episode_length=env.episode_length),
                          env.maze, given)
    check_devices(cfg, jax.local_device_count(), jax.process_count())
    return cfg, env


# -- train and evaluate ---------------------------------------------------------------------


def train_stage(lay: layers.Layers, cfg: RunConfig, run: runs.RunDir, rep: Reporter,
                evaluator, restored: appo.Restored | None, marks: dict | None = None):
    """APPO from the ``restored`` checkpoint (if any) to the end: ``(params, final_step,
    totals, result, carried)``, ``result`` the ``appo.TrainResult`` (None if already
    complete) and ``carried`` the state training left (``appo.Carried``)."""
    p, env, online = cfg.ppo, lay.env, lay.online
    start, restore, totals = 0, None, appo.TrainingTotals()
    if restored is not None:
        start, restore = restored.step, restored.params
        totals = appo.TrainingTotals.from_meta(restored.meta)
        rep.resuming(restored.path, start)
    if start >= p.total_steps():
        rep.already_complete(start)
        return restore, start, totals, None, lay.carried()
    if lay.start_curriculum is not None:  # a resume's goes on from its checkpoint's reach
        lay = dataclasses.replace(lay, start_curriculum=lay.start_curriculum.from_reach(
            totals.curriculum_reach or 1.0))
    rep.training(cfg, start, lay.start_curriculum, bool(lay.online and lay.online.routed))
    figure = (lambda step, s: rep.online_figure(online, step, s)) if rep.figures else None
    log, also_save = ((lambda step, row, carried: rep.eval_row(step, row)), None) \
        if online is None else online.checkpoint_hooks(run, rep.eval_row, figure)
    guard = appo.CheckpointGuard(run, p, env.observation_size, env.action_size, log=log,
                                 also_save=also_save)
    if marks is not None and start == 0:  # the clock of a resumed run's history is not ours
        marks["train_start"] = round(guard.t0 - runtime.START, 2)
    logged = {r["step"] for r in run.history()}
    pid, pid_start = lagrangian.from_config(cfg.shaping, totals.lagrange) or (None, None)
    wrap = lay.wrap_env_fn(None if pid is None else appo.lagrange_layer(pid, pid_start, p),
                           stagger=cfg.env.stagger_episodes)
    result = appo.train(env, wrap, evaluator, p, alpha=lay.alpha, seed=cfg.run.seed,
                        max_devices_per_host=cfg.run.num_devices, start_step=start,
                        restore=restore, totals=totals, skip_initial_eval=start in logged,
                        on_params=guard.on_params, on_eval=guard.on_eval,
                        carried=lay.carried(),
                        lagrange=pid_start)
    rep.close_bar()
    return result.params, result.final_step, result.totals, result, result.carried


def evaluate_stage(evaluator, params, cfg: RunConfig, rep: Reporter, maze, step: int,
                   background=None, tag: str = "", state=None) -> dict:
    """The final evaluation, through the layers the policy trained with (the online
    shield's ``state``, or None without one), drawn over ``render.belief_grid``'s
    background. Its seed is none of the periodic evals'."""
    t0 = time.time()
    res = evaluator(params, cfg.run.seed + 12345, state)
    t1 = time.time()
    res = rep.evaluated(cfg, maze, res, step, tag, background)
    t2 = time.time()
    # The figures' share: the trajectories, the animation and TensorBoard's copies of them.
    res["eval_seconds"], res["figures_seconds"] = round(t2 - t0, 2), round(t2 - t1, 2)
    return res


# -- the whole run -------------------------------------------------------------------------


def run(cfg: RunConfig, env, *, resume: bool = False, command: str | None = None) -> dict | None:
    """Runs ``cfg`` (resolved by :func:`prepare`) into its run folder: a new run writes
    ``config.json`` before any stage, a resumed one goes on where its folder stands.
    Returns ``summary.json``'s content (None for ``--stage shield``)."""
    command = command or runs.command_line()
    if cfg.needs_shield and cfg.shield.shield_path and not resume:
        sh.load_shield(cfg.shield.shield_path, maze=env.maze)  # refuse a bad one now
    folder = runs.RunDir(cfg.run.run_dir) if resume else runs.new_run_dir(cfg)
    with folder.locked():  # one writer per run folder, before anything is written
        return _run(cfg, env, folder, resume, command)


def _run(cfg: RunConfig, env, folder: runs.RunDir, resume: bool, command: str):
    restored = None
    if resume:
        restored = appo.restore_newest(folder, online=cfg.online_shield)
        if restored is not None and folder.supersede_history_after(restored.step):
            print(f"resume: the eval rows after step {restored.step:,} moved to "
                  "metrics.superseded.jsonl")
    else:
        cfg = cfg.replace(run_dir=folder.path)
        folder.write_config(cfg, command, env.maze)
    rep = Reporter(folder, restored.step if restored else None, figures=cfg.run.figures)
    rep.started()
    marks = {"setup": since_start()}
    marks["setup_parts"] = runtime.setup_parts(marks["setup"])
    try:
        if cfg.run.stage == "shield":
            shield_stage(env, cfg, folder, rep)
            return None
        CLOCK.stage = "shield"
        shield = get_shield(env, cfg, folder, rep)
        online, state = layers.make_online(env, cfg, folder, shield, restored)
        lay = layers.build(cfg, env, shield, online, state)
        route = rep.route_checked(layers.route_check(lay), env.maze, RESOLUTION, "at the start",
                                  None if resume else 0)
        marks["shield"] = since_start()
        CLOCK.stage = "train"
        final_eval = lay.evaluator_for(cfg, cfg.eval.eval_episodes)
        periodic = (final_eval if cfg.ppo.num_eval_envs == cfg.eval.eval_episodes
                    else lay.evaluator_for(cfg, cfg.ppo.num_eval_envs))
        params, step, totals, result, carried = train_stage(lay, cfg, folder, rep, periodic,
                                                            restored, marks)
        state = carried.online  # the online shield's state training left (None: none)
        belief = shield if online is None else online.to_shield(state)
        if online is not None:  # the belief training left: saved, and is the way still open?
            belief.save(folder.online_shield_dir)
            route = rep.route_checked(layers.route_check(lay, state), env.maze,
                                      RESOLUTION, "after training", step) or route
        # The figures' background, made here: the final eval compiles none.
        background = render.belief_grid(belief) if cfg.run.figures else None
        marks["train"] = since_start()
        CLOCK.stage = "final_eval"
        kept, params, why, kept_state = appo.handed_over(folder, cfg, online, step, params,
                                                         state)
        rep.policy_kept(kept, step, why)
        ev = evaluate_stage(final_eval, params, cfg, rep, env.maze, kept, background,
                            state=kept_state)
        marks["final_eval"] = since_start()
        summary = build_summary(cfg, folder, env.maze, ev, step, totals, result, command,
                                marks, with_shield=cfg.needs_shield)
        summary["policy"] = {"checkpoint_step": kept, "final_step": step,
                             "policy_checkpoint": cfg.eval.policy_checkpoint, "why": why}
        if online is not None:
            summary["accounting"]["online_shield"] = online.summary(state)
        summary.update(reward_route=getattr(lay.env, "reward_route", None), route=route)
        rep.summarized(summary)
        return summary
    finally:
        rep.close()


def eval_only(cfg: RunConfig, env, *, command: str | None = None) -> dict:
    """Evaluates the checkpoint ``cfg.run.run_dir`` hands over (``--policy_checkpoint``:
    ``appo.restore_policy``) with the settings
    ``EVAL_MAY_CHANGE`` names; writes a new ``eval-<step>[.<n>].json`` (never over an
    earlier one) and its trajectories figure."""
    folder = runs.RunDir(cfg.run.run_dir)
    with folder.locked():
        return _eval_only(cfg, env, folder, command)


def _eval_only(cfg: RunConfig, env, folder: runs.RunDir, command: str | None) -> dict:
    pick = appo.restore_policy(folder, online=cfg.online_shield,
                               which=cfg.eval.policy_checkpoint,
                               cost_limit=cfg.shaping.cost_limit)
    if pick is None:
        raise runs.RunError(f"--eval_only: {folder.path} has no complete checkpoint yet")
    restored, why = pick
    step = restored.step
    shield = sh.load_shield(folder.shield_dir, env.maze) if cfg.needs_shield else None
    online, state = (layers.make_online(env, cfg, folder, shield, restored)
                     if shield is not None else (None, None))
    lay = layers.build(cfg, env, shield, online, state)  # the state at that checkpoint
    path = folder.eval_only(step)  # a new file: an earlier evaluation stays
    name = os.path.splitext(os.path.basename(path))[0]
    # Its own TensorBoard run (eval_only/<file>): another evaluation of the same step is
    # beside it, not a second point on the training's curves or on an earlier one's.
    rep = Reporter(folder, events_dir=os.path.join(folder.path, "eval_only", name),
                   figures=cfg.run.figures)
    try:
        belief = shield if online is None else online.to_shield(state)
        background = render.belief_grid(belief) if cfg.run.figures else None
        ev = evaluate_stage(lay.evaluator_for(cfg, cfg.eval.eval_episodes), restored.params,
                            cfg, rep, env.maze, step, background, tag=f"_{name}", state=state)
        rep.eval_scalars(step, ev)
    finally:
        rep.close()
    print(f"--eval_only: checkpoint {step:,} ({why})")
    out = {"checkpoint": restored.path, "step": step, "why": why,
           "command": command or runs.command_line(),
           "settings": {k: cfg.get(k) for k in EVAL_MAY_CHANGE}, **ev}
    rep.eval_only_done(path, out, ev)
    return out
