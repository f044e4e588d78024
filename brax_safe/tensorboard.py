"""TensorBoard logging: the writer and every key we write. Host-side.

Keys keep Brax's namespaces (``eval/...``, ``training/...``) and CleanRL's
habits (``charts/SPS``, ``losses/...``); the README's table explains each.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np


def _summary_writer_class():
    """tensorboardX's ``SummaryWriter``, imported without torch.

    tensorboardX imports torch whenever it is installed, only to accept torch
    tensors, which we never log; on a GPU host that import took 3.8 s of every
    run's start. A torch the process has already imported is left as it is.
    """
    blocked = "torch" not in sys.modules
    if blocked:
        sys.modules["torch"] = None  # makes `import torch` raise ImportError
    try:
        from tensorboardX import SummaryWriter
    finally:
        if blocked:
            del sys.modules["torch"]
    return SummaryWriter


SummaryWriter = _summary_writer_class()

# Per-episode figures, from Brax's evaluator (eval envs; the policy sampled unless
# --deterministic_eval).
EVAL_TASK_RETURN = "eval/episode_task_return"
EVAL_SHAPED_RETURN = "eval/episode_shaped_return"
EVAL_COST = "eval/episode_cost"
EVAL_HOLE_ENTRIES = "eval/episode_hole_entries"
EVAL_SUCCESS = "eval/success_rate"
EVAL_LENGTH = "eval/episode_length"
EVAL_PENALTY = "eval/episode_shaping_penalty"
# Training-time episode figures (the exploring, stochastic policy).
TRAIN_HOLE_ENTRIES = "training/episode_hole_entries"
TRAIN_SUCCESS = "training/success_rate"
TRAIN_TASK_RETURN = "training/episode_task_return"
TRAIN_COST_TOTAL = "training/total_hole_entries"
TRAIN_FILTER_RATE = "training/filter_rate"
TRAIN_INTERVENTIONS = "training/total_interventions"
TRAIN_MEMORY_REFUSALS = "training/memory_refusals"
TRAIN_COST_RATE = "training/cost_rate"
CURRICULUM_REACH = "training/curriculum_reach"
EVAL_FILTER_RATE = "eval/filter_rate"
ALPHA = "charts/alpha"
COST_ERROR = "charts/cost_error"
SPS = "charts/SPS"
LEARNING_RATE = "charts/learning_rate"
LOSS_TOTAL = "losses/total_loss"
LOSS_POLICY = "losses/policy_loss"
LOSS_VALUE = "losses/value_loss"
LOSS_ENTROPY = "losses/entropy_loss"
# Shield training and quality.
SHIELD_LOSS = "shield/loss"
SHIELD_ELBO = "shield/elbo"
SHIELD_KL = "shield/kl"
SHIELD_POSTERIOR_KL = "shield/posterior_kl"
SHIELD_AUROC = "shield/auroc"
SHIELD_BRIER = "shield/brier"
SHIELD_ECE = "shield/ece"
# --shield online, at each eval.
SHIELD_RECORDS = "shield/records"
SHIELD_UNSAFE_RECORDS = "shield/unsafe_records"
SHIELD_REFITS = "shield/refits"
SHIELD_BELIEF_IN_HOLES = "shield/belief_in_holes"
SHIELD_ROUTE = "shield/route_m"
# Images and text.
IMG_HEATMAP = "figures/shield_heatmap"
IMG_TRAJ = "figures/trajectories"
IMG_ANIMATION = "figures/animation"
IMG_ROUTE = "figures/route_check"
IMG_ONLINE = "figures/online_shield"
TEXT_CONFIG = "config"

#: Every scalar key, with what it means (the README's table is made from this).
SCALAR_KEYS = {
    EVAL_TASK_RETURN: "task reward per eval episode (progress + goal bonus), no shaping",
    EVAL_SHAPED_RETURN: "shaped reward r' = r - alpha c per eval episode (Eq. 13)",
    EVAL_COST: "environment cost per eval episode (= hole entries; the CMDP's C)",
    EVAL_HOLE_ENTRIES: ("eval cost: holes entered per eval episode (the policy sampled, unless "
                        "--deterministic_eval)"),
    EVAL_SUCCESS: "fraction of eval episodes that reached the goal",
    EVAL_LENGTH: "steps per eval episode (1000 = timed out)",
    EVAL_PENALTY: "alpha * sum of the shaping cost per eval episode",
    TRAIN_HOLE_ENTRIES: ("training cost: holes entered per training episode that ended in the "
                         "last eval interval (stochastic policy)"),
    TRAIN_SUCCESS: "fraction of training episodes that reached the goal",
    TRAIN_TASK_RETURN: "task reward per training episode",
    TRAIN_COST_TOTAL: ("holes entered so far in training, every step of every env (episodes "
                       "still running included): the price of exploring"),
    TRAIN_COST_RATE: ("Safety Gym's cost rate rho_c: the env's cost per env step over all of "
                      "training so far"),
    TRAIN_FILTER_RATE: ("safety-filter interventions per training env step over the last "
                        "eval interval (--safety_filter)"),
    EVAL_FILTER_RATE: "safety-filter interventions per env step in the eval episodes",
    TRAIN_INTERVENTIONS: "safety-filter interventions in training so far, all envs",
    TRAIN_MEMORY_REFUSALS: ("approaches to a remembered fall the filter turned back in "
                            "training so far: a refusal whose stop path led at a place a "
                            "robot fell at, the step before not refused there"),
    ALPHA: "the shaping weight alpha of Eq. (13) (with --cost_limit: the Lagrange "
           "multiplier at the epoch's end)",
    COST_ERROR: ("with --cost_limit: the smoothed training cost per episode minus d, the "
                 "multiplier's error"),
    SPS: ("training env steps per second over the last eval interval (Brax's training/sps; "
          "evals excluded)"),
    LEARNING_RATE: ("Adam's learning rate, mean over the last epoch's SGD steps (moves with "
                    "--learning_rate_schedule adaptive_kl)"),
    LOSS_TOTAL: "PPO total loss, Eq. (19)",
    LOSS_POLICY: "clipped policy loss, Eq. (16)",
    LOSS_VALUE: "value loss with the 0.25 factor, Eq. (17)",
    LOSS_ENTROPY: "entropy term, Eq. (18)",
    SHIELD_LOSS: "VAE training loss (-weighted ELBO + q(z|l) fit)",
    SHIELD_ELBO: "weighted ELBO per record",
    SHIELD_KL: "KL(q(z|l,u) || N(0, I)) per record",
    SHIELD_POSTERIOR_KL: "KL(q(z|l,u) || q(z|l)), the fit of Eq. (8)'s posterior",
    SHIELD_AUROC: "AUROC of the belief for 'in a hole' on a dense grid",
    SHIELD_BRIER: "Brier score of the belief on the grid",
    SHIELD_ECE: "expected calibration error of the belief on the grid",
    SHIELD_RECORDS: "--shield online: records in D (falls plus the safe reservoir)",
    SHIELD_UNSAFE_RECORDS: ("--shield online: unsafe records so far, the exploration's and "
                            "training's falls"),
    CURRICULUM_REACH: ("--start_curriculum: the reach of the training starts, cells of "
                       "route from the goal (brax_safe.curriculum)"),
    SHIELD_REFITS: "--shield online: VAE refits so far",
    SHIELD_BELIEF_IN_HOLES: ("--shield online: mean belief inside the holes (ground truth, a "
                             "diagnostic never used in training)"),
    SHIELD_ROUTE: ("--reward_around_filter with --shield online: the training reward's "
                   "route from R round U, m (the maze's own where U closes it)"),
}


#: Brax's ``progress_fn`` metric -> our key (the eval figures and the losses).
BRAX_KEYS = {
    "eval/episode_task_reward": EVAL_TASK_RETURN,
    "eval/episode_reward": EVAL_SHAPED_RETURN,
    "eval/episode_cost": EVAL_COST,
    "eval/episode_hole_entries": EVAL_HOLE_ENTRIES,
    "eval/episode_success": EVAL_SUCCESS,
    "eval/avg_episode_length": EVAL_LENGTH,
    "eval/episode_shaping_penalty": EVAL_PENALTY,
    "training/sps": SPS,
    "training/learning_rate": LEARNING_RATE,
    "training/total_loss": LOSS_TOTAL,
    "training/policy_loss": LOSS_POLICY,
    "training/v_loss": LOSS_VALUE,
    "training/entropy_loss": LOSS_ENTROPY,
}


def scalars_of(row: dict) -> dict:
    """A ``metrics.jsonl`` row's logged values: all but its step and wall clock."""
    return {k: v for k, v in row.items() if k not in ("step", "wall_s")}


