"""APPO's trainer in-process: the plain-PPO and oracle variants, checkpoints -> same actions.

These are also the tiny ``ppo.train`` runs on the env that need
``brax_safe._compat`` on jax >= 0.10 (``tests/test_compat.py`` shows brax
failing without it).
"""

import inspect
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import brax_safe  # noqa: F401  (the jax patch brax's PPO needs)
import envs
from brax_safe import appo, episode_sums, report, runs, shaping
from brax_safe import tensorboard as tb
from brax_safe.config import DEFAULTS, resolve

ITER = 16 * 8 * 4  # batch_size x unroll_length x num_minibatches
TINY_PPO = dict(num_timesteps=2 * ITER, num_envs=8, episode_length=100, batch_size=16,
                num_minibatches=4, unroll_length=8, num_updates_per_batch=1, num_evals=3,
                num_eval_envs=4)



@pytest.fixture(scope="module")
def tiny_env():
    return envs.PointMazeHoles("tiny", episode_length=100)


@pytest.mark.parametrize("row_written", [True, False])
def test_resume_writer_restores_the_checkpoints_eval_that_tensorboard_lost(tmp_path, row_written):
    """A kill can land after the checkpoint at step 1536 completed but before
    tensorboardX's worker thread put that eval on disk. The resumed curve must
    hold it once, and drop what the killed run logged after the checkpoint."""
    from tensorboard.backend.event_processing import event_accumulator

    run = tmp_path / "run"
    w = tb.Writer(str(run))
    for s in (0, 512, 1024, 2048):  # 1536 never reached the disk; 2048 came after it
        w.scalars(s, {tb.EVAL_SUCCESS: s / 4096})
    w.close()
    with open(run / "metrics.jsonl", "w") as f:
        for s in (0, 512, 1024, 1536) if row_written else (0, 512, 1024):
            f.write(json.dumps({"step": s, "wall_s": 1.0, tb.EVAL_SUCCESS: s / 4096}) + "\n")
    folder = runs.RunDir(str(run))
    for s in (1024, 1536):
        os.makedirs(folder.checkpoint_path(s))
        folder.mark_complete(s, {})

    report.Reporter(folder, resume=True).close()

    acc = event_accumulator.EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    got = [(e.step, e.value) for e in acc.Scalars(tb.EVAL_SUCCESS)]
    # Without the row in metrics.jsonl the resumed run's first eval logs 1536.
    want = [0, 512, 1024, 1536] if row_written else [0, 512, 1024]
    assert [s for s, _ in got] == want
    assert got[-1][1] == pytest.approx(want[-1] / 4096)


def test_the_episode_sums_patch_is_for_this_brax_and_refuses_another():
    """The loss wrap (brax_safe.episode_sums) is installed only for the whole call, and
    on a brax it was not written for it stops with one line. That it reaches Brax's
    training step is shown by the totals of every training test (the direct count in
    test_plain_ppo_trains_counts_every_hole...)."""
    from brax.training.agents.ppo import losses as ppo_losses

    from brax_safe.config import ConfigError

    episode_sums.check_brax_version()  # the installed one
    with pytest.raises(ConfigError, match="pip install brax==0.14.2"):
        episode_sums.check_brax_version("0.15.0")
    # Its third positional parameter is the data the wrap reads.
    assert list(inspect.signature(ppo_losses.compute_ppo_loss).parameters)[2] == "data"
    base = ppo_losses.compute_ppo_loss
    with episode_sums.summing_training_episodes():
        assert ppo_losses.compute_ppo_loss is not base
    assert ppo_losses.compute_ppo_loss is base


def test_nan_guard_stops_without_writing_that_checkpoint(tiny_env, tmp_path):
    """A non-finite eval metric or parameter stops training (NonFiniteError); the
    checkpoint of that epoch is not written and the last good one stays the resume point."""
    cfg = resolve(DEFAULTS.replace(**TINY_PPO), "cpu").ppo
    run = runs.RunDir(str(tmp_path))
    logger = appo.CheckpointGuard(run, cfg, tiny_env.observation_size, tiny_env.action_size)
    from brax.training.acme import running_statistics

    net = cfg.network_factory()(tiny_env.observation_size, tiny_env.action_size,
                                preprocess_observations_fn=running_statistics.normalize)
    key = jax.random.PRNGKey(0)
    params = (running_statistics.init_state(jnp.zeros(tiny_env.observation_size)),
              net.policy_network.init(key), net.value_network.init(key))
    totals = appo.TrainingTotals()
    good = {"step": ITER, "wall_s": 1.0, tb.LOSS_TOTAL: 0.5, tb.EVAL_SUCCESS: 0.0,
            tb.EVAL_HOLE_ENTRIES: 0.0, tb.EVAL_TASK_RETURN: 1.0}
    logger.on_params(ITER, params)
    logger.on_eval(ITER, good, totals)
    assert [s for s, _ in run.checkpoints()] == [ITER]
    # A non-finite loss at the next eval.
    logger.on_params(2 * ITER, params)
    with pytest.raises(appo.NonFiniteError, match="last good checkpoint is step 512"):
        logger.on_eval(2 * ITER, {**good, "step": 2 * ITER, tb.LOSS_VALUE: float("nan")},
                       totals)
    assert [s for s, _ in run.checkpoints()] == [ITER]
    assert not os.path.exists(run.checkpoint_path(2 * ITER))
    # Non-finite parameters: never saved.
    bad = jax.tree_util.tree_map(lambda x: x * jnp.nan, params)
    logger.on_params(3 * ITER, bad)
    assert not os.path.exists(run.checkpoint_path(3 * ITER))
    with pytest.raises(appo.NonFiniteError, match="parameters"):
        logger.on_eval(3 * ITER, {**good, "step": 3 * ITER}, totals)
    assert run.latest_checkpoint()[0] == ITER


