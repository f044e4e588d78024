"""A fleet of thousands of envs (issue 55): starts spread over the route, staggered first
episodes, and evals that cost little (one program, a loop that ends with its episodes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper

import envs
from brax_safe import appo, curriculum, evaluate, shaping, wrappers
from brax_safe.config import DEFAULTS, resolve
from envs.maze import load_maze

T = 100  # the tiny env's time limit here


@pytest.fixture(scope="module")
def tiny_env():
    return envs.PointMazeHoles("tiny", episode_length=T)


@pytest.mark.parametrize("maze, envs_, mode", [
    ("default", 64, "off"), ("default", 2048, "spread"), ("corridor", 1024, "spread"),
    ("corridor", 512, "off"), ("large", 2048, "on"), ("large", 64, "on")])
def test_auto_spreads_a_fleets_starts_on_the_short_routes(maze, envs_, mode):
    m = load_maze(maze)
    assert curriculum.resolve("auto", m, envs_) == mode
    assert curriculum.resolve("off", m, envs_) == "off"  # a given mode is kept
    assert curriculum.wanted("auto", m, envs_) is (mode != "off")


def test_spread_starts_cover_the_whole_route_from_the_first_step_and_after_a_resume():
    m = load_maze("default")
    c = curriculum.StartCurriculum.for_maze(m, window=64, spread=True)
    assert c.first_reach == c.start_moves > 1
    assert c.from_reach(1.0).first_reach == c.start_moves  # a resume keeps the whole route
    qpos, moves = c.starts(c.initial(512), jax.random.split(jax.random.PRNGKey(0), 512),
                           lambda k: jnp.zeros(3).at[:2].set(jnp.asarray(m.start_xy)))
    moves = np.asarray(moves)
    # A quarter at R, the rest over every distance up to R's, each inside the maze's floor.
    assert 0.15 < np.mean(moves == c.start_moves) < 0.45
    assert set(np.unique(moves)) == set(range(1, c.start_moves + 1))
    assert not np.asarray(m.in_hole(jnp.asarray(qpos[:, :2]))).any()
    # Not spread: the reverse curriculum starts within one cell of the goal.
    assert curriculum.StartCurriculum.for_maze(m, window=64).first_reach == 1.0


def test_staggered_first_episodes_end_at_their_own_steps(tiny_env):
    n = 64
    for stagger in (False, True):
        wrap = wrappers.make_wrap_env_fn(shaping.no_hook(), 0.0, stagger=stagger)
        env = wrap(tiny_env, episode_length=T)
        state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(1), n))
        steps = np.asarray(state.info["steps"])
        if not stagger:
            assert (steps == 0).all()
            continue
        assert steps.min() >= 0 and steps.max() < T and len(np.unique(steps)) > n // 4
        # Each env's first episode is cut at its own step: T - offset steps later.
        step = jax.jit(env.step)
        action = jnp.zeros((n, tiny_env.action_size))
        ended = np.zeros(n, int)
        for t in range(1, T + 1):
            state = step(state, action)
            first = (np.asarray(state.info["truncation"]) > 0) & (ended == 0)
            ended[first] = t
        assert (ended == T - steps).all()


class _EndsAtOnce(Wrapper):
    """Every episode ends at its first step (as if it reached the goal there)."""

    def step(self, state, action):
        state = self.env.step(state, action)
        return state.replace(done=jnp.ones_like(state.done))


def test_an_eval_stops_once_every_episode_has_ended_and_one_program_serves_every_eval(
        tiny_env):
    cfg = resolve(DEFAULTS.replace(maze="tiny", num_envs=8, batch_size=16, num_minibatches=4,
                                   unroll_length=8, shaping="none"), "cpu").ppo
    make_policy = appo.make_inference(cfg, tiny_env.observation_size, tiny_env.action_size)
    nets = cfg.network_factory()(tiny_env.observation_size, tiny_env.action_size)
    from brax.training.acme import running_statistics

    norm = running_statistics.init_state(
        jax.ShapeDtypeStruct((tiny_env.observation_size,), jnp.float32))
    params = (norm, nets.policy_network.init(jax.random.PRNGKey(0)))
    full = evaluate.Evaluator(tiny_env, make_policy, shaping.no_hook(), 0.0, 4,
                              deterministic=False)
    res = full(params, seed=3)
    assert res["steps_run"] == T and res["episode_length"] == T  # no episode ends early
    short = evaluate.Evaluator(_EndsAtOnce(tiny_env), make_policy, shaping.no_hook(), 0.0, 4,
                               deterministic=False, episode_length=T)
    assert short(params, seed=3)["steps_run"] == 1
    # Five steps a pass of the loop: the same episodes (to float rounding: XLA fuses the
    # longer body otherwise).
    five = evaluate.Evaluator(tiny_env, make_policy, shaping.no_hook(), 0.0, 4,
                              deterministic=False, steps_per_loop=5)(params, seed=3)
    figures = [k for k, v in res.items() if isinstance(v, float)]
    assert [five[k] for k in figures] == pytest.approx([res[k] for k in figures], rel=1e-4)
    assert five["steps_run"] == T and five["success_rate"] == res["success_rate"]
    assert all(np.allclose(a, b, atol=1e-4)
               for a, b in zip(five["paths"], res["paths"], strict=True))
    with pytest.raises(ValueError, match="does not divide"):
        evaluate.Evaluator(tiny_env, make_policy, shaping.no_hook(), 0.0, 4,
                           deterministic=False, steps_per_loop=7)
    # A checkpoint read back (host arrays) runs the program that the device's params ran.
    again = full(jax.device_get(params), seed=3)
    assert again["task_return"] == res["task_return"]
    assert full._run._cache_size() == 1