def row_from_brax(metrics: dict, alpha: float, totals) -> dict:
    """One eval's row of our keys from Brax's metrics and the training totals. Pure.

    Args:
      metrics: Brax's ``progress_fn`` metrics (scalars; arrays are skipped).
      alpha: Eq. (13)'s alpha at this eval.
      totals: ``brax_safe.appo.TrainingTotals`` after this eval interval.

    Returns:
      ``{key: float | None}`` for every key of a row (None: not measured).
    """
    m = {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}
    row = {ours: m.get(theirs) for theirs, ours in BRAX_KEYS.items()}
    interventions = m.get("eval/episode_filter_intervened")
    length = m.get("eval/avg_episode_length")
    row.update({
        EVAL_FILTER_RATE: (interventions / length if interventions is not None and length
                           else None),
        TRAIN_FILTER_RATE: totals.recent.get("filter_rate") if interventions is not None
        else None,
        TRAIN_INTERVENTIONS: totals.interventions if interventions is not None else None,
        TRAIN_MEMORY_REFUSALS: (totals.memory_refusals if interventions is not None
                                else None),
        ALPHA: totals.lagrange["alpha"] if totals.lagrange else alpha,
        COST_ERROR: totals.lagrange["error"] if totals.lagrange else None,
        TRAIN_COST_TOTAL: totals.hole_entries,
        TRAIN_COST_RATE: totals.cost_rate,
        TRAIN_HOLE_ENTRIES: totals.recent.get("hole_entries"),
        TRAIN_SUCCESS: totals.recent.get("success"),
        TRAIN_TASK_RETURN: totals.recent.get("task_reward"),
    })
    return row


