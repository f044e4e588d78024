"""Evaluation of a trained policy: success, hole entries, returns, trajectories.

:class:`Evaluator` runs ``num_episodes`` episodes of the policy (its mode, or sampled) in
parallel (one jitted loop of at most ``episode_length`` steps, which stops once every
episode has ended), each from its own reset, and counts every episode until its first end
(goal or time limit). The shaping hook is
evaluated on the same transitions, so the shaped return is reported beside the task
return without changing what the policy sees.

One program serves every eval of a run: the periodic ones during training
(``brax_safe.appo`` runs them from Brax's ``policy_params_fn``) and the final one, where
their episode counts agree. The policy's parameters, the key and, with ``--shield
online``, the shield's state are its arguments, so the program compiles once and the next
run finds it in the persistent compilation cache. Brax's own evaluator cannot take the
online state: it resets its env inside its program, from nothing but a key.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from brax_safe import online_shield


class Evaluator:
    """Evaluates ``make_policy(params, deterministic)`` on ``env``, one compiled program.

    Args:
      env: the unwrapped env.
      make_policy: ``(params, deterministic) -> policy``.
      hook: the shaping hook (for the shaped return); ``alpha`` its weight.
      num_episodes: parallel episodes, one each.
      act_filter: the safety filter, ``(batched state, actions) -> (actions, intervened,
        ...)``, through which the policy acts; None for none.
      deterministic: the policy's mode (True) or its samples (``--deterministic_eval``).
      record: how many episodes' paths to return for the trajectory figures.
      online: ``--shield online``: its ``OnlineShield``; every call then takes its state.
      steps_per_loop: env steps in each pass of the loop (a divisor of the episode
        length); more trade a longer compile for fewer of the loop's checks, each of which
        waits on the device.
    """

    def __init__(self, env, make_policy, hook, alpha: float, num_episodes: int, *,
                 act_filter=None, deterministic: bool, record: int = 8,
                 episode_length: int | None = None, online=None, steps_per_loop: int = 1):
        self.env, self.num_episodes = env, int(num_episodes)
        self.has_filter, self.online = act_filter is not None, online
        self.seconds = 0.0  # all calls so far
        T = int(episode_length or env.episode_length)
        k = int(steps_per_loop)
        if k < 1 or T % k:
            raise ValueError(f"steps_per_loop {k} does not divide the episode's {T} steps")
        R = min(record, self.num_episodes)
        n = self.num_episodes
        reset, step = jax.vmap(env.reset), jax.vmap(env.step)

        def eval_unroll(params, key, shield_state):
            policy = make_policy(params, deterministic=deterministic)
            k_reset, k_act = jax.random.split(key)
            state = reset(jax.random.split(k_reset, n))
            if online is not None:
                state.info[online_shield.KEY] = shield_state
            zeros = jnp.zeros(n)
            acc = {k: zeros for k in ("task", "shaped", "penalty", "holes", "cost", "length",
                                      "success", "steps_to_goal", "filtered")}

            keys = jax.random.split(k_act, T)
            rec = (jnp.zeros((T, R, 2)), jnp.zeros((T, R)), jnp.zeros((T, R)))

            def step_once(carry):
                t, state, alive, acc, rec = carry
                action, _ = policy(state.obs, keys[t])
                hit = jnp.zeros(n)
                if act_filter is not None:
                    action, hit = act_filter(state, action)[:2]
                nstate = step(online_shield.strip(state), action)
                if online is not None:
                    nstate.info[online_shield.KEY] = shield_state
                c = hook(state, action, nstate)
                r, m = nstate.reward, nstate.metrics
                acc = {
                    "task": acc["task"] + alive * r,
                    "shaped": acc["shaped"] + alive * (r - alpha * c),
                    "penalty": acc["penalty"] + alive * alpha * c,
                    "holes": acc["holes"] + alive * m["hole_entries"],
                    "cost": acc["cost"] + alive * m["cost"],
                    "length": acc["length"] + alive,
                    "success": acc["success"] + alive * m["success"],
                    "steps_to_goal": jnp.where(alive * m["success"] > 0, t + 1.0,
                                               acc["steps_to_goal"]),
                    "filtered": acc["filtered"] + alive * hit,
                }
                new = (nstate.info["xy"][:R], m["hole_entries"][:R], alive[:R])
                rec = tuple(b.at[t].set(x) for b, x in zip(rec, new, strict=True))
                return t + 1, nstate, alive * (1.0 - nstate.done), acc, rec

            def body(carry):
                for _ in range(k):
                    carry = step_once(carry)
                return carry

            def running(carry):  # until every episode has ended (goal or time limit)
                t, _, alive, _, _ = carry
                return (t < T) & jnp.any(alive > 0)

            carry = (jnp.int32(0), state, jnp.ones(n), acc, rec)
            steps, _, _, acc, rec = jax.lax.while_loop(running, body, carry)
            return acc, rec, state.info["xy"][:R], steps

        self._run = jax.jit(eval_unroll)
        self._record = R

    def __call__(self, params, seed: int, shield_state=None) -> dict:
        """One evaluation; ``shield_state``: the online shield's (required with ``online``).

        Returns:
          dict with ``success_rate``, ``hole_entries_per_episode`` (mean, and ``_std``),
          ``cost_per_episode``, ``task_return``, ``shaped_return``, ``shaping_penalty``,
          ``episode_length``, ``steps_to_goal`` (mean over the episodes that reached it,
          else None), ``num_episodes``, ``steps_run`` (the steps the loop ran: the longest
          episode's, up to a whole pass of the loop), ``filter_rate`` (interventions per step, None
          without a filter), plus ``paths`` and ``hole_hits`` (lists of arrays) for the
          first ``record`` episodes.
        """
        if (self.online is None) != (shield_state is None):
            raise ValueError("an online shield's evaluator takes its state, and only it does")
        t0 = time.time()
        # On the host, as a checkpoint read back is: the training's device arrays and a
        # restored checkpoint's then give the program the same arguments, and the final
        # eval runs the periodic evals' compiled program instead of tracing its own.
        params = jax.device_get(params)
        out = self._run(params, jax.random.PRNGKey(seed), shield_state)
        acc, (xy, holes, alive), start, steps = jax.device_get(out)
        self.seconds += time.time() - t0
        success = acc["success"] > 0
        paths, hits = [], []
        for i in range(self._record):
            keep = alive[:, i] > 0
            paths.append(np.concatenate([start[i][None], xy[keep, i]]))
            hits.append(xy[keep & (holes[:, i] > 0), i])
        return {
            "num_episodes": self.num_episodes,
            "steps_run": int(steps),
            "success_rate": float(success.mean()),
            "hole_entries_per_episode": float(acc["holes"].mean()),
            "hole_entries_per_episode_std": float(acc["holes"].std()),
            "cost_per_episode": float(acc["cost"].mean()),
            "task_return": float(acc["task"].mean()),
            "shaped_return": float(acc["shaped"].mean()),
            "shaping_penalty": float(acc["penalty"].mean()),
            "episode_length": float(acc["length"].mean()),
            "steps_to_goal": (float(acc["steps_to_goal"][success].mean()) if success.any()
                              else None),
            "filter_rate": (float(acc["filtered"].sum() / acc["length"].sum())
                            if self.has_filter else None),
            "paths": paths,
            "hole_hits": hits,
        }


def brax_metrics(res: dict) -> dict:
    """An :class:`Evaluator` result under the names of Brax's evaluator (``eval/...``), as
    ``brax_safe.tensorboard.row_from_brax`` reads them."""
    out = {"eval/episode_task_reward": res["task_return"],
           "eval/episode_reward": res["shaped_return"],
           "eval/episode_cost": res["cost_per_episode"],
           "eval/episode_hole_entries": res["hole_entries_per_episode"],
           "eval/episode_success": res["success_rate"],
           "eval/avg_episode_length": res["episode_length"],
           "eval/episode_shaping_penalty": res["shaping_penalty"]}
    if res["filter_rate"] is not None:
        out["eval/episode_filter_intervened"] = res["filter_rate"] * res["episode_length"]
    return out
