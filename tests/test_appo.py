"""APPO's trainer in-process: the checkpoint guard, the resume writer, the loss patch.

The trainer's own end-to-end promises (every hole counted, each program compiled
once, checkpoints that act as trained) are test_multidevice's, on two devices.
"""

import inspect
import json
import os
import shutil

import jax
import jax.numpy as jnp
import pytest

import envs
from brax_safe import appo, episode_sums, report, runs
from brax_safe import tensorboard as tb
from brax_safe.config import DEFAULTS, resolve

ITER = 16 * 8 * 4  # batch_size x unroll_length x num_minibatches
TINY_PPO = dict(num_timesteps=2 * ITER, num_envs=8, episode_length=100, batch_size=16,
                num_minibatches=4, unroll_length=8, num_updates_per_batch=1, num_evals=3,
                num_eval_envs=4)



@pytest.fixture(scope="module")
def tiny_env():
    return envs.PointMazeHoles("tiny", episode_length=100)


#: A finite eval row at step ITER, as appo.train hands the checkpoint guard one.
GOOD_ROW = {"step": ITER, "wall_s": 1.0, tb.LOSS_TOTAL: 0.5, tb.EVAL_SUCCESS: 0.0,
            tb.EVAL_HOLE_ENTRIES: 0.0, tb.EVAL_TASK_RETURN: 1.0}


def _guard(env, folder):
    """``(run folder, CheckpointGuard, freshly initialised (normaliser, policy, value))``
    for TINY_PPO's networks on ``env``."""
    from brax.training.acme import running_statistics

    cfg = resolve(DEFAULTS.replace(**TINY_PPO), "cpu").ppo
    run = runs.RunDir(str(folder))
    guard = appo.CheckpointGuard(run, cfg, env.observation_size, env.action_size)
    net = cfg.network_factory()(env.observation_size, env.action_size,
                                preprocess_observations_fn=running_statistics.normalize)
    key = jax.random.PRNGKey(0)
    params = (running_statistics.init_state(jnp.zeros(env.observation_size)),
              net.policy_network.init(key), net.value_network.init(key))
    return run, guard, params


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

    report.Reporter(folder, resume_step=folder.latest_checkpoint()[0]).close()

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

    from brax_safe import brax_adapter
    from brax_safe.config import ConfigError

    brax_adapter.check()  # the installed one
    with pytest.raises(ConfigError, match="pip install brax==0.14.2"):
        brax_adapter.check("0.15.0")
    # Its third positional parameter is the data the wrap reads.
    assert list(inspect.signature(ppo_losses.compute_ppo_loss).parameters)[2] == "data"
    base = ppo_losses.compute_ppo_loss
    with episode_sums.summing_training_episodes():
        assert ppo_losses.compute_ppo_loss is not base
    assert ppo_losses.compute_ppo_loss is base


def test_nan_guard_stops_without_writing_that_checkpoint(tiny_env, tmp_path):
    """A non-finite eval metric or parameter stops training (NonFiniteError); the
    checkpoint of that epoch is not written and the last good one stays the resume point."""
    run, logger, params = _guard(tiny_env, tmp_path)
    totals, good = appo.TrainingTotals(), GOOD_ROW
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


def test_a_failing_checkpoint_write_raises_and_keeps_the_earlier_checkpoints(
        tiny_env, tmp_path, monkeypatch):
    """A full disk while a checkpoint is written (the write fails): the guard raises
    RunWriteError naming the step and the reason (train.py's exit 4: test_cli_features),
    and the checkpoint before stays complete, the newest that a resume reads back."""
    import errno

    from brax.training.agents.ppo import checkpoint as ppo_ckpt

    run, logger, params = _guard(tiny_env, tmp_path)
    logger.on_params(ITER, params)
    logger.on_eval(ITER, GOOD_ROW, appo.TrainingTotals())

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ppo_ckpt, "save", full)
    with pytest.raises(runs.RunWriteError, match="checkpoint 1,024 could not be written "
                                                 r"\(.*No space left on device"):
        logger.on_params(2 * ITER, params)
    assert [s for s, _ in run.checkpoints()] == [ITER]
    assert appo.restore_newest(run, online=False, say=print).step == ITER


def _row(step, success, cost):
    return {"step": step, tb.EVAL_SUCCESS: success, tb.EVAL_COST: cost}


