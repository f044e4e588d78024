"""APPO: Brax's PPO trained on the shaped reward of Eq. (13), with checkpoints and logs.

This calls ``brax.training.agents.ppo.train.train`` unchanged, through its own
extension points:

- ``wrap_env_fn`` puts :class:`brax_safe.shaping.ShapingWrapper` into Brax's
  wrapper stack, so r' = r - alpha * c(l_{t+1}) is computed inside the jitted
  rollout for every env at every step (Algorithm 1's "Environment Cost" and
  "Modified Reward" lines);
- ``progress_fn`` writes TensorBoard and the eval history (``metrics.jsonl``);
- ``policy_params_fn`` writes an Orbax checkpoint at every eval, in Brax's
  own PPO checkpoint format (``brax.training.agents.ppo.checkpoint``), so
  Brax's ``load_policy`` reads our checkpoints too;
- ``restore_params`` resumes from a checkpoint.

The loss is Brax's PPO loss, which is the paper's Eqs. (16)-(19) with PPO's
clipped surrogate for Eq. (16) (``clipping_epsilon``): the value loss is
``0.5 * vf_loss_coefficient * mean(err^2)``, so the default
``vf_loss_coefficient = 0.5`` gives Eq. (17)'s factor 0.25; the entropy term
is ``-entropy_cost * H``, the usual entropy bonus (Eq. 18 writes the entropy
itself and Eq. 19 adds it; we read it, as every PPO does, as a bonus that
keeps the policy exploring).

One thing Brax's training API does not expose is the count of holes entered
during training over all envs. :func:`train` wraps Brax's PPO loss, for the
duration of the call, so that its aux metrics also carry sums over the
training episodes that ended (see :func:`_summing_training_episodes`); the
loss itself is unchanged.

**What a resume keeps.** Brax's restore brings back the policy and value
parameters and the observation normaliser, not the Adam moments (brax issue
655): the optimizer restarts from zero moments. The env states restart from
fresh resets. The step count, the TensorBoard curves, the eval history and
the training hole-entry total continue from the checkpoint.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

import numpy as np

import brax_safe  # noqa: F401

CHECKPOINT_META = "brax_safe.json"


class ConfigError(ValueError):
    """PPO settings that cannot run."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings. Field names are ``ppo.train``'s keyword names."""

    num_timesteps: int = 30_000_000
    num_envs: int = 2048
    episode_length: int = 1000
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-3
    discounting: float = 0.99
    unroll_length: int = 20
    batch_size: int = 512
    num_minibatches: int = 32
    num_updates_per_batch: int = 4
    normalize_observations: bool = True
    reward_scaling: float = 1.0
    clipping_epsilon: float = 0.2
    gae_lambda: float = 0.95
    vf_loss_coefficient: float = 0.5
    max_grad_norm: float | None = 1.0
    num_evals: int = 21
    num_eval_envs: int = 128
    deterministic_eval: bool = True
    seed: int = 0
    policy_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    value_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    max_devices_per_host: int | None = None

    @property
    def steps_per_iteration(self) -> int:
        """Env steps per PPO iteration (one batch of unrolls, then SGD)."""
        return self.batch_size * self.unroll_length * self.num_minibatches

    def steps_per_epoch(self) -> int:
        """Env steps between two evals (and two checkpoints)."""
        iters = math.ceil(self.num_timesteps / ((self.num_evals - 1) * self.steps_per_iteration))
        return iters * self.steps_per_iteration

    def total_steps(self) -> int:
        """What Brax will actually run: num_timesteps rounded up to whole epochs."""
        return (self.num_evals - 1) * self.steps_per_epoch()

    def validate(self, device_count: int = 1) -> None:
        """Raises ConfigError with a one-line reason if Brax cannot run this."""
        batch = self.batch_size * self.num_minibatches
        if self.num_envs < 1:
            raise ConfigError(f"--num_envs must be >= 1, got {self.num_envs}")
        if batch % self.num_envs:
            raise ConfigError(
                f"--num_envs {self.num_envs} must divide batch_size x num_minibatches = "
                f"{self.batch_size} x {self.num_minibatches} = {batch} (try a power of two)")
        if self.num_envs % device_count:
            raise ConfigError(f"--num_envs {self.num_envs} must split evenly over the "
                              f"{device_count} devices in use (--num_devices)")
        if self.num_evals < 2:
            raise ConfigError(f"--num_evals must be >= 2, got {self.num_evals}")
        if self.num_timesteps < self.steps_per_iteration:
            raise ConfigError(
                f"--num_timesteps {self.num_timesteps} is too small for one PPO iteration "
                f"(batch_size x unroll_length x num_minibatches = {self.steps_per_iteration} "
                "env steps)")
        for name in ("learning_rate", "discounting", "unroll_length", "batch_size",
                     "num_minibatches", "num_updates_per_batch", "num_eval_envs",
                     "episode_length"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"--{name} must be > 0, got {getattr(self, name)}")
        if self.entropy_cost < 0:
            raise ConfigError(f"--entropy_cost must be >= 0, got {self.entropy_cost}")

    def network_factory(self):
        from brax.training.agents.ppo import networks as ppo_networks

        return functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=tuple(self.policy_hidden_layer_sizes),
            value_hidden_layer_sizes=tuple(self.value_hidden_layer_sizes))

    def ppo_kwargs(self) -> dict:
        """The keyword arguments for ``ppo.train`` (without env and callbacks)."""
        skip = {"policy_hidden_layer_sizes", "value_hidden_layer_sizes", "num_timesteps"}
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
              if f.name not in skip}
        kw["num_timesteps"] = self.total_steps()
        kw["network_factory"] = self.network_factory()
        return kw


