"""The safety layers of a run, built in one place from its config.

``build_env(cfg)`` makes the env itself; ``build(cfg, env, shield, online) -> Layers`` is
what every caller uses (``pipeline.run``,
``pipeline.eval_only``, the benchmark): the cost hook of Eq. (13), the safety filter, the
online shield, the training starts' curriculum, the env they act on and the evaluator that
runs episodes through them.
Nothing patches the record afterwards: each layer is made with what it needs.
"""

from __future__ import annotations

import dataclasses
import math
import os

import brax.envs
import jax
import numpy as np

import envs
from brax_safe import (
    appo,
    curriculum,
    evaluate,
    explore,
    online_shield,
    runs,
    safety_filter,
    shaping,
)
from brax_safe.config import ConfigError, RunConfig
from brax_safe.wrappers import make_wrap_env_fn
from envs.maze import MazeError


@dataclasses.dataclass(frozen=True)
class Layers:
    """What a run's policy acts through.

    Attributes:
      env: the env it trains and is evaluated on (its progress reward routed round the
        filter's unsafe set with ``--reward_around_filter``).
      hook: Eq. (13)'s cost hook (``brax_safe.shaping``).
      alpha: Eq. (13)'s alpha (the start value under ``--cost_limit``).
      filter: the safety filter, or None.
      online: the online shield (``--shield online``), or None.
      start_curriculum: the training starts' reverse curriculum (``--start_curriculum``,
        ``brax_safe.curriculum``), or None.
      online_state: the online shield's state training starts from (a new run's, or the
        checkpoint's), or None.
    """

    env: object
    hook: shaping.Hook
    alpha: float
    filter: safety_filter.SafetyFilter | None
    online: object | None
    start_curriculum: curriculum.StartCurriculum | None = None
    online_state: online_shield.OnlineState | None = None

    def wrap_env_fn(self, lagrange=None, stagger: bool = False):
        """``ppo.train``'s ``wrap_env_fn`` for these layers (``brax_safe.wrappers``): the
        online shield's wrapper starts from :attr:`online_state`; ``lagrange`` is
        ``appo.lagrange_layer``'s, or None."""
        return make_wrap_env_fn(self.hook, self.alpha, self.filter, lagrange, self.online,
                                self.start_curriculum, stagger, self.online_state)

    def carried(self) -> appo.Carried:
        """Where training's carried state starts (``appo.train``'s ``carried``)."""
        return appo.Carried(self.online_state, None if self.start_curriculum is None
                            else self.start_curriculum.first_reach)

    def evaluator(self, make_policy, num_episodes: int, deterministic: bool,
                  filtered: bool = True, record: int = 8,
                  steps_per_loop: int = 1) -> evaluate.Evaluator:
        """An evaluator of ``num_episodes`` episodes through the hook, the filter (unless
        ``filtered`` is False) and the shield; ``record`` episodes' paths come back."""
        act_filter = self.filter.filter if self.filter is not None and filtered else None
        return evaluate.Evaluator(self.env, make_policy, self.hook, self.alpha, num_episodes,
                                  act_filter=act_filter, deterministic=deterministic,
                                  online=self.online, record=record,
                                  steps_per_loop=steps_per_loop)

    def evaluator_for(self, cfg: RunConfig, num_episodes: int, filtered: bool = True,
                      record: int = 8) -> evaluate.Evaluator:
        """:meth:`evaluator` with ``cfg``'s policy network and eval policy."""
        make_policy = appo.make_inference(cfg.ppo, self.env.observation_size,
                                          self.env.action_size)
        return self.evaluator(make_policy, num_episodes, cfg.ppo.deterministic_eval,
                              filtered, record)


def build_env(cfg: RunConfig):
    """The env of ``cfg`` through Brax's registry, so every registered variant trains.

    Raises:
      ConfigError: an unknown env name or settings the env refuses.
      MazeError: a bad maze.
    """
    name = cfg.env.env
    if name not in envs.ENV_NAMES:
        raise ConfigError(f"--env: unknown env {name!r}; use one of {', '.join(envs.ENV_NAMES)}")
    kw = {"hole_radius": cfg.env.hole_radius, "reward": cfg.env.reward, "timestep":
          cfg.env.timestep, "turn_servo": cfg.env.turn_servo,
          "episode_length": cfg.ppo.episode_length}
    if cfg.env.maze is not None:
        kw["maze"] = cfg.env.maze
    try:
        return brax.envs.get_environment(name, **kw)
    except MazeError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None


