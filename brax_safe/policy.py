"""A trained policy to use outside ``train.py``: ``brax_safe.load_policy(run_dir)``.

    import jax, brax_safe
    policy, env = brax_safe.load_policy("runs/<run>")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for key in jax.random.split(jax.random.PRNGKey(1), env.episode_length):
        state = step(state, policy(state, key))

The policy acts through the run's safety filter (its unsafe set from the checkpoint's
belief: the online shield's state saved with it, or the pretrained shield) unless
``filter=False``. :func:`restore_run` gives the rest of a saved run (its layers, an
evaluator through them: ``python -m brax_safe.tools.render`` uses it).
"""

from __future__ import annotations

import dataclasses

import jax

from brax_safe import appo, layers, pipeline, runs
from brax_safe import shield as sh


@dataclasses.dataclass(frozen=True)
class RestoredRun:
    """A saved run at the checkpoint it hands over (:func:`restore_run`).

    Attributes:
      folder, cfg, env: the run folder, its config and its env.
      restored: the checkpoint (``appo.Restored``: parameters, step, online state).
      layers: the run's layers (``layers.Layers``), its online shield at that checkpoint.
      filter: whether the policy acts through the run's safety filter.
    """

    folder: runs.RunDir
    cfg: object
    env: object
    restored: appo.Restored
    layers: layers.Layers
    shield: sh.Shield | None
    filter: bool = True

    @property
    def shield_state(self):
        """The online shield's state at the checkpoint (None without one)."""
        return self.layers.online_state

    @property
    def belief_shield(self) -> sh.Shield | None:
        """The belief the policy acted under: the online shield's at the checkpoint, frozen,
        or the pretrained shield; None without a shield."""
        if self.layers.online is not None:
            return self.layers.online.to_shield(self.shield_state)
        return self.shield

    def evaluator(self, episodes: int, record: int = 8):
        """An evaluator of ``episodes`` episodes through the run's layers (the filter unless
        ``filter`` is False), its eval policy as the run's evals (``--deterministic_eval``)."""
        return self.layers.evaluator_for(self.cfg, episodes, filtered=self.filter,
                                         record=record)


def restore_run(run_dir: str, filter: bool = True, checkpoint: str | None = None,
                ) -> RestoredRun:
    """The run in ``run_dir`` at the checkpoint it hands over: ``checkpoint`` "best"
    (``runs.kept_step``) or "last" (the newest that reads back); by default the run's
    ``--policy_checkpoint``.

    Raises:
      runs.RunError: no run there, or none of its checkpoints reads back.
    """
    cfg, env = pipeline.prepare(runs.RunDir(run_dir).run_config())
    folder = runs.RunDir(run_dir)
    pick = appo.restore_policy(folder, online=cfg.online_shield,
                               which=checkpoint or cfg.eval.policy_checkpoint,
                               cost_limit=cfg.shaping.cost_limit, say=lambda _: None)
    if pick is None:
        raise runs.RunError(f"{folder.path} has no complete checkpoint yet")
    restored = pick[0]
    shield = sh.load_shield(folder.shield_dir, env.maze) if cfg.needs_shield else None
    online, state = (layers.make_online(env, cfg, folder, shield, restored) if shield
                     else (None, None))
    return RestoredRun(folder, cfg, env, restored,
                       layers.build(cfg, env, shield, online, state), shield, filter)


def load_policy(run_dir: str, filter: bool = True, deterministic: bool | None = None,
                checkpoint: str | None = None):
    """``(policy, env)`` of the checkpoint the run hands over (:func:`restore_run`).

    Args:
      run_dir: a run folder (``runs/<run>``).
      filter: act through the run's safety filter (when it has one).
      checkpoint: "best" or "last" (:func:`restore_run`); by default the run's
        ``--policy_checkpoint`` (best).
      deterministic: True acts with the policy's mode, False samples it; by default, as the
        run's evals did (its ``--deterministic_eval``: sampled unless it was set).

    Returns:
      ``policy(state, key=None) -> action``, jitted, for one env state or a batch of them
      (``jax.vmap(env.reset)``); a sampled policy needs a fresh ``key`` at every call. And
      the env the run trained on (its maze and settings).

    Raises:
      runs.RunError: no run there, or none of its checkpoints reads back.
    """
    run = restore_run(run_dir, filter, checkpoint)
    cfg, env, lay = run.cfg, run.env, run.layers
    if deterministic is None:
        deterministic = cfg.ppo.deterministic_eval
    act = appo.make_inference(cfg.ppo, env.observation_size, env.action_size)(
        run.restored.params, deterministic=deterministic)
    safety = lay.filter if filter else None
    # The online filter reads its unsafe set from the shield's state: the checkpoint's.
    corners = (jax.numpy.asarray(lay.online_state.corners)
               if safety is not None and safety.online is not None else None)

    @jax.jit
    def act_filtered(state, key):
        action, _ = act(state.obs, key)
        if safety is None:
            return action
        qpos, qvel = state.pipeline_state.qpos, state.pipeline_state.qvel
        if qpos.ndim == 1:
            return safety.filter_one(qpos, qvel, action, corners)[0]
        return jax.vmap(lambda q, v, a: safety.filter_one(q, v, a, corners)[0])(
            qpos, qvel, action)

    return Policy(act_filtered, deterministic), lay.env


class Policy:
    """A run's policy (:func:`load_policy`): ``policy(state, key=None) -> action`` on Brax
    env states, and :meth:`for_gym` on a ``brax_safe.gym`` env's observations."""

    def __init__(self, act, deterministic: bool):
        self._act, self.deterministic = act, deterministic

    def __call__(self, state, key=None):
        if key is None and not self.deterministic:
            raise ValueError("load_policy: this policy samples its actions (the run's "
                             "evals did): pass a fresh key at every call, or load it with "
                             "deterministic=True")
        return self._act(state, jax.random.PRNGKey(0) if key is None else key)

    def for_gym(self, env, seed: int = 0):
        """``act(obs) -> action`` (numpy) for ``env``, a ``brax_safe.gym`` env (one or a
        batch; its Gymnasium adapter, or ``gymnasium.make``'s env of it): the action of
        the state the env holds, whose observation ``obs`` is, through the run's filter,
        which needs the robot's position and velocity as well. A sampled policy draws its
        noise from ``seed``'s stream."""
        import numpy as np

        unwrapped = env.unwrapped
        safe = getattr(unwrapped, "safe", unwrapped)  # SafeMazeEnv, under any wrapper
        key = [jax.random.PRNGKey(seed)]

        def act(obs):
            state = safe.state
            if state is None:
                raise RuntimeError("for_gym: reset the env first")
            if not np.allclose(np.asarray(state.obs).reshape(np.shape(obs)), obs, atol=1e-5):
                raise ValueError("for_gym: obs is not the observation the env holds (pass "
                                 "the last one its reset or step returned)")
            key[0], k = jax.random.split(key[0])
            a = np.asarray(self._act(state, k))
            return a if safe.num_envs is not None else a[0]

        return act
