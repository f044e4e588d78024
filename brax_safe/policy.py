"""A trained policy to use outside ``train.py``: ``brax_safe.load_policy(run_dir)``.

    import jax, brax_safe
    policy, env = brax_safe.load_policy("runs/<run>")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(env.episode_length):
        state = step(state, policy(state))

The policy acts through the run's safety filter (its unsafe set from the checkpoint's
belief: the online shield's state saved with it, or the pretrained shield) unless
``filter=False``.
"""

from __future__ import annotations

import jax

from brax_safe import appo, layers, pipeline, runs
from brax_safe import shield as sh


def load_policy(run_dir: str, filter: bool = True, deterministic: bool | None = None):
    """``(policy, env)`` of the run's newest checkpoint that reads back.

    Args:
      run_dir: a run folder (``runs/<run>``).
      filter: act through the run's safety filter (when it has one).
      deterministic: True acts with the policy's mode, False samples it; by default, as the
        run's evals did (its ``--deterministic_eval``: sampled unless it was set).

    Returns:
      ``policy(state, key=None) -> action``, jitted, for one env state or a batch of them
      (``jax.vmap(env.reset)``); a sampled policy needs a fresh ``key`` at every call. And
      the env the run trained on (its maze and settings).

    Raises:
      runs.RunError: no run there, or none of its checkpoints reads back.
    """
    cfg, env = pipeline.prepare(pipeline.read_run_config(run_dir))
    if deterministic is None:
        deterministic = cfg.ppo.deterministic_eval
    folder = runs.RunDir(run_dir)
    restored = appo.restore_newest(folder, online=cfg.online_shield, set_aside=False)
    if restored is None:
        raise runs.RunError(f"{folder.path} has no complete checkpoint yet")
    shield = sh.load_shield(folder.shield_dir, env.maze) if cfg.needs_shield else None
    online = pipeline.make_online(env, cfg, folder, shield, restored) if shield else None
    lay = layers.build(cfg, env, shield, online)
    act = appo.make_inference(cfg.ppo, env.observation_size, env.action_size)(
        restored.params, deterministic=deterministic)
    safety = lay.filter if filter else None
    # The online filter reads its unsafe set from the shield's state: the checkpoint's.
    corners = (jax.numpy.asarray(online.store.state["corners"])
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

    def policy(state, key=None):
        if key is None and not deterministic:
            raise ValueError("load_policy: this policy samples its actions (the run's "
                             "evals did): pass a fresh key at every call, or load it with "
                             "deterministic=True")
        return act_filtered(state, jax.random.PRNGKey(0) if key is None else key)

    return policy, lay.env