HOLEY = """
1 1 1 1 1
1 H H H 1
1 H R H 1
1 H H G 1
1 1 1 1 1
"""


def test_plain_ppo_trains_counts_every_hole_and_its_checkpoint_acts_as_trained(
        tmp_path, monkeypatch):
    """One training (the hooks' trainings: test_multidevice, the CLI tests).

    totals.hole_entries counts every hole entered in training, episodes
    still running at the end included: a host callback in the training env
    counts them directly. The last checkpoint, loaded, acts as the trained
    parameters do. Each program compiles once: the second epoch and its
    eval compile nothing, and the step-0 eval shares the later evals'
    program. (Before brax_safe._compat gave the initial state the trained
    state's dtypes and layout, the training epoch and Brax's eval compiled
    again in the second epoch; before wrappers.PlacedReset, the step-0 eval
    compiled a program of its own.)"""
    from envs.maze import parse_maze

    seen = []

    class Counting(envs.PointMazeHoles):
        def step(self, state, action):
            nstate = super().step(state, action)
            jax.debug.callback(lambda h: seen.append(float(np.sum(h))),
                               nstate.metrics["hole_entries"])
            return nstate

    assert hasattr(jax, "device_put_replicated")  # brax_safe._compat, or ppo.train fails
    maze = parse_maze(HOLEY, source="holey")
    env = Counting(maze, episode_length=100)
    cfg = resolve(DEFAULTS.replace(**TINY_PPO), "cpu").ppo  # 2 epochs of 1 iteration
    run = runs.RunDir(str(tmp_path))
    logger = appo.CheckpointGuard(run, cfg, env.observation_size, env.action_size)
    lowered, at_eval = [], {}  # programs lowered (cache hit or not), and their count at evals

    def count(event, duration, fun_name="", **kw):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(fun_name)

    def on_eval(step, row, totals):
        at_eval[step] = len(lowered)
        logger.on_eval(step, row, totals)

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        result = appo.train(env, shaping.no_hook(), 0.0, cfg, on_params=logger.on_params,
                            on_eval=on_eval,
                            eval_env=envs.PointMazeHoles(maze, episode_length=100))
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    total = cfg.total_steps()
    assert result.final_step == total
    history = run.history()
    assert [r["step"] for r in history] == [0, total // 2, total]
    assert at_eval[total // 2] > at_eval[0] > 0  # the first epoch built its programs
    assert at_eval[total] == at_eval[total // 2], lowered[at_eval[total // 2]:]  # epoch 2
    assert sum("generate_eval_unroll" in n for n in lowered) == 1, lowered  # Brax's eval
    assert np.isfinite(history[-1][tb.LOSS_TOTAL])
    direct = sum(seen)
    assert direct > 0, "the test needs some hole entries"
    # 1024 steps of 8 envs: 128 each, so every env's second episode is still
    # running at the end, and only a per-step count sees its holes.
    assert isinstance(result.totals.hole_entries, int)  # a count, not a float32 mean
    assert result.totals.hole_entries == round(direct)
    assert result.totals.steps == total
    assert result.totals.cost_rate == pytest.approx(direct / total, rel=1e-4)
    # The checkpoint, once loaded, gives the same actions as the trained params.
    (step, path), = run.checkpoints()[-1:]
    params, meta = appo.load_checkpoint(path)
    make_policy = appo.make_inference(cfg, env.observation_size, env.action_size)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, env.observation_size))
    a_loaded, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(1))
    a_trained, _ = result.make_policy(result.params, deterministic=True)(
        obs, jax.random.PRNGKey(1))
    np.testing.assert_allclose(np.asarray(a_loaded), np.asarray(a_trained), atol=1e-6)
    assert step == total and meta["step"] == step
    assert not bool(jnp.all(a_loaded == 0))
    # A relative path works too (Orbax itself refuses one).
    monkeypatch.chdir(tmp_path)
    rel, _ = appo.load_checkpoint(os.path.relpath(path, tmp_path))
    np.testing.assert_array_equal(np.asarray(jax.tree_util.tree_leaves(rel)[0]),
                                  np.asarray(jax.tree_util.tree_leaves(params)[0]))
