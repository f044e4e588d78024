"""The reward-shaping hook of Eq. (13), without training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from brax.envs.wrappers import training as brax_training

import envs
from brax_safe import shaping
from brax_safe import shield as sh


@pytest.fixture(scope="module")
def env():
    return envs.PointMazeHoles("tiny")


@pytest.fixture(scope="module")
def known_shield(env):
    """A shield with fixed random weights: its cost anywhere is known exactly."""
    cfg = sh.VAEConfig(latent_dim=2, hidden=(16,))
    model = sh.VAE(latent_dim=2, hidden=(16,))
    params = model.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1,)))
    return sh.Shield(params=params, config=cfg, maze=env.maze,
                     center=np.zeros(2, np.float32), scale=np.ones(2, np.float32),
                     logit_offset=1.5)


def test_shaped_reward_is_eq_13():
    r = jnp.array([1.0, 0.0, -2.0])
    c = jnp.array([1.0, 10.0, 2.0])
    np.testing.assert_allclose(shaping.shaped_reward(r, c, 0.5), [0.5, -5.0, -3.0])
    assert jax.jit(shaping.shaped_reward)(r, c, 0.0).shape == (3,)


class Walker:
    """A point that moves by a tenth of its action per step, with a reward and a cost of
    its own: a transition that compiles in milliseconds, so the wrapper's arithmetic is
    checked without an MJX step. (The real env's order of events is the next test's.)"""

    def reset(self, rng):
        xy = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=None, obs=xy, reward=zero, done=zero,
                     metrics={"cost": zero}, info={"xy": xy})

    def step(self, state, action):
        xy = state.info["xy"] + 0.1 * action
        return state.replace(obs=xy, reward=-jnp.sum(xy**2),
                             metrics={**state.metrics, "cost": (xy[0] > 0).astype(jnp.float32)},
                             info={**state.info, "xy": xy})


@pytest.fixture(scope="module")
def base():
    """The vmapped walker and its jitted reset and step."""
    b = brax_training.VmapWrapper(Walker())
    return b, jax.jit(b.reset), jax.jit(b.step)


def test_vae_hook_changes_rewards_by_minus_alpha_c(base, known_shield):
    alpha = 0.3
    base, reset_base, step_base = base
    wrapped = shaping.ShapingWrapper(base, shaping.vae_hook(known_shield, "inverse", 10.0),
                                     alpha)
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    s_base = reset_base(keys)
    s_wrap = jax.jit(wrapped.reset)(keys)
    step_wrap = jax.jit(wrapped.step)
    for k in jax.random.split(jax.random.PRNGKey(2), 5):
        a = jax.random.uniform(k, (6, 2), minval=-1, maxval=1)
        s_base, s_wrap = step_base(s_base, a), step_wrap(s_wrap, a)
        expected_c = known_shield.cost(s_wrap.info["xy"], "inverse", 10.0)
        np.testing.assert_allclose(s_wrap.metrics["task_reward"], s_base.reward, atol=1e-6)
        np.testing.assert_allclose(s_wrap.metrics["shaping_cost"], expected_c, rtol=1e-5)
        np.testing.assert_allclose(s_wrap.reward, s_base.reward - alpha * expected_c,
                                   rtol=1e-5, atol=1e-6)
        # The env's own cost channel is untouched by shaping.
        np.testing.assert_array_equal(s_wrap.metrics["cost"], s_base.metrics["cost"])
    assert float(jnp.min(expected_c)) >= 1.0  # inverse form: 1 / p_safe >= 1


def test_the_step_that_enters_a_hole_pays_for_it(env):
    """The hook reads l_{t+1} before the jump back, not the start it lands on."""
    wrapped = shaping.ShapingWrapper(brax_training.VmapWrapper(env),
                                     shaping.oracle_hook(env.maze, "inverse", 10.0), 0.5)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    hole = jnp.asarray(env.maze.hole_centers[0])
    qpos = state.pipeline_state.qpos.at[0, :2].set(hole)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos, q=qpos))
    nxt = jax.jit(wrapped.step)(state, jnp.zeros((2, 2)))
    np.testing.assert_allclose(nxt.metrics["cost"], [1.0, 0.0])
    np.testing.assert_allclose(nxt.metrics["shaping_cost"], [10.0, 1.0])
    np.testing.assert_allclose(nxt.metrics["shaping_penalty"], [5.0, 0.5])


def test_no_hook_is_plain_ppo(base):
    """With no hook (or alpha = 0), the shaped reward is the env's own."""
    base, reset_base, step_base = base
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    a = jnp.ones((6, 2)) * 0.5
    r0 = step_base(reset_base(keys), a).reward
    wrapped = shaping.ShapingWrapper(base, shaping.no_hook(), 0.7)
    r1 = jax.jit(wrapped.step)(jax.jit(wrapped.reset)(keys), a).reward
    np.testing.assert_allclose(r1, r0)


def test_negative_alpha_is_refused(env):
    with pytest.raises(ValueError, match="alpha"):
        shaping.ShapingWrapper(env, shaping.no_hook(), -0.1)
