"""APPO: Brax's PPO trained on the shaped reward of Eq. (13), with checkpoints and logs.

:func:`train` calls ``brax.training.agents.ppo.train.train`` unchanged, through its
extension points: ``wrap_env_fn`` (the safety layers, ``layers.Layers.wrap_env_fn``: r' =
r - alpha c(l_{t+1}) inside the jitted rollout, Algorithm 1's "Modified Reward"),
``policy_params_fn`` and ``progress_fn`` (:class:`EpochLoop`: the epoch's carried state,
our periodic eval in place of Brax's, ``run_evals=False``, and one row of our keys per
eval) and ``restore_params`` (resume). The loss is Brax's PPO loss, Eqs. (16)-(19) with
the clipped surrogate, its aux metrics also carrying the training episodes' sums
(``brax_safe.episode_sums``). The online shield's state and the curriculum's reach live in
Brax's carried env state, read between epochs by ``brax_adapter.carried_env_state``.
What a resume keeps (not Adam's moments, brax issue 655) and why: docs/method.md.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics
from brax.training.agents.ppo import checkpoint as ppo_ckpt
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo_train

from brax_safe import (
    brax_adapter,
    curriculum,
    episode_sums,
    evaluate,
    lagrangian,
    online_shield,
    runs,
)
from brax_safe import tensorboard as tb
from brax_safe.config import PPOConfig
from brax_safe.timing import CLOCK


class NonFiniteError(RuntimeError):
    """Training produced a NaN or an infinity: the run stops (exit 3)."""


class TrainingTotals:
    """Running totals of training, all envs: holes and interventions of every step,
    episode counts and successes of the episodes that ended."""

    def __init__(self, hole_entries: int = 0, episodes: int = 0, successes: int = 0,
                 steps: int = 0, interventions: int = 0, cost: float = 0.0,
                 memory_refusals: int = 0):
        self.hole_entries = int(hole_entries)
        self.episodes = int(episodes)
        self.successes = int(successes)
        self.steps = int(steps)  # training env steps so far
        self.interventions = int(interventions)  # safety-filter interventions in them
        self.cost = float(cost)  # the env's cost summed over every training step
        #: Approaches to a remembered fall the filter turned back (``filter_memory_onset``).
        self.memory_refusals = int(memory_refusals)
        self.recent: dict[str, float] = {}
        #: With --cost_limit: the multiplier's PID state at the last epoch's end.
        self.lagrange: dict[str, float] | None = None
        #: With --start_curriculum: its reach (cells) at the last epoch's end.
        self.curriculum_reach: float | None = None

    @classmethod
    def from_meta(cls, meta: dict) -> TrainingTotals:
        """The totals saved with a checkpoint (:meth:`as_meta`)."""
        totals = cls(round(meta.get("train_hole_entries", 0)), meta.get("train_episodes", 0),
                     round(meta.get("train_successes", 0)), round(meta.get("train_steps", 0)),
                     round(meta.get("train_interventions", 0)), meta.get("train_cost", 0.0),
                     round(meta.get("train_memory_refusals", 0)))
        totals.lagrange = meta.get("lagrange")
        totals.curriculum_reach = meta.get("curriculum_reach")
        return totals

    def as_meta(self) -> dict:
        meta = {"train_hole_entries": self.hole_entries, "train_episodes": self.episodes,
                "train_successes": self.successes, "train_steps": self.steps,
                "train_interventions": self.interventions, "train_cost": self.cost,
                "train_memory_refusals": self.memory_refusals}
        if self.lagrange is not None:
            meta["lagrange"] = dict(self.lagrange)
        if self.curriculum_reach is not None:
            meta["curriculum_reach"] = self.curriculum_reach
        return meta

    def add_epoch(self, sums: dict, env_steps: int) -> None:
        """Adds one eval interval's sums (``env_steps`` training steps).

        The hole and intervention totals count every step, episodes still
        running included; ``recent`` keeps the interval's per-episode means
        over the episodes that ended, and its filter rate per env step.
        Counts are whole numbers: Brax hands them over as float32 means, which
        the scale back to sums leaves a rounding error away from an integer.
        """
        n = sums["episodes"]
        self.episodes += int(round(n))
        self.hole_entries += int(round(sums["hole_entries_steps"]))
        self.successes += int(round(sums["success"]))
        self.steps += int(env_steps)
        self.interventions += int(round(sums["filter_intervened_steps"]))
        self.memory_refusals += int(round(sums["filter_memory_onset_steps"]))
        self.cost += sums["cost_steps"]
        self.recent = ({k: sums[k] / n for k in ("hole_entries", "success", "task_reward")}
                       if n > 0 else {})
        self.recent["filter_rate"] = sums["filter_intervened_steps"] / max(env_steps, 1)

    @property
    def cost_rate(self) -> float | None:
        """Safety Gym's cost rate rho_c: the cost per env step over all of training."""
        return self.cost / self.steps if self.steps else None


