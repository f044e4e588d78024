"""Training-episode totals from inside Brax's PPO, without a fork or a host callback.

Brax's training API does not report the holes entered by the training
episodes. :func:`summing_training_episodes` wraps Brax's PPO loss for the
duration of a ``ppo.train`` call so that its aux metrics also carry sums over
the episodes that ended in each minibatch; the loss value and the gradients
are untouched.

It relies on two facts of brax 0.14.2 (``brax_adapter.BRAX_VERSION``; another release
is refused with one line, ``brax_adapter.check``), both used through
``brax_adapter.swapped_ppo_loss``:

1. ``brax.training.agents.ppo.train`` looks the loss up as a module attribute,
   ``ppo_losses.compute_ppo_loss``, each time it builds its training step, so
   replacing the attribute reaches it;
2. the loss's third positional argument (``args[2]``) is the data, a
   ``Transition`` whose ``extras["state_extras"]`` carries Brax's
   ``episode_metrics`` and ``episode_done``.

Unlike Brax's ``log_training_metrics`` (a host callback every training step),
this keeps the training program free of callbacks, so it stays fast and JAX's
persistent compilation cache can store it.
"""

from __future__ import annotations

from contextlib import contextmanager

import jax.numpy as jnp

from brax_safe import brax_adapter

#: The env metrics summed over finished training episodes (``length``,
#: ``filter_intervened`` and ``filter_memory_onset`` where the stack has them).
SUMMED = ("hole_entries", "cost", "success", "task_reward", "length", "filter_intervened",
          "filter_memory_onset")


@contextmanager
def summing_training_episodes():
    """Makes Brax's PPO loss also report sums over the episodes that ended in its batch.

    The wrapped loss adds, as aux metrics, ``episodes_sum`` (how many
    episodes ended), ``<name>_sum`` for each of :data:`SUMMED` over those
    episodes, and ``<name>_steps`` over every step in the batch where
    ``brax_safe.wrappers.StepTotals`` exposes the step's own value. Brax
    averages loss metrics over minibatches, SGD passes, training steps and
    devices, so an eval interval's total is that mean times minibatches x
    training steps x devices (:func:`epoch_sums`).
    """
    def wrap(base):
        def loss(*args, **kwargs):
            total, metrics = base(*args, **kwargs)
            data = kwargs["data"] if "data" in kwargs else args[2]
            extras = data.extras["state_extras"]
            done = extras["episode_done"]
            metrics = dict(metrics)
            metrics["episodes_sum"] = jnp.sum(done)
            em = extras["episode_metrics"]
            for name in SUMMED:
                if name in em:
                    metrics[f"{name}_sum"] = jnp.sum(em[name] * done)
                if f"step_{name}" in em:  # every step's own value (wrappers.StepTotals)
                    metrics[f"{name}_steps"] = jnp.sum(em[f"step_{name}"])
            for key in em:  # the multiplier's state (brax_safe.lagrangian), at epoch ends
                if key.startswith("step_lagrange_"):
                    metrics[f"{key[len('step_'):]}_steps"] = jnp.sum(em[key])
            return total, metrics

        return loss

    with brax_adapter.swapped_ppo_loss(wrap):
        yield


def epoch_sums(metrics: dict, scale: float) -> dict:
    """An eval interval's sums from Brax's averaged loss metrics (floats).

    ``<name>``: over the episodes that ended; ``<name>_steps``: over every
    step of the interval (finished or not).
    """
    out = {"episodes": float(metrics.get("training/episodes_sum", 0.0)) * scale}
    for n in SUMMED:
        out[n] = float(metrics.get(f"training/{n}_sum", 0.0)) * scale
        out[f"{n}_steps"] = float(metrics.get(f"training/{n}_steps", 0.0)) * scale
    for k, v in metrics.items():
        if k.startswith("training/lagrange_"):
            out[k[len("training/"):]] = float(v) * scale
    return out