class Writer:
    """A tensorboardX writer with the few calls we need.

    Args:
      logdir: the run folder.
      purge_step: on resume, the last checkpoint's step; events at or after
        it are dropped, so curves continue without a fold (the caller writes
        the checkpoint's own eval again).
    """

    def __init__(self, logdir: str, purge_step: int | None = None):
        # tensorboardX names event files by the second and opens them with
        # "wb": a second writer in the same folder and second would truncate
        # the first one's file, so wait for the next second.
        stamp = lambda: f"events.out.tfevents.{str(time.time())[:10]}."  # noqa: E731
        while os.path.isdir(logdir) and any(n.startswith(stamp()) for n in os.listdir(logdir)):
            time.sleep(0.05)
        self._w = SummaryWriter(logdir, purge_step=purge_step, flush_secs=10)

    def scalars(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if v is None:
                continue
            v = float(v)
            if np.isfinite(v):
                self._w.add_scalar(k, v, step)

    def image(self, tag: str, img: np.ndarray, step: int) -> None:
        self._w.add_image(tag, img, step, dataformats="HWC")

    def gif(self, tag: str, data: bytes, height: int, width: int, step: int) -> None:
        """An animated GIF as an image summary: TensorBoard's Images tab plays it (the
        image plugin hands the encoded bytes to the browser as they are)."""
        from tensorboardX.proto.summary_pb2 import Summary

        image = Summary.Image(height=height, width=width, colorspace=3,
                              encoded_image_string=data)
        self._w._get_file_writer().add_summary(
            Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def text(self, tag: str, value: str | dict, step: int = 0) -> None:
        if isinstance(value, dict):
            value = "```\n" + json.dumps(value, indent=2, default=str) + "\n```"
        self._w.add_text(tag, value, step)

    def flush(self) -> None:
        """Flushes what the writer thread has written so far. Events still in
        tensorboardX's queue can miss a kill; resume re-logs from metrics.jsonl."""
        self._w.flush()

    def close(self) -> None:
        self._w.close()