# -- checkpoints ---------------------------------------------------------------------


def save_checkpoint(run: runs.RunDir, step: int, params, cfg: PPOConfig, obs_size: int,
                    action_size: int) -> str:
    """Writes Brax's PPO checkpoint of ``step`` into the run (not yet complete).

    It counts once ``run.mark_complete(step, ...)`` has written its marker.
    """
    config = ppo_ckpt.network_config(observation_size=obs_size, action_size=action_size,
                                     normalize_observations=cfg.normalize_observations,
                                     network_factory=cfg.network_factory())
    ppo_ckpt.save(run.checkpoints_dir, step, params, config)
    return run.checkpoint_path(step)


def load_checkpoint(path: str):
    """``(params, meta)`` of one complete checkpoint; params = (normaliser, policy, value)."""
    import os

    path = os.path.abspath(path)  # Orbax refuses relative paths
    params = ppo_ckpt.load(path)
    return tuple(params), runs.read_json(os.path.join(path, runs.CHECKPOINT_META))


@dataclasses.dataclass(frozen=True)
class Restored:
    """The checkpoint a resume starts from: its step, path, ``(normaliser, policy, value)``
    params, its marker's content (the training totals) and, with ``--shield online``, the
    online shield's state saved with it (numpy leaves, in ``OnlineShield.save``'s order)."""

    step: int
    path: str
    params: tuple
    meta: dict
    online_leaves: list | dict | None = None


def _load(run: runs.RunDir, step: int, path: str, online: bool) -> Restored:
    """The checkpoint at ``step``; raises whatever Orbax, JSON or numpy raise on damage."""
    import logging
    import warnings

    absl = logging.getLogger("absl")  # Orbax's warnings about the damage: ours says it
    level = absl.level
    absl.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            params, meta = load_checkpoint(path)
        leaves = None
        if online:
            leaves = online_shield.read_state(run.online_state(step))
    finally:
        absl.setLevel(level)
    return Restored(step, path, params, meta, leaves)


def restore_policy(run: runs.RunDir, online: bool, which: str = "best",
                   cost_limit: float | None = None,
                   say: Callable[[str], None] = print) -> tuple[Restored, str] | None:
    """The checkpoint a run hands over, ``(restored, why)``: with ``which="best"`` the one
    ``runs.kept_step`` picks from the eval history, else (or where that one does not read
    back, or no checkpoint has an eval row) the newest that reads back; None where there
    is no checkpoint.

    Raises:
      runs.RunError: there are checkpoints and none reads back.
    """
    if which == "best":
        pick = runs.kept_step(run.history(), [s for s, _ in run.checkpoints()], cost_limit)
        if pick is not None:
            try:
                return _load(run, pick[0], run.checkpoint_path(pick[0]), online), pick[1]
            except Exception as e:  # noqa: BLE001  (as restore_newest's)
                say(f"checkpoint {pick[0]:,} ({pick[1]}) does not read back "
                    f"({runs.reason(e)}); the newest instead")
    restored = restore_newest(run, online, set_aside=False, say=say)
    return None if restored is None else (restored, "the newest")


def handed_over(run: runs.RunDir, cfg, online, step: int, params, state=None):
    """The policy a run hands over after training, ``(step, params, why, online state)``:
    ``--policy_checkpoint best``'s pick (:func:`restore_policy`) where it is an earlier
    checkpoint, with its online shield's state; else training's last parameters and
    ``state``, the online shield's state training left."""
    pick = (restore_policy(run, online=cfg.online_shield, cost_limit=cfg.shaping.cost_limit)
            if cfg.eval.policy_checkpoint == "best" else None)
    if pick is None or pick[0].step == step:
        return step, params, "the newest" if pick is None else pick[1], state
    restored, why = pick
    state = (online.from_leaves(restored.online_leaves, run.online_state(restored.step))
             if online is not None else None)
    return restored.step, restored.params, why, state


