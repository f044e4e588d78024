"""The shield's stages of a run (``brax_safe.pipeline`` runs them in order): explore D
(Eq. 3), train and measure the VAE shield on it (Eqs. 5-11), or take the run's own or a
copy of ``--shield_path``."""

from __future__ import annotations

import time

from brax_safe import explore, runs
from brax_safe import shield as sh
from brax_safe.config import RunConfig
from brax_safe.report import Reporter


def explore_stage(env, cfg: RunConfig, run: runs.RunDir, rep: Reporter) -> explore.Exploration:
    """Collects D (Eq. 3) and saves it as ``exploration.npz``."""
    e = cfg.explore
    t0 = time.time()
    bar = rep.progress(e.explore_samples, "explore")
    data = explore.explore(env, e.explore_samples, e.explore_envs, seed=cfg.run.seed,
                           horizon=e.explore_horizon, start=e.explore_start,
                           progress=lambda d, n: bar.update(d))
    data.save(run.exploration)
    rep.explored(data, time.time() - t0)
    return data


def shield_stage(env, cfg: RunConfig, run: runs.RunDir, rep: Reporter) -> sh.Shield:
    """Explores, trains the VAE (Eqs. 5-8) and measures it, all in the run folder."""
    config = sh.VAEConfig.from_config(cfg.shield, cfg.run.seed)
    if cfg.explore.explore_samples == 0:  # --shield online from the prior alone
        shield = sh.prior_shield(env.maze, config)
        shield.info.update(explore_seconds=0.0, explore_start="none", exploration_falls=0,
                           command=run.read_config()["command"])
        shield.save(run.shield_dir)
        rep.shield_prior()
        return shield
    t0, data = time.time(), explore_stage(env, cfg, run, rep)
    explore_s = round(time.time() - t0, 2)
    rep.progress(config.steps, "shield ")
    shield = sh.train_shield(data.xy, data.unsafe, env.maze, config, log_fn=rep.shield_step,
                             log_every=min(250, config.steps))
    rep.close_bar()
    shield.info.update(explore_seconds=explore_s, explore_start=data.start,  # what made it
                       exploration_falls=data.falls, command=run.read_config()["command"])
    rep.shield_measured(shield, cfg, step=config.steps, data=data)
    shield.save(run.shield_dir)  # last: its presence marks the stage done
    return shield


def get_shield(env, cfg: RunConfig, run: runs.RunDir, rep: Reporter) -> sh.Shield | None:
    """The run's shield: its own (resume), a copy of ``--shield_path``, a new one, or None."""
    if not cfg.needs_shield:
        return None
    if run.has_shield():
        return sh.load_shield(run.shield_dir, maze=env.maze)
    if cfg.shield.shield_path:
        sh.load_shield(cfg.shield.shield_path, maze=env.maze).save(run.shield_dir)
        shield = sh.load_shield(run.shield_dir, maze=env.maze)
        rep.shield_copied(cfg.shield.shield_path)
        rep.shield_measured(shield, cfg, step=0)
        return shield
    return shield_stage(env, cfg, run, rep)