def test_the_kept_checkpoint_is_the_best_periodic_eval_and_with_d_the_cmdps():
    """``--policy_checkpoint best`` (``runs.kept_step``): without d, the highest success
    less holes per episode, a tie to the later checkpoint, a row without a checkpoint
    never; with d (Eq. 2), the best success of those within d, else the lowest cost."""
    rows = [_row(0, 0.0, 0.0), _row(1, 0.9, 0.5), _row(2, 0.8, 0.0), _row(3, 0.8, 0.0),
            _row(4, 1.0, 0.0)]
    assert runs.kept_step(rows, [1, 2, 3])[0] == 3  # 0.8 - 0 twice: the later; 4 unsaved
    assert runs.kept_step(rows, [1, 2, 3, 4])[0] == 4
    assert runs.kept_step(rows, [1, 2, 3], cost_limit=0.6)[0] == 1  # 0.9 within d
    assert runs.kept_step(rows, [1, 2, 3], cost_limit=0.1)[0] == 3
    step, why = runs.kept_step([_row(1, 1.0, 0.5), _row(2, 0.2, 0.3)], [1, 2], 0.1)
    assert step == 2 and "none has eval cost at most d = 0.1" in why
    assert runs.kept_step(rows, [7]) is None and runs.kept_step([], [1]) is None


def test_the_kept_checkpoint_loads_and_a_damaged_one_gives_way_to_the_newest(
        tiny_env, tmp_path):
    """``appo.restore_policy``: the best periodic eval's checkpoint, ``last`` the newest;
    where the best does not read back, one line and the newest."""
    run, logger, params = _guard(tiny_env, tmp_path)
    for i, success in ((1, 0.9), (2, 0.5)):
        logger.on_params(i * ITER, params)
        logger.on_eval(i * ITER, {**GOOD_ROW, "step": i * ITER, tb.EVAL_SUCCESS: success},
                       appo.TrainingTotals())
    restored, why = appo.restore_policy(run, online=False)
    assert restored.step == ITER and "(0.900 - 0.000)" in why
    assert appo.restore_policy(run, online=False, which="last")[0].step == 2 * ITER
    for name in os.listdir(run.checkpoint_path(ITER)):
        if name != runs.CHECKPOINT_META:
            p = os.path.join(run.checkpoint_path(ITER), name)
            shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
    said = []
    restored, why = appo.restore_policy(run, online=False, say=said.append)
    assert restored.step == 2 * ITER and why == "the newest"
    assert len(said) == 1 and "checkpoint 512" in said[0] and "does not read back" in said[0]


def test_the_epoch_loop_hands_on_the_state_read_from_brax_after_each_epoch(monkeypatch):
    """After an epoch the loop reads the carried state (the online shield's, the
    curriculum's reach) out of Brax's env state once, hands it to ``on_params`` with the
    parameters, and the eval of that epoch acts with it; at step 0 the eval acts with the
    state training starts from. Without carried state Brax's env state is never read."""
    import numpy as np

    from brax_safe import brax_adapter, curriculum, online_shield

    evals = []

    class Evaluator:
        seconds = 0.0

        def __call__(self, params, seed, state):
            evals.append((params, state))
            return {"task_return": 1.0, "shaped_return": 1.0, "cost_per_episode": 0.0,
                    "hole_entries_per_episode": 0.0, "success_rate": 1.0,
                    "episode_length": 10.0, "shaping_penalty": 0.0, "filter_rate": None}

    after = {online_shield.KEY: {"n_unsafe": np.array([5, 5])},  # one copy per device
             curriculum.KEY: {"reach": np.array([[2.5, 2.5]])}}
    reads = []
    monkeypatch.setattr(brax_adapter, "carried_env_state",
                        lambda: reads.append(1) or type("S", (), {"info": after})())
    handed = []
    loop = appo.EpochLoop(
        evaluator=Evaluator(), alpha=0.0, seed=0, start_step=0, epoch_steps=10,
        sum_scale=1, totals=appo.TrainingTotals(),
        carried=appo.Carried(online={"n_unsafe": np.array(0)}, reach=1.0),
        on_params=lambda step, params, carried: handed.append((step, params, carried)),
        on_eval=lambda step, row, totals, carried: handed.append((step, row[tb.CURRICULUM_REACH])))
    loop.policy_params_fn(0, None, "p0")
    assert reads == [] and int(evals[-1][1]["n_unsafe"]) == 0 and handed == [(0, 1.0)]
    loop.policy_params_fn(10, None, "p1")
    step, params, carried = handed[-1]
    assert (step, params, carried.reach, int(carried.online["n_unsafe"])) == (10, "p1", 2.5, 5)
    assert reads == [1] and evals[-1] == ("p1", carried.online)
    assert loop.totals.curriculum_reach == 2.5

    monkeypatch.setattr(brax_adapter, "carried_env_state", lambda: pytest.fail("read"))
    plain = appo.EpochLoop(evaluator=Evaluator(), alpha=0.0, seed=0, start_step=0,
                           epoch_steps=10, sum_scale=1, totals=appo.TrainingTotals(),
                           carried=appo.Carried())
    plain.policy_params_fn(10, None, "p")
    assert evals[-1] == ("p", None) and plain.carried == appo.Carried()
