"""APPO's trainer in-process: the plain-PPO and oracle variants, checkpoints -> same actions.

These are also the tiny ``ppo.train`` runs on the env that need
``brax_safe._compat`` on jax >= 0.10 (``tests/test_compat.py`` shows brax
failing without it).
"""

import json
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


@pytest.mark.parametrize("row_written", [True, False])
def test_resume_writer_restores_the_checkpoints_eval_that_tensorboard_lost(tmp_path, row_written):
    """A kill can land after the checkpoint at step 1536 completed but before
    tensorboardX's worker thread put that eval on disk. The resumed curve must
    hold it once, and drop what the killed run logged after the checkpoint."""
    from tensorboard.backend.event_processing import event_accumulator

    from brax_safe import cli

    run = tmp_path / "run"
    w = tb.Writer(str(run))
    for s in (0, 512, 1024, 2048):  # 1536 never reached the disk; 2048 came after it
        w.scalars(s, {tb.EVAL_SUCCESS: s / 4096})
    w.close()
    with open(run / "metrics.jsonl", "w") as f:
        for s in (0, 512, 1024, 1536) if row_written else (0, 512, 1024):
            f.write(json.dumps({"step": s, "wall_s": 1.0, tb.EVAL_SUCCESS: s / 4096}) + "\n")
    for s in (1024, 1536):
        os.makedirs(run / "checkpoints" / f"{s:012d}")
        appo.mark_complete(str(run / "checkpoints" / f"{s:012d}"), s, {})

    cli.open_writer(str(run), resume=True).close()

    acc = event_accumulator.EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    got = [(e.step, e.value) for e in acc.Scalars(tb.EVAL_SUCCESS)]
    # Without the row in metrics.jsonl the resumed run's first eval logs 1536.
    want = [0, 512, 1024, 1536] if row_written else [0, 512, 1024]
    assert [s for s, _ in got] == want
    assert got[-1][1] == pytest.approx(want[-1] / 4096)
