"""The training wrapper stack: Vmap -> [OnlineShield] -> [SafetyFilter] -> Shaping -> Episode
-> [Lagrange] -> FreshStartAutoReset -> StepTotals.

Brax's ``envs.training.wrap`` with these changes, handed to ``ppo.train`` as its
``wrap_env_fn`` (:func:`make_wrap_env_fn`, no fork of Brax): the online shield, the safety
filter and the shaping hook (Eq. 13) right after the vmap, so each sees the whole batch
once per step; :class:`FreshStartAutoReset` in place of Brax's ``AutoResetWrapper``, which
would replay each env's first start forever; :class:`StepTotals` outermost, so the
trainer's batch carries each step's hole entries and interventions (exact training totals).
The periodic evals run through ``brax_safe.evaluate.Evaluator`` instead.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper
from brax.envs.wrappers import training as brax_training

from brax_safe import curriculum, online_shield
from brax_safe.brax_adapter import PMAP_AXIS


class FreshStartAutoReset(Wrapper):
    """Auto-reset with a new start pose (position noise and heading) every episode.

    Works on the batched state (outside the vmap). The env must offer the two
    jittable, unbatched methods of ``envs.MazeEnv``: ``start_qpos(rng)`` and
    ``place(state, qpos)``. Each env carries its own key in
    ``info["reset_key"]``, split at each of its resets, inside the jitted step,
    as MuJoCo Playground's envs do with their own auto-reset.

    With ``curriculum`` (a ``brax_safe.curriculum.StartCurriculum``), the starts are the
    curriculum's, and its state (``info[curriculum.KEY]``) counts the episodes that end,
    over ``axis_name``'s devices.

    With ``stagger`` (the time limit, ``--stagger_episodes``), each env's first episode
    starts at a random step of it, so that the batch's episodes are spread over the time
    limit instead of all running in step (legged_gym's ``init_at_random_ep_len``): with
    thousands of envs and a few time limits' worth of steps each, every PPO iteration
    would otherwise see one narrow slice of episode time.
    """

    def __init__(self, env, curriculum=None, axis_name: str | None = None,
                 stagger: int | None = None):
        super().__init__(env)
        self.curriculum, self.axis_name, self.stagger = curriculum, axis_name, stagger

    def _starts(self, state: State, keys: jax.Array, done: jax.Array) -> jax.Array:
        """The next start poses [B, 3]: the env's at R, or the curriculum's (whose state
        then notes the start of each env in ``done``)."""
        base = self.env.unwrapped
        if self.curriculum is None:
            return jax.vmap(base.start_qpos)(keys)
        c = state.info[curriculum.KEY]
        qpos, moves = self.curriculum.starts(c, keys, base.start_qpos)
        state.info[curriculum.KEY] = self.curriculum.started(c, done, moves)
        return qpos

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["reset_key"] = jax.vmap(lambda k: jax.random.fold_in(k, 0x5eed))(rng)
        if self.stagger:  # each env's first episode ends at its own point of the time limit
            done_at = jax.vmap(lambda k: jax.random.randint(
                jax.random.fold_in(k, 0x57a9), (), 0, self.stagger))(rng)
            state.info["steps"] = done_at.astype(state.info["steps"].dtype)
        if self.curriculum is None:
            return state
        state.info[curriculum.KEY] = self.curriculum.initial(rng.shape[0])
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 0xc0de))(rng)
        qpos = self._starts(state, keys, jnp.ones(rng.shape[0], bool))
        placed = jax.vmap(self.env.unwrapped.place)(online_shield.strip(state), qpos)
        info = dict(state.info, start_qpos=placed.info["start_qpos"], xy=placed.info["xy"])
        return state.replace(pipeline_state=placed.pipeline_state, obs=placed.obs, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:
            state.info["steps"] = jnp.where(state.done, jnp.zeros_like(state.info["steps"]),
                                            state.info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        base = self.env.unwrapped
        keys = jax.vmap(jax.random.split)(state.info["reset_key"])
        done = state.done > 0
        if self.curriculum is not None:  # the episodes that end now count first
            state.info[curriculum.KEY] = self.curriculum.update(
                state.info[curriculum.KEY], done, done & (state.metrics["success"] > 0),
                self.axis_name)
        qpos = self._starts(state, keys[:, 1], done)
        placed = jax.vmap(base.place)(online_shield.strip(state), qpos)

        def where_done(new, old):
            d = jnp.reshape(done, done.shape + (1,) * (old.ndim - done.ndim))
            return jnp.where(d, new, old)

        info = dict(state.info)
        for k in ("start_qpos", "xy"):
            info[k] = where_done(placed.info[k], state.info[k])
        info["reset_key"] = where_done(keys[:, 0], state.info["reset_key"])
        return state.replace(
            pipeline_state=jax.tree.map(where_done, placed.pipeline_state, state.pipeline_state),
            obs=where_done(placed.obs, state.obs), info=info)


#: Per-step values that :class:`StepTotals` exposes to the trainer's batch.
STEP_METRICS = ("hole_entries", "cost", "filter_intervened", "filter_memory_onset")


class StepTotals(Wrapper):
    """Puts this step's value of a few metrics into ``info["episode_metrics"]["step_<name>"]``.

    Brax's PPO keeps ``episode_metrics`` of every transition in its training
    batch (``state_extras``); the ``EpisodeWrapper`` sums only the metric keys
    and leaves these alone, so they hold the step's own value. Summed over
    the batch (``brax_safe.episode_sums``) they count every hole entered and
    every filter intervention in training, those of episodes still running
    at the end included, not only those of finished episodes.
    """

    def _put(self, state: State, zero: bool) -> State:
        em = dict(state.info["episode_metrics"])
        for name in STEP_METRICS:
            if name in state.metrics:
                v = state.metrics[name]
                em[f"step_{name}"] = jnp.zeros_like(v) if zero else v
        state.info["episode_metrics"] = em
        return state

    def reset(self, rng: jax.Array) -> State:
        return self._put(self.env.reset(rng), zero=True)

    def step(self, state: State, action: jax.Array) -> State:
        return self._put(self.env.step(state, action), zero=False)


def make_wrap_env_fn(hook, alpha: float, safety_layer=None, lagrange=None, online=None,
                     start_curriculum=None, stagger: bool = False, online_start=None):
    """A ``wrap_env_fn`` for ``ppo.train``.

    Vmap -> [``online``] -> [``safety_layer``] -> Shaping -> Episode -> [``lagrange``]
    -> FreshStartAutoReset -> StepTotals; ``safety_layer`` is a
    ``safety_filter.SafetyFilter`` (its ``wrap(env)`` goes right after the vmap) or None;
    ``lagrange`` is ``env -> env`` (a ``lagrangian.LagrangeWrapper`` right after the
    episode wrapper, where a finished episode's cost is known) or None; ``online`` is an
    ``online_shield.OnlineShield`` (its wrapper right after the vmap, learning from every
    step of every device, its resets from ``online_start``) or None; ``start_curriculum`` is a
    ``curriculum.StartCurriculum`` for the training episodes' starts, or None;
    ``stagger``: the first episodes end at random points of the time limit
    (:class:`FreshStartAutoReset`).
    """
    from brax_safe.shaping import ShapingWrapper

    def wrap(env, episode_length: int = 1000, action_repeat: int = 1,
             randomization_fn=None):
        if randomization_fn is None:
            env = brax_training.VmapWrapper(env)
        else:
            env = brax_training.DomainRandomizationVmapWrapper(env, randomization_fn)
        if online is not None:
            env = online.wrap(env, training=True, axis_name=PMAP_AXIS, start=online_start)
        if safety_layer is not None:
            env = safety_layer.wrap(env)
        env = ShapingWrapper(env, hook, alpha)
        env = brax_training.EpisodeWrapper(env, episode_length, action_repeat)
        if lagrange is not None:
            env = lagrange(env)
        return StepTotals(FreshStartAutoReset(env, start_curriculum, axis_name=PMAP_AXIS,
                                              stagger=episode_length if stagger else None))

    return wrap
