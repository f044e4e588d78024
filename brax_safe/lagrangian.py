"""The CMDP's threshold d of Eq. (2): alpha as a PID-controlled Lagrange multiplier.

With ``--cost_limit d`` the alpha of Eq. (13) is the Lagrange multiplier of C(theta) <= d
(C: hole entries per episode), updated by the PID Lagrangian of Stooke, Achiam and Abbeel
(2020) in OmniSafe's CPPOPID form:

    J     = the mean cost of the training episodes that ended since the last update
    J_ema = ema J_ema + (1 - ema) J                 (smoothed; the first J as it is)
    I     = max(0, I + k_i (J - d))                 (the integral: dual ascent)
    D     = max(0, J_ema - J_ema_prev)              (only a rising cost pushes)
    alpha = max(0, k_p (J_ema - d) + I + k_d D)

The integral starts at ``--alpha``. Brax's restore keeps parameters only, so the PID state
lives in the training env's state (:class:`LagrangeWrapper`, updated once per PPO
iteration in the jitted rollout, summed over devices) and reaches the host through the
training batch. The route and why: docs/method.md, "The CMDP's threshold d".
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from brax_safe.config import DEFAULTS

#: The PID state, in this order in the checkpoint and the batch.
STATE = ("alpha", "integral", "cost_ema", "error", "updates")


@dataclasses.dataclass(frozen=True)
class PIDLagrangian:
    """The multiplier's update rule (the module docstring's equations); the gains'
    defaults are ``brax_safe.config``'s (``--lagrangian_*``)."""

    cost_limit: float
    kp: float = DEFAULTS.shaping.lagrangian_kp
    ki: float = DEFAULTS.shaping.lagrangian_ki
    kd: float = DEFAULTS.shaping.lagrangian_kd
    ema: float = DEFAULTS.shaping.lagrangian_ema

    def init(self, alpha: float) -> dict[str, float]:
        """The state of a new run: alpha and the integral at ``alpha``."""
        return {"alpha": float(alpha), "integral": float(alpha), "cost_ema": 0.0,
                "error": 0.0, "updates": 0.0}

    def update(self, s: dict, cost):
        """One update from the mean episode cost ``cost``: the new state (jittable)."""
        first = s["updates"] == 0
        ema = jnp.where(first, cost, self.ema * s["cost_ema"] + (1 - self.ema) * cost)
        integral = jnp.maximum(0.0, s["integral"] + self.ki * (cost - self.cost_limit))
        rise = jnp.where(first, 0.0, jnp.maximum(0.0, ema - s["cost_ema"]))
        error = ema - self.cost_limit
        alpha = jnp.maximum(0.0, self.kp * error + integral + self.kd * rise)
        return {"alpha": alpha, "integral": integral, "cost_ema": ema, "error": error,
                "updates": s["updates"] + 1}


class LagrangeWrapper(Wrapper):
    """Adapts alpha to the finished episodes' cost, once per PPO iteration (batched).

    Args:
      env: the stack up to Brax's ``EpisodeWrapper`` (batched).
      pid: the update rule.
      start: the PID state to start from (:meth:`PIDLagrangian.init`, or a
        checkpoint's).
      iteration_steps: env steps per env between updates (one PPO iteration).
      epoch_steps: env steps per env in one epoch (between two checkpoints).
      axis_name: the devices' pmap axis (Brax's), over which the episodes' cost is
        summed; None on one device.
    """

    def __init__(self, env, pid: PIDLagrangian, start: dict, iteration_steps: int,
                 epoch_steps: int, axis_name: str | None = None):
        super().__init__(env)
        self.pid, self.start = pid, {k: float(start[k]) for k in STATE}
        self.iteration_steps, self.epoch_steps = int(iteration_steps), int(epoch_steps)
        self.axis_name = axis_name

    def reset(self, rng: jax.Array) -> State:
        n = rng.shape[0]
        state = self.env.reset(rng)
        lag = {k: jnp.full((n,), v, jnp.float32) for k, v in self.start.items()}
        lag.update(t=jnp.zeros((n,), jnp.int32), cost_sum=jnp.zeros((n,)),
                   episodes=jnp.zeros((n,)), env0=(jnp.arange(n) == 0).astype(jnp.float32))
        state.info["lagrange"] = lag
        state.info["shaping_alpha"] = lag["alpha"]
        em = state.info["episode_metrics"]
        for k in STATE:
            em[f"step_lagrange_{k}"] = jnp.zeros((n,))
        return state

    def step(self, state: State, action: jax.Array) -> State:
        lag = dict(state.info["lagrange"])
        state.info["shaping_alpha"] = lag["alpha"]
        ns = self.env.step(state, action)
        done = ns.done
        cost = ns.info["episode_metrics"]["hole_entries"]
        new_cost, new_episodes, reporter = jnp.sum(cost * done), jnp.sum(done), 1.0
        if self.axis_name is not None and jax.lax.axis_size(self.axis_name) > 1:
            new_cost = jax.lax.psum(new_cost, self.axis_name)
            new_episodes = jax.lax.psum(new_episodes, self.axis_name)
            reporter = (jax.lax.axis_index(self.axis_name) == 0).astype(jnp.float32)
        cost_sum = lag["cost_sum"] + new_cost
        episodes = lag["episodes"] + new_episodes
        t = lag["t"] + 1
        boundary = (t % self.iteration_steps) == 0
        s = {k: lag[k] for k in STATE}
        new = self.pid.update(s, cost_sum / jnp.maximum(episodes, 1.0))
        go = boundary & (episodes > 0)
        s = {k: jnp.where(go, new[k], s[k]) for k in STATE}
        lag.update(s, t=t, cost_sum=jnp.where(boundary, 0.0, cost_sum),
                   episodes=jnp.where(boundary, 0.0, episodes))
        ns.info["lagrange"] = lag
        ns.info["shaping_alpha"] = lag["alpha"]
        last = lag["env0"] * reporter * ((t % self.epoch_steps) == 0)
        em = dict(ns.info["episode_metrics"])
        for k in STATE:
            em[f"step_lagrange_{k}"] = last * s[k]
        ns.info["episode_metrics"] = em
        return ns


def from_epoch_sums(sums: dict) -> dict[str, float]:
    """The PID state at an epoch's end from ``episode_sums.epoch_sums``' ``lagrange_*``."""
    return {k: float(sums[f"lagrange_{k}_steps"]) for k in STATE}


def from_config(sc, saved: dict | None = None):
    """``(PIDLagrangian, start state)`` of ``--cost_limit`` and its gains (``ShapingConfig``),
    or None for a fixed alpha. A resumed run starts from its checkpoint's state ``saved``;
    a new one from ``--alpha``."""
    if sc.cost_limit is None:
        return None
    pid = PIDLagrangian(sc.cost_limit, kp=sc.lagrangian_kp, ki=sc.lagrangian_ki,
                        kd=sc.lagrangian_kd, ema=sc.lagrangian_ema)
    return pid, (saved or pid.init(sc.alpha))