# -- training-episode totals ------------------------------------------------------


class TrainingTotals:
    """Running totals over every finished training episode, all envs."""

    def __init__(self, hole_entries: float = 0.0, episodes: int = 0, successes: float = 0.0):
        self.hole_entries = hole_entries
        self.episodes = episodes
        self.successes = successes
        self.recent: dict[str, float] = {}

    def add_epoch(self, sums: dict) -> None:
        """Adds one eval interval's sums; keeps its per-episode means in ``recent``."""
        n = sums["episodes"]
        self.episodes += int(round(n))
        self.hole_entries += sums["hole_entries"]
        self.successes += sums["success"]
        self.recent = ({k: sums[k] / n for k in ("hole_entries", "success", "task_reward")}
                       if n > 0 else {})


_SUMMED = ("hole_entries", "success", "task_reward")


@contextmanager
def _summing_training_episodes():
    """Makes Brax's PPO loss also report sums over the episodes that ended in its batch.

    Brax's training batch carries, for every step, the running episode sums
    (``state_extras.episode_metrics``) and whether the episode ended there
    (``episode_done``). The wrapped loss adds, as extra aux metrics, the sums
    of ``hole_entries``, ``success`` and ``task_reward`` over the episodes that
    ended in the minibatch, and their count. Brax averages its loss metrics
    over minibatches, SGD passes, training steps and devices, so an eval
    interval's total is that mean times minibatches x training steps x
    devices (:func:`_epoch_sums`). The loss value and gradients are untouched.
    Unlike Brax's ``log_training_metrics`` (a host callback every training
    step), this keeps the training program free of callbacks, so it stays
    fast and JAX's persistent compilation cache can store it.
    """
    import jax.numpy as jnp
    from brax.training.agents.ppo import losses as ppo_losses

    base = ppo_losses.compute_ppo_loss

    def loss(*args, **kwargs):
        total, metrics = base(*args, **kwargs)
        data = kwargs["data"] if "data" in kwargs else args[2]
        extras = data.extras["state_extras"]
        done = extras["episode_done"]
        metrics = dict(metrics)
        metrics["episodes_sum"] = jnp.sum(done)
        for name in _SUMMED:
            metrics[f"{name}_sum"] = jnp.sum(extras["episode_metrics"][name] * done)
        return total, metrics

    ppo_losses.compute_ppo_loss = loss
    try:
        yield
    finally:
        ppo_losses.compute_ppo_loss = base


def _epoch_sums(metrics: dict, scale: float) -> dict:
    """An eval interval's sums from Brax's averaged loss metrics (floats)."""
    return {"episodes": float(metrics.get("training/episodes_sum", 0.0)) * scale,
            **{n: float(metrics.get(f"training/{n}_sum", 0.0)) * scale for n in _SUMMED}}


# -- checkpoints ---------------------------------------------------------------------