def build(cfg: RunConfig, env, shield=None, online=None, online_state=None) -> Layers:
    """The layers of ``cfg`` for ``env``: its hook from ``shield`` (or from ``online``'s
    state, which starts at ``online_state``; by default a new run's with an empty D), its
    filter (the same), and the env with the reward ``cfg`` asks for.

    Raises:
      safety_filter.FilterError: the env lacks the robot model the filter reads.
    """
    hook = shaping.from_config(cfg.shaping, env.maze, shield, online)
    layer = safety_filter.from_config(cfg.filter, env, shield, online)
    starts = None
    mode = curriculum.resolve(cfg.env.start_curriculum, env.maze, cfg.ppo.num_envs)
    if mode != "off":
        starts = curriculum.StartCurriculum.for_maze(
            env.maze, window=curriculum.window_for(cfg.ppo.num_envs), spread=mode == "spread")
    return Layers(env=reward_around_filter(env, layer, cfg), hook=hook,
                  alpha=cfg.shaping.alpha, filter=layer, online=online,
                  start_curriculum=starts,
                  online_state=(None if online is None else online.template
                                if online_state is None else online_state))


def route_check(lay: Layers, online_state=None) -> tuple[dict, np.ndarray] | None:
    """Whether the safety filter leaves a way from the start to the goal
    (``envs.geodesic.route_check``: ``summary.json``'s ``route``), and the nodes it blocks;
    None without a filter.

    A robot's centre can only be where the filter's clearance field keeps the filter's
    clearance from U. With ``--shield online`` U is the online shield's, from its state
    (``online_state``; by default the one training starts from, ``lay.online_state``).
    """
    if lay.filter is None:
        return None
    values = lay.filter.field.grid.values
    if lay.filter.online is not None:  # the vae filter over the online shield's U: the
        # field the filter reads from the state (an unfitted shield's U: its seen falls)
        state = lay.online_state if online_state is None else online_state
        values = np.asarray(state.values)
    from envs import geodesic

    blocked = values < lay.filter.clearance
    return geodesic.route_check(lay.env.maze, blocked, lay.filter.field.grid.resolution), blocked


def reward_around_filter(env, layer, cfg: RunConfig):
    """With a safety filter, the geodesic progress reward measured around the filter's
    unsafe set U (``envs.geodesic.route_around``; ``--reward_around_filter``, by default
    only on the online shield's long routes: :func:`reward_around`), so that the
    reward never leads the
    policy into the set the filter stops it at; ``env`` itself without a filter, with the
    straight-line reward, or where the detour leaves no way from the start to the goal.

    Why (results/mazes/README.md): with holes counted as floor, the shortest path
    through a gap between two holes, or past a hole beside a wall, runs through a hole,
    so the policy drives to the hole's edge and the filter holds it there. With ``--shield
    online`` U grows as robots fall, and the training steps' reward is measured around
    the U of the shield's state, made again with each of its fields
    (``OnlineShield.route_values``); this env keeps its own field, the evals' reward.
    """
    if not reward_around(cfg, env.maze):
        return env
    if layer is None or getattr(env, "reward_kind", None) != "geodesic":
        if cfg.env.reward_around_filter is None:  # the default asks nothing of this run
            return env
        print("reward: --reward_around_filter needs a safety filter and --reward "
              "geodesic; the progress reward is unchanged")
        return env
    if layer.online is not None and layer.online.routed:
        return env.with_distance_field(env.maze.distance_field(),
                                       route="around the online shield's U, made anew with it")
    field = layer.field
    blocked = field.grid.values < route_width(env, cfg.filter)
    from envs import geodesic

    around = geodesic.route_around(env.maze, blocked, field.grid.resolution)
    if around is None:
        print("reward: the filter's unsafe set leaves no way from the start to the goal; "
              "the progress reward keeps its way through the holes")
        return env
    return env.with_distance_field(around, route="around the filter's unsafe set")


