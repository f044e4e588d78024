"""Reward shaping, Eq. (13): r' = r - alpha * c, as a Brax env wrapper.

The shaping is a pure function (:func:`shaped_reward`); the wrapper only wires
it into Brax. The cost comes from a *hook*, any function of the transition
``(state, action, next_state) -> cost [B]``; :func:`location_hook` turns a
cost over locations ``c(xy [B, 2]) -> [B]`` into one, evaluated at the
location the step reached, l_{t+1} (``next_state.info["xy"]``, taken before
the env sends a robot that fell into a hole back to its start, so the step
that enters a hole pays for it). Four hooks come ready:

- ``vae``: the shield's cost, Eq. (11), from the posterior-mean belief by
  default (deterministic and cheap: one small MLP call per step, batched over
  all envs);
- ``oracle``: the same cost form applied to the ground-truth label (belief 0
  or 1), an upper bound on what a perfect shield could give;
- ``cost``: the env's own cost signal, no VAE (PPO with a cost penalty);
- ``none``: no shaping (plain PPO, the paper's Fig. 3).

The wrapper sits outside Brax's ``VmapWrapper``, so the hook sees the whole
batch at once: one batched VAE call per env step, inside the jitted rollout.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from brax_safe import shield as sh
from brax_safe.config import DEFAULTS, SHAPINGS, CostForm  # noqa: F401  (SHAPINGS: re-export)

Hook = Callable[[State, jax.Array, State], jax.Array]


def shaped_reward(reward: jax.Array, cost: jax.Array, alpha: float) -> jax.Array:
    """Eq. (13): r'(s, a) = r(s, a) - alpha * c(s). Shapes [...] -> [...]."""
    return reward - alpha * cost


def location_hook(cost_fn: Callable[[jax.Array], jax.Array]) -> Hook:
    """A hook that charges ``cost_fn`` at the location each step reached, l_{t+1}."""

    def hook(state: State, action: jax.Array, next_state: State) -> jax.Array:
        del state, action
        return cost_fn(next_state.info["xy"])

    return hook


def vae_hook(shield: sh.Shield, form: CostForm = DEFAULTS.shaping.cost_form,
             max_cost: float | None = DEFAULTS.shaping.max_cost,
             belief_samples: int = DEFAULTS.shaping.belief_samples) -> Hook:
    """The shield's cost, Eq. (11), at l_{t+1}.

    Args:
      belief_samples: 0 for the posterior-mean belief sigmoid(g(mu(l)));
        K > 0 for a K-sample Monte-Carlo belief with a key drawn from the
        transition (the step count and location), which is K times the work.
    """
    belief = sh.belief_fn(shield, num_samples=max(belief_samples, 1))
    params = shield.params

    def cost_fn(xy):
        if belief_samples > 0:
            seed = jnp.sum(jax.lax.bitcast_convert_type(xy, jnp.int32))
            b = belief(params, xy, jax.random.PRNGKey(seed))
        else:
            b = belief(params, xy, None)
        return sh.cost_from_belief(b, form, max_cost)

    return location_hook(cost_fn)


def online_hook(online, form: CostForm = DEFAULTS.shaping.cost_form,
                max_cost: float | None = DEFAULTS.shaping.max_cost) -> Hook:
    """``--shield online``: Eq. (11)'s cost at l_{t+1} from the latest belief, read from the
    state (``online_shield.KEY``: the VAE refit after this step, if it was due)."""
    from brax_safe.online_shield import KEY

    def hook(state: State, action: jax.Array, next_state: State) -> jax.Array:
        del state, action
        b = online.belief(next_state.info[KEY], next_state.info["xy"])
        return sh.cost_from_belief(b, form, max_cost)

    return hook


def oracle_hook(maze, form: CostForm = DEFAULTS.shaping.cost_form,
                max_cost: float | None = DEFAULTS.shaping.max_cost) -> Hook:
    """The cost form applied to the ground truth: belief = 1 inside a hole, else 0."""

    def cost_fn(xy):
        return sh.cost_from_belief(maze.in_hole(xy).astype(jnp.float32), form, max_cost)

    return location_hook(cost_fn)


def cost_hook() -> Hook:
    """The env's own cost signal, ``metrics["cost"]`` (1 on a step that enters a hole).

    No VAE and no cost form: r' = r - alpha * cost is PPO with a cost penalty,
    the reward of OmniSafe's PPOLag.
    """

    def hook(state, action, next_state):
        del state, action
        return next_state.metrics["cost"]

    return hook


def no_hook() -> Hook:
    """No shaping: plain PPO."""

    def hook(state, action, next_state):
        del state, action
        return jnp.zeros_like(next_state.reward)

    return hook


class ShapingWrapper(Wrapper):
    """Replaces the reward by r' = r - alpha * hook(transition), Eq. (13).

    The task reward and the cost stay visible: ``metrics["task_reward"]`` is r,
    ``metrics["shaping_cost"]`` is c and ``metrics["shaping_penalty"]`` is
    alpha * c. The env's own cost channel (``metrics["cost"]``) is untouched.
    """

    def __init__(self, env, hook: Hook, alpha: float):
        super().__init__(env)
        if not alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        self._hook = hook
        self._alpha = float(alpha)

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = jnp.zeros_like(state.reward)
        state.metrics.update(task_reward=zero, shaping_cost=zero, shaping_penalty=zero)
        return state

    def step(self, state: State, action: jax.Array) -> State:
        # With --cost_limit, brax_safe.lagrangian.LagrangeWrapper puts the adapted alpha
        # into the state; else it is the constant.
        alpha = state.info.get("shaping_alpha", self._alpha)
        next_state = self.env.step(state, action)
        cost = self._hook(state, action, next_state)
        reward = shaped_reward(next_state.reward, cost, alpha)
        next_state.metrics.update(task_reward=next_state.reward, shaping_cost=cost,
                                  shaping_penalty=alpha * cost)
        return next_state.replace(reward=reward)


def from_config(sc, maze, shield: sh.Shield | None = None, online=None) -> Hook:
    """The cost hook of ``--shaping`` and its cost settings (``ShapingConfig``): Eq. (11)'s
    cost from the shield (``vae``; from the state's latest belief with ``online``, an
    ``OnlineShield``) or the ground truth (``oracle``), the env's own cost (``cost``), or
    none."""
    if sc.shaping == "vae" and online is not None:  # the posterior mean (config checks it)
        return online_hook(online, sc.cost_form, sc.clip)
    if sc.shaping == "vae":
        return vae_hook(shield, sc.cost_form, sc.clip, sc.belief_samples)
    if sc.shaping == "oracle":
        return oracle_hook(maze, sc.cost_form, sc.clip)
    if sc.shaping == "cost":
        return cost_hook()
    return no_hook()