def restore_newest(run: runs.RunDir, online: bool, set_aside: bool = True,
                   say: Callable[[str], None] = print) -> Restored | None:
    """The newest complete checkpoint that reads back, or None where there is none.

    A checkpoint that does not read back (a damaged file, its online shield missing) is
    named in one line; with ``set_aside`` (a resume, not ``--eval_only``) it and every
    other newer unreadable one are renamed ``<step>.unreadable`` once a good one is found,
    so that they are never a resume point again. Nothing is renamed when none reads back.

    Raises:
      runs.RunError: there are checkpoints and none reads back.
    """
    import os

    ckpts, bad = run.checkpoints(), []
    for step, path in reversed(ckpts):
        try:
            restored = _load(run, step, path, online)
        except Exception as e:  # Orbax's, JSON's and numpy's errors on a damaged file vary
            say(f"resume: checkpoint {step:,} does not read back ({runs.reason(e)}); "
                "trying the one before")
            bad.append(step)
            continue
        if set_aside:
            for b in bad:
                say(f"resume: checkpoint {b:,} set aside as "
                    f"{os.path.basename(run.set_aside(b))}")
        return restored
    if ckpts:
        raise runs.RunError(f"{run.path}: none of its {len(ckpts)} checkpoints reads back; "
                            "nothing was changed")
    return None


def make_inference(cfg: PPOConfig, obs_size: int, action_size: int):
    """``make_policy(params, deterministic)`` for this config's networks."""
    normalize = (running_statistics.normalize if cfg.normalize_observations
                 else (lambda x, y: x))
    network = cfg.network_factory()(obs_size, action_size,
                                    preprocess_observations_fn=normalize)
    return ppo_networks.make_inference_fn(network)


# -- training ------------------------------------------------------------------------