def save_checkpoint(ckpt_dir: str, step: int, params, cfg: PPOConfig, obs_size: int,
                    action_size: int) -> str:
    """Writes Brax's PPO checkpoint to ``ckpt_dir/<step>/`` (not yet complete).

    It counts as complete once :func:`mark_complete` has written
    ``brax_safe.json`` into it, atomically and last.
    """
    from brax.training.agents.ppo import checkpoint as ppo_ckpt

    config = ppo_ckpt.network_config(observation_size=obs_size, action_size=action_size,
                                     normalize_observations=cfg.normalize_observations,
                                     network_factory=cfg.network_factory())
    ckpt_dir = os.path.abspath(ckpt_dir)  # Orbax refuses relative paths
    ppo_ckpt.save(ckpt_dir, step, params, config)
    return os.path.join(ckpt_dir, f"{step:012d}")


def mark_complete(path: str, step: int, extra: dict) -> None:
    from brax_safe import runs

    runs.write_json(os.path.join(path, CHECKPOINT_META), {"step": int(step), **extra})


def list_checkpoints(ckpt_dir: str) -> list[tuple[int, str]]:
    """Complete checkpoints, oldest first: ``[(step, path)]``."""
    ckpt_dir = os.path.abspath(ckpt_dir)
    if not os.path.isdir(ckpt_dir):
        return []
    out = []
    for name in os.listdir(ckpt_dir):
        path = os.path.join(ckpt_dir, name)
        if name.isdigit() and os.path.isfile(os.path.join(path, CHECKPOINT_META)):
            out.append((int(name), path))
    return sorted(out)


def load_checkpoint(path: str):
    """``(params, meta)`` of one checkpoint; params = (normaliser, policy, value)."""
    from brax.training.agents.ppo import checkpoint as ppo_ckpt

    path = os.path.abspath(path)  # Orbax refuses relative paths
    params = ppo_ckpt.load(path)
    with open(os.path.join(path, CHECKPOINT_META)) as f:
        meta = json.load(f)
    return tuple(params), meta


def make_inference(cfg: PPOConfig, obs_size: int, action_size: int):
    """``make_policy(params, deterministic)`` for this config's networks."""
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    normalize = (running_statistics.normalize if cfg.normalize_observations
                 else (lambda x, y: x))
    network = cfg.network_factory()(obs_size, action_size,
                                    preprocess_observations_fn=normalize)
    return ppo_networks.make_inference_fn(network)


# -- training ------------------------------------------------------------------------


@dataclasses.dataclass
class TrainResult:
    make_policy: Callable
    params: Any
    final_step: int
    history: list
    totals: TrainingTotals
    wall_seconds: float
    first_step_seconds: float | None


