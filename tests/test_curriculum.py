"""The reverse curriculum of the training starts (brax_safe.curriculum): which mazes get it,
where its episodes start, and when its reach grows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from brax_safe import curriculum as cur
from brax_safe import wrappers
from envs.maze import load_maze, parse_maze

#: A long corridor with a hole beside the way: R at the left end, G at the right, 7 moves.
CORRIDOR = """
1 1 1 1 1 1 1 1 1 1
1 R 0 0 0 0 0 0 G 1
1 0 0 H 0 0 0 0 0 1
1 1 1 1 1 1 1 1 1 1
"""


@pytest.mark.parametrize("maze, on", [("default", False), ("corridor", False),
                                      ("rooms", False), ("field", True), ("narrow", True),
                                      ("zigzag", True), ("large", True), ("big", True)])
def test_auto_turns_it_on_for_the_long_routes_only(maze, on):
    m = load_maze(maze)
    assert cur.wanted("auto", m) is on
    assert cur.wanted("on", m) and not cur.wanted("off", m)


def test_the_start_cells_are_floor_nearest_the_goal_first():
    m = parse_maze(CORRIDOR)
    c = cur.StartCurriculum.for_maze(m, window=4)
    assert c.start_moves == 7
    assert list(c.moves) == sorted(c.moves) and c.moves[0] == 1
    hole = np.asarray(m.hole_centers)[0]
    # No start cell is the hole's or the goal's (14 floor cells besides G).
    assert len(c.centers) == 15 - 1
    assert np.min(np.linalg.norm(c.centers - hole, axis=1)) >= m.cell_size - 1e-6
    assert np.min(np.linalg.norm(c.centers - np.asarray(m.goal_xy), axis=1)) > 0.5


def test_the_reach_grows_by_a_cell_when_half_a_window_from_the_frontier_reaches_the_goal():
    c = cur.StartCurriculum.for_maze(parse_maze(CORRIDOR), window=4)
    s = c.initial(4)
    assert float(s["start"][0]) == 7  # R's, until the first start
    s = c.started(s, jnp.ones(4, bool), jnp.array([1.0, 1, 1, 7]))  # 3 at the frontier, 1 at R
    ended, won = jnp.array([1.0, 1, 0, 1]), jnp.array([1.0, 0, 0, 1])
    s = c.update(s, ended, won)  # 2 from the frontier ended (R's does not count)
    assert float(s["reach"][0]) == 1 and float(s["episodes"][0]) == 2
    s = c.update(s, ended, jnp.zeros(4))  # 4 ended, 1 won: no growth, the counts restart
    assert float(s["reach"][0]) == 1 and float(s["episodes"][0]) == 0
    s = c.update(s, jnp.array([1.0, 1, 1, 0]), jnp.array([1.0, 1, 0, 0]))
    assert float(s["episodes"][0]) == 3
    s = c.update(s, jnp.array([1.0, 0, 0, 0]), jnp.zeros(4))  # 2 of 4: it grows
    assert float(s["reach"][0]) == 2 and float(s["wins"][0]) == 0
    assert s["reach"].shape == (4,)
    # It stops at R's distance.
    s = {**s, "reach": jnp.full(4, 7.0), "start": jnp.full(4, 7.0)}
    s = c.update(s, jnp.ones(4), jnp.ones(4))
    assert float(s["reach"][0]) == 7


def test_a_resumed_curriculum_starts_at_its_checkpoints_reach():
    """The reach is saved with each checkpoint (appo.TrainingTotals) and a resume starts
    there, within one cell and R's distance (test_run_faults resumes a run from it)."""
    from brax_safe import appo

    totals = appo.TrainingTotals()
    totals.curriculum_reach = 5.0
    assert appo.TrainingTotals.from_meta(totals.as_meta()).curriculum_reach == 5.0
    assert "curriculum_reach" not in appo.TrainingTotals().as_meta()  # no curriculum, no key
    c = cur.StartCurriculum.for_maze(parse_maze(CORRIDOR), window=4)
    assert float(c.initial(4)["reach"][0]) == 1
    assert c.from_reach(5.0).initial(4)["reach"].tolist() == [5.0] * 4
    assert c.from_reach(0.0).first_reach == 1 and c.from_reach(99.0).first_reach == 7


def test_wrapped_env_starts_within_reach_never_in_a_hole():
    """FreshStartAutoReset with the curriculum: at reach 1 each env starts one cell from the
    goal or at R (about AT_START of them), never in a hole, and a fall sends it back to that
    start; at R's distance the starts spread over the route up to R."""
    env = envs.PointMazeHoles(parse_maze(CORRIDOR), episode_length=50)
    c = cur.StartCurriculum.for_maze(env.maze, window=256)
    wrapped = wrappers.FreshStartAutoReset(envs_vmap(env), c)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
    xy = np.asarray(state.pipeline_state.qpos[:, :2])
    at_r = np.linalg.norm(xy - np.asarray(env.maze.start_xy), axis=1) < 0.3
    near_goal = np.linalg.norm(xy - np.asarray(env.maze.goal_xy), axis=1) < 1.3
    assert np.all(at_r | near_goal) and 0.1 < at_r.mean() < 0.4
    np.testing.assert_array_equal(np.asarray(state.info[cur.KEY]["start"]),
                                  np.where(at_r, 7.0, 1.0))  # each env's start distance
    np.testing.assert_array_equal(np.asarray(state.info["start_qpos"]),
                                  np.asarray(state.pipeline_state.qpos))  # falls go back there
    assert not np.asarray(env.maze.in_hole(jnp.asarray(xy))).any()
    qpos, moves = jax.jit(lambda s, k: c.starts(s, k, env.start_qpos))(
        {**state.info[cur.KEY], "reach": jnp.full(256, 7.0)},
        jax.random.split(jax.random.PRNGKey(1), 256))
    assert set(np.asarray(moves).tolist()) == set(range(1, 8))
    assert not np.asarray(env.maze.in_hole(qpos[:, :2])).any()


def envs_vmap(env):
    from brax.envs.wrappers import training

    return training.EpisodeWrapper(training.VmapWrapper(env), 50, 1)


@pytest.mark.parametrize("platform, num_envs, window", [("gpu", None, 64), ("cpu", None, 64),
                                                          ("cpu", 8, 8)])
def test_each_decision_counts_at_most_64_frontier_episodes(platform, num_envs, window):
    """A GPU's 2048 envs count 64 ended frontier episodes a decision, as CPU mode's 64 do (at
    2048 the reach of ``big`` walked back 14 of its 28 cells in 96M GPU steps, at 64 it
    reached 25 in 43M); fewer envs count as many as there are."""
    from brax_safe import config as C
    from brax_safe import layers

    flat = {"maze": "big", "shaping": "none", "safety_filter": "none"}
    if num_envs:
        flat["num_envs"] = num_envs
    cfg = C.resolve(C.DEFAULTS.replace(**flat), platform)
    lay = layers.build(cfg, layers.build_env(cfg))
    assert lay.start_curriculum.window == window