def online_state_of(env_state) -> online_shield.OnlineState:
    """The online shield's state in Brax's (pmapped) env state: device 0's copy, which the
    gathered records keep equal to every other device's."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[0]),
                                  env_state.info[online_shield.KEY])


@dataclasses.dataclass(frozen=True)
class Carried:
    """What training carries from epoch to epoch besides the parameters, read out of Brax's
    env state after each epoch: the online shield's state and the start curriculum's reach
    (cells). None: not carried (no online shield, no curriculum)."""

    online: online_shield.OnlineState | None = None
    reach: float | None = None


def _first_nonfinite(row: dict) -> tuple[str, float] | None:
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            return k, v
    return None


class CheckpointGuard:
    """:func:`train`'s callbacks: the NaN guard and the checkpoints; each good eval row
    goes on to ``log(step, row, carried)`` (default: ``metrics.jsonl``), and
    ``also_save(step, carried)`` writes what else a checkpoint keeps (the online shield).

    ``on_params`` checks the parameters and writes the epoch's checkpoint
    (still incomplete); ``on_eval`` checks the losses and eval metrics, then
    completes the checkpoint with the training totals and logs the row. On
    the first non-finite value it discards that checkpoint and raises
    :class:`NonFiniteError`, so the last good checkpoint stays the resume
    point.
    """

    def __init__(self, run: runs.RunDir, ppo_cfg: PPOConfig, obs_size: int, action_size: int,
                 log: Callable[[int, dict, Carried], None] | None = None,
                 also_save: Callable[[int, Carried], None] | None = None):
        self.run, self.cfg, self.log, self.also_save = run, ppo_cfg, log, also_save
        self.obs_size, self.action_size = obs_size, action_size
        self.pending: set[int] = set()
        self.bad_params: dict[int, str] = {}
        self.t0 = time.time()

    def on_params(self, step: int, params, carried: Carried | None = None) -> None:
        with CLOCK.host("checkpoint"):
            self._on_params(step, params, carried or Carried())

    def _on_params(self, step: int, params, carried: Carried) -> None:
        leaves = jax.tree_util.tree_leaves(params)
        finite = bool(jax.device_get(jnp.all(jnp.stack(
            [jnp.all(jnp.isfinite(x)) for x in leaves]))))
        if not finite:
            self.bad_params[step] = "the policy or value parameters"
            return
        try:
            save_checkpoint(self.run, step, params, self.cfg, self.obs_size, self.action_size)
            if self.also_save is not None:  # what else the checkpoint keeps (online shield)
                self.also_save(step, carried)
        except Exception as e:  # Orbax wraps a full disk in several types
            raise runs.RunWriteError(f"checkpoint {step:,} could not be written "
                                     f"({runs.reason(e)})") from None
        self.pending.add(step)

    def on_eval(self, step: int, row: dict, totals: TrainingTotals,
                carried: Carried | None = None) -> None:
        bad = self.bad_params.get(step)
        hit = _first_nonfinite(tb.scalars_of(row))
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
            with CLOCK.host("checkpoint"):
                self.run.mark_complete(step, {**totals.as_meta(),
                                              "wall_seconds": round(time.time() - self.t0, 2)})
        with CLOCK.host("logging"):
            if self.log is not None:
                self.log(step, row, carried or Carried())
            else:
                self.run.append_history(row)


@dataclasses.dataclass
class TrainResult:
    make_policy: Callable
    params: Any
    final_step: int
    totals: TrainingTotals
    wall_seconds: float
    first_step_seconds: float | None
    #: Where the wall time went, by Brax's own clocks (see :func:`train`).
    parts: dict = dataclasses.field(default_factory=dict)
    #: The carried state at the last epoch's end.
    carried: Carried = dataclasses.field(default_factory=Carried)


@dataclasses.dataclass
class EpochLoop:
    """Brax's two callbacks (``policy_params_fn``, ``progress_fn``) and what they keep
    between epochs.

    After each epoch ``policy_params_fn`` reads the carried state out of Brax's env state,
    hands ``(step, params, carried)`` to ``on_params`` and runs the periodic eval with the
    online shield's state; ``progress_fn`` adds the epoch's sums to ``totals`` and hands
    ``(step, row, totals, carried)`` to ``on_eval``.
    """

    evaluator: evaluate.Evaluator
    alpha: float
    seed: int
    start_step: int
    epoch_steps: int
    sum_scale: int
    totals: TrainingTotals
    carried: Carried
    lagrange: bool = False
    skip_initial_eval: bool = False
    on_params: Callable | None = None
    on_eval: Callable | None = None
    t_start: float = dataclasses.field(default_factory=time.time)
    #: Brax's set-up: from the start until its first callback.
    setup_s: float | None = None
    #: Brax's own clock of its epochs.
    epochs_s: float = 0.0
    #: From the start until the first epoch ended.
    first_step_s: float | None = None
    #: The last periodic eval's metrics, Brax's keys.
    eval_metrics: dict = dataclasses.field(default_factory=dict)

    def policy_params_fn(self, step: int, make_policy, params) -> None:
        g = self.start_step + int(step)
        if step == 0:
            self.setup_s = time.time() - self.t_start
        if step > 0 and (self.carried.online is not None or self.carried.reach is not None):
            env_state = brax_adapter.carried_env_state()
            online = (online_state_of(env_state) if self.carried.online is not None
                      else None)
            reach = self.carried.reach
            if reach is not None:
                reach = self.totals.curriculum_reach = float(np.asarray(
                    env_state.info[curriculum.KEY]["reach"]).ravel()[0])
            self.carried = Carried(online, reach)
        if step > 0 and self.on_params is not None:
            self.on_params(g, params, self.carried)
        if step == 0 and self.skip_initial_eval:
            return
        res = self.evaluator(params, self.seed * 1_000_003 + g + 1, self.carried.online)
        self.eval_metrics = evaluate.brax_metrics(res)
        if step == 0:  # Brax calls progress_fn after its own evals only
            self._report(g, {})

    def progress_fn(self, step: int, metrics: dict) -> None:
        self.epochs_s = float(metrics.get("training/walltime", self.epochs_s))
        sums = episode_sums.epoch_sums(metrics, self.sum_scale)
        self.totals.add_epoch(sums, self.epoch_steps)
        if self.lagrange:
            self.totals.lagrange = lagrangian.from_epoch_sums(sums)
        if self.first_step_s is None:
            self.first_step_s = time.time() - self.t_start
        self._report(self.start_step + int(step), metrics)

    def _report(self, g: int, metrics: dict) -> None:
        row = {"step": g, "wall_s": round(time.time() - self.t_start, 2),
               **tb.row_from_brax({**metrics, **self.eval_metrics}, self.alpha, self.totals)}
        if self.carried.reach is not None:
            row[tb.CURRICULUM_REACH] = self.carried.reach
        if self.on_eval is not None:
            self.on_eval(g, row, self.totals, self.carried)


def lagrange_layer(pid, start: dict, cfg: PPOConfig):
    """``env -> env``: the ``lagrangian.LagrangeWrapper`` of ``--cost_limit`` (its PID
    ``pid`` from the state ``start``) for ``wrap_env_fn``."""
    def layer(inner):
        return lagrangian.LagrangeWrapper(
            inner, pid, start, iteration_steps=cfg.steps_per_iteration // cfg.num_envs,
            epoch_steps=cfg.steps_per_epoch() // cfg.num_envs,
            axis_name=brax_adapter.PMAP_AXIS)

    return layer


def train(
    env,
    wrap_env_fn: Callable,
    evaluator: evaluate.Evaluator,
    cfg: PPOConfig,
    *,
    alpha: float,
    seed: int = 0,
    max_devices_per_host: int | None = None,
    start_step: int = 0,
    restore: tuple | None = None,
    totals: TrainingTotals | None = None,
    skip_initial_eval: bool = False,
    on_params: Callable[[int, Any, Carried], None] | None = None,
    on_eval: Callable[[int, dict, TrainingTotals, Carried], None] | None = None,
    carried: Carried | None = None,
    lagrange: dict | None = None,
) -> TrainResult:
    """Trains APPO (PPO on r' = r - alpha c, Eq. 13) with Brax's ``ppo.train``.

    Args:
      env: the unwrapped env (``envs.MazeEnv``).
      wrap_env_fn: Brax's ``wrap_env_fn``: the safety layers (``layers.Layers.wrap_env_fn``).
      evaluator: the periodic evals' ``evaluate.Evaluator`` through the same layers.
      cfg: PPO settings (resolved); ``cfg.total_steps()`` is the run's length.
      alpha: Eq. (13)'s alpha, as logged (the layers apply it).
      seed: the PRNG seed.
      start_step: env steps already done (resume); steps continue from here.
      restore: ``(normaliser, policy, value)`` params to start from (resume).
      totals: training totals carried over from the checkpoint (resume).
      skip_initial_eval: a resumed run's eval at its start repeats the
        checkpoint's, which the history already holds: not reported again.
      on_params: ``(global_step, params, carried)`` after each training epoch, before
        its eval (Brax's ``policy_params_fn``); not called at step 0.
      on_eval: ``(global_step, row, totals, carried)`` after each eval, with the row of
        ``brax_safe.tensorboard`` keys plus ``step`` and ``wall_s``. An
        exception raised here stops training and propagates.
      carried: where the carried state starts (the state ``wrap_env_fn``'s wrappers were
        built with); its None fields are not carried.
      lagrange: with ``--cost_limit``, the PID state training starts from
        (``wrap_env_fn`` holds :func:`lagrange_layer`); the state at each epoch's end is
        ``totals.lagrange``.
    """
    brax_adapter.patch()  # the seams checked; brax 0.14.2 on jax >= 0.10 mended
    totals = totals or TrainingTotals()
    if lagrange is not None:
        totals.lagrange = dict(lagrange)
    epoch = cfg.steps_per_epoch()
    remaining = cfg.total_steps() - start_step
    devices = jax.local_device_count()
    if max_devices_per_host:
        devices = min(devices, max_devices_per_host)
    loop = EpochLoop(evaluator=evaluator, alpha=alpha, seed=seed, start_step=start_step,
                     epoch_steps=epoch, totals=totals, carried=carried or Carried(),
                     sum_scale=cfg.num_minibatches * (epoch // cfg.steps_per_iteration) * devices,
                     lagrange=lagrange is not None, skip_initial_eval=skip_initial_eval,
                     on_params=on_params, on_eval=on_eval)
    evals_before = evaluator.seconds
    host_before = CLOCK.snapshot()["host_s"]
    kw = cfg.ppo_kwargs(seed, max_devices_per_host)
    epochs_left = math.ceil(remaining / epoch)
    kw["num_timesteps"] = epochs_left * epoch
    kw["num_evals"] = epochs_left + 1
    if start_step:
        # A fresh random stream for the resumed part (the same seed would
        # replay the first run's env resets and minibatch shuffles).
        kw["seed"] = (seed * 1_000_003 + start_step) % (2**31 - 1)
    with episode_sums.summing_training_episodes():
        make_policy, params, _ = ppo_train.train(
            environment=env,
            wrap_env_fn=wrap_env_fn,
            progress_fn=loop.progress_fn,
            policy_params_fn=loop.policy_params_fn,
            restore_params=restore,
            run_evals=False,
            **kw,
        )
    jax.block_until_ready(params)
    wall = time.time() - loop.t_start
    host = {k: v - host_before.get(k, 0.0) for k, v in CLOCK.snapshot()["host_s"].items()}
    parts = {"brax_setup_s": loop.setup_s or 0.0, "epochs_s": loop.epochs_s,
             "evals_s": evaluator.seconds - evals_before,
             "checkpoint_s": host.get("checkpoint", 0.0),
             "logging_s": host.get("logging", 0.0)}
    parts["unaccounted_s"] = wall - sum(parts.values())
    return TrainResult(make_policy=make_policy, params=params,
                       final_step=start_step + epochs_left * epoch, totals=totals,
                       wall_seconds=wall, first_step_seconds=loop.first_step_s,
                       parts={k: round(v, 2) for k, v in parts.items()},
                       carried=loop.carried)
