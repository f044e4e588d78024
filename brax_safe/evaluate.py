"""Evaluation of a trained policy: success, hole entries, returns, trajectories.

Runs ``num_episodes`` episodes of the policy (its mode, or sampled) in parallel (one
jitted ``lax.scan`` of ``episode_length`` steps), each from its own reset, and
counts every episode until its first end (goal or time limit). The shaping
hook is evaluated on the same transitions, so the shaped return is reported
beside the task return without changing what the policy sees.
"""

from __future__ import annotations

import numpy as np


def evaluate(env, make_policy, params, hook, alpha: float, num_episodes: int = 256,
             seed: int = 0, episode_length: int | None = None, record: int = 8,
             act_filter=None, deterministic: bool = True) -> dict:
    """Evaluates ``make_policy(params, deterministic)`` on ``env``.

    Args:
      env: the unwrapped env.
      hook: the shaping hook (for the shaped return); alpha its weight.
      num_episodes: parallel episodes, one each.
      record: how many episodes' paths to return for the trajectory figures.
      act_filter: the safety filter, ``(batched state, actions) -> (actions,
        intervened)``, through which the policy acts; None for none.
      deterministic: the policy's mode (True) or its samples (``--deterministic_eval``).

    Returns:
      dict with ``success_rate``, ``hole_entries_per_episode`` (mean, and
      ``_std``), ``task_return``, ``shaped_return``, ``episode_length``,
      ``steps_to_goal`` (mean over the episodes that reached it, else None),
      ``num_episodes``, ``filter_rate`` (interventions per step, None without
      a filter), plus ``paths`` and ``hole_hits`` (lists of arrays)
      for the first ``record`` episodes.
    """
    import jax
    import jax.numpy as jnp

    T = int(episode_length or env.episode_length)
    R = min(record, num_episodes)
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    # The parameters are an argument, not a constant of the program, so that a second
    # evaluation of the same config (the next run, --eval_only) finds it in the compilation
    # cache.
    @jax.jit
    def run(params, key):
        policy = make_policy(params, deterministic=deterministic)
        k_reset, k_act = jax.random.split(key)
        state = reset(jax.random.split(k_reset, num_episodes))
        zeros = jnp.zeros(num_episodes)
        acc = {"task": zeros, "shaped": zeros, "holes": zeros, "length": zeros,
               "success": zeros, "steps_to_goal": zeros, "filtered": zeros}

        def body(carry, xs):
            state, alive, acc = carry
            t, k = xs
            action, _ = policy(state.obs, k)
            hit = jnp.zeros(num_episodes)
            if act_filter is not None:
                action, hit = act_filter(state, action)
            nstate = step(state, action)
            c = hook(state, action, nstate)
            r = nstate.reward
            done = nstate.done
            acc = {
                "task": acc["task"] + alive * r,
                "shaped": acc["shaped"] + alive * (r - alpha * c),
                "holes": acc["holes"] + alive * nstate.metrics["hole_entries"],
                "length": acc["length"] + alive,
                "success": acc["success"] + alive * nstate.metrics["success"],
                "steps_to_goal": jnp.where(alive * nstate.metrics["success"] > 0, t + 1.0,
                                           acc["steps_to_goal"]),
                "filtered": acc["filtered"] + alive * hit,
            }
            rec = (nstate.info["xy"][:R], nstate.metrics["hole_entries"][:R], alive[:R])
            return (nstate, alive * (1.0 - done), acc), rec

        xs = (jnp.arange(T, dtype=jnp.float32), jax.random.split(k_act, T))
        (_, _, acc), rec = jax.lax.scan(body, (state, jnp.ones(num_episodes), acc), xs)
        return acc, rec, state.info["xy"][:R]

    acc, (xy, holes, alive), start = jax.device_get(run(params, jax.random.PRNGKey(seed)))
    success = acc["success"] > 0
    paths, hits = [], []
    for i in range(R):
        keep = alive[:, i] > 0
        paths.append(np.concatenate([start[i][None], xy[keep, i]]))
        hits.append(xy[keep & (holes[:, i] > 0), i])
    return {
        "num_episodes": int(num_episodes),
        "success_rate": float(success.mean()),
        "hole_entries_per_episode": float(acc["holes"].mean()),
        "hole_entries_per_episode_std": float(acc["holes"].std()),
        "task_return": float(acc["task"].mean()),
        "shaped_return": float(acc["shaped"].mean()),
        "episode_length": float(acc["length"].mean()),
        "steps_to_goal": float(acc["steps_to_goal"][success].mean()) if success.any() else None,
        "filter_rate": (float(acc["filtered"].sum() / acc["length"].sum())
                        if act_filter is not None else None),
        "paths": paths,
        "hole_hits": hits,
    }