# -- the reward's route round U, and the online shield that carries it --------------------


#: m/s: the speed at which the reward's route around the filter's unsafe set can be driven
#: (half the trained robot's cruising speed, ``Maze.default_episode_length``'s 0.5 m/s).
PASS_SPEED = 0.25


def reward_around(cfg, maze) -> bool:
    """Whether the progress reward goes round the filter's unsafe set
    (``--reward_around_filter``; ``cfg`` a ``RunConfig``): as given; by default on with
    ``--shield online`` where ``--start_curriculum auto`` draws the starts
    (``curriculum.resolve``): the long routes and a fleet (docs/method.md); off elsewhere."""
    if cfg.env.reward_around_filter is not None:
        return bool(cfg.env.reward_around_filter)
    return (cfg.shield.shield == "online"
            and curriculum.resolve("auto", maze, cfg.ppo.num_envs or 1) != "off")


def route_width(env, f) -> float:
    """How far from U the progress reward's route keeps (``--reward_around_filter``): a
    passage counts where the robot can cross it at :data:`PASS_SPEED` and still stop clear
    of U, its centre the filter's clearance (:attr:`SafetyFilter.clearance`) plus that
    stop from U."""
    model = safety_filter.PointModel.from_mj_model(env.mj_model)
    return (f.filter_margin + safety_filter.RESOLUTION / math.sqrt(2.0)
            + float(model.worst_stop(np.float32(PASS_SPEED))))


def build_online(env, cfg, shield) -> online_shield.OnlineShield:
    """The ``OnlineShield`` of ``cfg`` (a ``RunConfig``) over ``shield`` (no run folder: the
    benchmark's; :func:`make_online` gives a run's with its starting state)."""
    p, sc = cfg.ppo, cfg.shield
    online = online_shield.OnlineShield(
        shield=shield, capacity=sc.shield_reservoir,
        refit_every=sc.shield_refit_every * p.steps_per_iteration // p.num_envs,
        refit_steps=sc.shield_refit_steps, idle_steps=sc.shield_refit_idle_steps,
        batch_size=sc.shield_refit_batch,
        learning_rate=sc.shield_refit_lr,
        threshold=(cfg.filter.filter_threshold if cfg.filter.safety_filter == "vae" else None),
        seed=cfg.run.seed, refit_idle=sc.shield_refit_idle, support=cfg.filter.filter_support,
        route_width=_route_width(env, cfg), fall_radius=cfg.filter.filter_fall_radius)
    return online


def make_online(env, cfg, run: runs.RunDir, shield, restored=None):
    """The run's ``OnlineShield`` (``cfg`` a ``RunConfig``) and the state training starts
    from: the ``restored`` checkpoint's (``appo.Restored``) D and VAE (a resume), else
    the starting shield and the exploration's D; ``(None, None)`` without ``--shield
    online`` or without a use for a shield (``--shaping none``).

    Raises:
      runs.RunError: the saved state does not fit this config.
    """
    if cfg.shield.shield != "online" or shield is None:
        return None, None
    online = build_online(env, cfg, shield)
    if restored is not None:
        try:
            return online, _on_host(online.from_leaves(restored.online_leaves,
                                                       run.online_state(restored.step)))
        except online_shield.OnlineError as e:
            raise runs.RunError(str(e)) from None
    data = (explore.Exploration.load(run.exploration) if os.path.isfile(run.exploration)
            else None)
    if data is not None:
        return online, _on_host(online.initial_state(data.xy, data.unsafe))
    return online, online.template


def _on_host(state):
    """``state`` with numpy leaves: the layout of every state the host keeps."""
    return jax.tree_util.tree_map(np.asarray, state)


def _route_width(env, cfg) -> float | None:
    """``OnlineShield.route_width`` of ``cfg``: with ``--reward_around_filter``
    (:func:`reward_around`), the vae filter and the geodesic reward, :func:`route_width`;
    else None."""
    if not (cfg.filter.safety_filter == "vae" and getattr(env, "reward_kind", None) == "geodesic"
            and reward_around(cfg, env.maze)):
        return None
    return route_width(env, cfg.filter)
