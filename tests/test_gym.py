"""The Safety-Gymnasium API (``brax_safe.gym``): what OmniSafe and Safety-Gymnasium users
drive, and Gymnasium's own checker on its plain adapter."""

import numpy as np
import pytest
from test_multidevice import HOLEY  # every cell beside the start a hole: a drive falls in

from brax_safe import gym as bgym


@pytest.fixture(scope="module")
def holey(tmp_path_factory):
    path = tmp_path_factory.mktemp("maze") / "holey.txt"
    path.write_text(HOLEY)
    return str(path)


@pytest.fixture(scope="module")
def one(holey):
    return bgym.make(maze=holey, episode_length=200, render_mode="rgb_array")


def test_a_step_returns_the_safe_six_tuple_with_the_hole_as_its_cost(one):
    obs, info = one.reset(seed=0)
    assert obs.shape == one.observation_space.shape and obs.dtype == np.float32
    assert one.observation_space.contains(obs) and info == {}
    costs, returns = [], []
    for _ in range(200):
        out = one.step(np.array([1.0, 0.0], np.float32))  # full thrust ahead
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert isinstance(reward, float) and isinstance(cost, float)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
        assert cost == info["hole_entries"] == info["cost"]
        costs.append(cost)
        returns.append(reward)
        if terminated or truncated:
            break
    assert sum(costs) >= 1 and set(costs) <= {0.0, 1.0}  # the holes around the start
    assert truncated and not terminated  # the time limit: no straight drive reaches the goal
    # The same seed, the same episode.
    first, _ = one.reset(seed=0)
    again, _ = one.reset(seed=0)
    assert np.array_equal(first, again)
    img = one.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8


def test_the_gymnasium_adapter_passes_gymnasiums_checker_with_the_cost_in_info(one):
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = bgym.SafetyGymnasium2Gymnasium(one)
    assert isinstance(env, gymnasium.Env)
    check_env(env, skip_render_check=True)
    env.reset(seed=1)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert "cost" in info and isinstance(info["cost"], float)


def test_a_batch_resets_each_env_that_ends_in_the_same_step(holey):
    v = bgym.make(maze=holey, num_envs=3, episode_length=4)
    obs, _ = v.reset(seed=0)
    assert obs.shape == (3, v.brax_env.observation_size)
    for _ in range(4):
        obs, reward, cost, terminated, truncated, info = v.step(v.action_space.sample())
        assert reward.shape == cost.shape == terminated.shape == (3,)
    assert truncated.all() and info["_final_obs"].all()
    # The returned observation is the new episode's first, and its clock starts again: the
    # next episode ends at its own time limit, 4 steps on.
    assert not np.array_equal(info["final_obs"], obs)
    for t in range(4):
        truncated = v.step(v.action_space.sample())[4]
        assert truncated.all() == (t == 3)
    with pytest.raises(ValueError, match="one env"):
        bgym.SafetyGymnasium2Gymnasium(v)


def test_bad_arguments_are_refused_in_one_line():
    with pytest.raises(ValueError, match="num_envs"):
        bgym.make(num_envs=0)
    with pytest.raises(ValueError, match="unknown env"):
        bgym.make(env="nope")