def train(
    env,
    hook,
    alpha: float,
    cfg: PPOConfig,
    run_dir: str,
    writer,
    *,
    start_step: int = 0,
    restore: tuple | None = None,
    totals: TrainingTotals | None = None,
    on_eval: Callable[[int, dict], None] | None = None,
) -> TrainResult:
    """Trains APPO (PPO on r' = r - alpha c) and writes checkpoints and logs.

    Args:
      env: the unwrapped ``PointMazeHoles``.
      hook: the shaping hook (``brax_safe.shaping``).
      alpha: Eq. (13)'s alpha, >= 0.
      cfg: PPO settings; ``cfg.total_steps()`` is the run's length.
      run_dir: the run folder (``checkpoints/`` and ``metrics.jsonl`` go here).
      writer: a ``brax_safe.tensorboard.Writer``.
      start_step: env steps already done (resume); steps, logs and checkpoints
        continue from here.
      restore: ``(normaliser, policy, value)`` params to start from (resume).
      totals: training totals carried over from the checkpoint (resume).
      on_eval: called after each eval with ``(global_step, row)``, for the
        progress bar.
    """
    import jax
    from brax.training.agents.ppo import train as ppo_train

    from brax_safe import shaping
    from brax_safe import tensorboard as tb

    totals = totals or TrainingTotals()
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    history_path = os.path.join(run_dir, "metrics.jsonl")
    epoch = cfg.steps_per_epoch()
    total = cfg.total_steps()
    remaining = total - start_step
    t_start = time.time()
    first_step_seconds = [None]
    history: list = []

    logged = {r["step"] for r in read_history(run_dir)}

    def progress_fn(step: int, metrics: dict) -> None:
        g = start_step + int(step)
        if step > 0:
            totals.add_epoch(_epoch_sums(metrics, sum_scale))
            if g in pending:  # the training totals go with the checkpoint
                mark_complete(pending.pop(g), g, {
                    "train_hole_entries": totals.hole_entries,
                    "train_episodes": totals.episodes,
                    "train_successes": totals.successes,
                    "wall_seconds": round(time.time() - t_start, 2),
                })
        if step == 0 and g in logged:
            return  # a resumed run's initial eval repeats the checkpoint's
        if step > 0 and first_step_seconds[0] is None:
            first_step_seconds[0] = time.time() - t_start
        m = {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}
        row = {
            "step": g, "wall_s": round(time.time() - t_start, 2),
            tb.EVAL_TASK_RETURN: m.get("eval/episode_task_reward"),
            tb.EVAL_SHAPED_RETURN: m.get("eval/episode_reward"),
            tb.EVAL_COST: m.get("eval/episode_cost"),
            tb.EVAL_HOLE_ENTRIES: m.get("eval/episode_hole_entries"),
            tb.EVAL_SUCCESS: m.get("eval/episode_success"),
            tb.EVAL_LENGTH: m.get("eval/avg_episode_length"),
            tb.EVAL_PENALTY: m.get("eval/episode_shaping_penalty"),
            tb.ALPHA: alpha,
            tb.SPS: m.get("training/sps"),
            tb.LOSS_TOTAL: m.get("training/total_loss"),
            tb.LOSS_POLICY: m.get("training/policy_loss"),
            tb.LOSS_VALUE: m.get("training/v_loss"),
            tb.LOSS_ENTROPY: m.get("training/entropy_loss"),
            tb.TRAIN_COST_TOTAL: totals.hole_entries,
            tb.TRAIN_HOLE_ENTRIES: totals.recent.get("hole_entries"),
            tb.TRAIN_SUCCESS: totals.recent.get("success"),
            tb.TRAIN_TASK_RETURN: totals.recent.get("task_reward"),
        }
        writer.scalars(g, {k: v for k, v in row.items() if k not in ("step", "wall_s")})
        writer.flush()
        history.append(row)
        with open(history_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if on_eval is not None:
            on_eval(g, row)

    obs_size = env.observation_size

    pending: dict[int, str] = {}

    def policy_params_fn(step: int, make_policy, params) -> None:
        # Brax calls this after each training epoch, before that epoch's eval
        # and progress_fn, which completes the checkpoint.
        if step > 0:
            g = start_step + int(step)
            pending[g] = save_checkpoint(ckpt_dir, g, params, cfg, obs_size, env.action_size)

    kw = cfg.ppo_kwargs()
    devices = jax.local_device_count()
    if cfg.max_devices_per_host:
        devices = min(devices, cfg.max_devices_per_host)
    sum_scale = cfg.num_minibatches * (epoch // cfg.steps_per_iteration) * devices * \
        jax.process_count()
    epochs_left = math.ceil(remaining / epoch)
    kw["num_timesteps"] = epochs_left * epoch
    kw["num_evals"] = epochs_left + 1
    if start_step:
        # A fresh random stream for the resumed part (the same seed would
        # replay the first run's env resets and minibatch shuffles).
        kw["seed"] = (cfg.seed * 1_000_003 + start_step) % (2**31 - 1)
    with _summing_training_episodes():
        make_policy, params, _ = ppo_train.train(
            environment=env,
            wrap_env_fn=shaping.make_wrap_env_fn(hook, alpha),
            progress_fn=progress_fn,
            policy_params_fn=policy_params_fn,
            restore_params=restore,
            **kw,
        )
    jax.block_until_ready(params)
    return TrainResult(make_policy=make_policy, params=params,
                       final_step=start_step + epochs_left * epoch,
                       history=history, totals=totals, wall_seconds=time.time() - t_start,
                       first_step_seconds=first_step_seconds[0])


def read_history(run_dir: str) -> list[dict]:
    """The eval history of a run (``metrics.jsonl``), one row per eval, step-sorted.

    Rows after the last checkpoint of a run that was killed and resumed are
    superseded by the resumed run's rows at the same steps.
    """
    path = os.path.join(run_dir, "metrics.jsonl")
    rows: dict[int, dict] = {}
    if os.path.isfile(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if line:
                    try:
                        r = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut short by a kill
                    rows[int(r["step"])] = r
    return [rows[k] for k in sorted(rows)]
