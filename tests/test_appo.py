"""APPO's trainer in-process: the plain-PPO and oracle variants, checkpoints -> same actions.

These are also the tiny ``ppo.train`` runs on the env that need
``brax_safe._compat`` on jax >= 0.10 (``tests/test_compat.py`` shows brax
failing without it).
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import brax_safe  # noqa: F401  (the jax patch brax's PPO needs)
import envs
from brax_safe import appo, shaping
from brax_safe import tensorboard as tb

ITER = 16 * 8 * 4  # batch_size x unroll_length x num_minibatches


@pytest.fixture(scope="module")
def tiny_env():
    return envs.PointMazeHoles("tiny", episode_length=100)


@pytest.mark.parametrize("which", ["none", "oracle"])
def test_plain_ppo_and_oracle_variants_train(tiny_env, tmp_path, monkeypatch, which):
    hook = shaping.no_hook() if which == "none" else shaping.oracle_hook(tiny_env.maze)
    cfg = appo.PPOConfig(num_timesteps=2 * ITER, num_envs=8, episode_length=100,
                         batch_size=16, num_minibatches=4, unroll_length=8,
                         num_updates_per_batch=1, num_evals=3, num_eval_envs=4)

    class Sink:
        def scalars(self, *a):
            pass

        def flush(self):
            pass

    import jax as _jax

    assert hasattr(_jax, "device_put_replicated")  # brax_safe._compat, or ppo.train fails
    result = appo.train(tiny_env, hook, 0.1, cfg, str(tmp_path), Sink())
    assert result.final_step == 2 * ITER
    assert len(result.history) == 3
    assert all(np.isfinite(r[tb.LOSS_TOTAL]) for r in result.history[1:])
    # A checkpoint, once loaded, gives the same actions as the trained params.
    (step, path), = appo.list_checkpoints(str(tmp_path / "checkpoints"))[-1:]
    params, meta = appo.load_checkpoint(path)
    make_policy = appo.make_inference(cfg, tiny_env.observation_size, tiny_env.action_size)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, tiny_env.observation_size))
    a_loaded, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(1))
    a_trained, _ = result.make_policy(result.params, deterministic=True)(
        obs, jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(a_loaded), np.asarray(a_trained), atol=1e-6)
    assert step == 2 * ITER and meta["step"] == step
    assert not bool(jnp.all(a_loaded == 0))
    # A relative path works too (Orbax itself refuses one).
    monkeypatch.chdir(tmp_path)
    rel, _ = appo.load_checkpoint(os.path.relpath(path, tmp_path))
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(rel)[0]),
                                  np.asarray(jax.tree_util.tree_leaves(params)[0]))
