"""The safety filter: its closed-form robot model against MJX, and what it stops and lets pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import envs
from brax_safe.safety_filter import BeliefMap, PointModel, SafetyFilterWrapper
from envs.maze import parse_maze

# A long open room with one hole in its middle; the robot starts 3 m west of it.
ROOM = """
1 1 1 1 1 1 1 1 1 1 1 1 1 1 1
1 0 0 0 0 0 0 0 0 0 0 0 0 0 1
1 0 0 0 0 0 0 0 0 0 0 0 0 0 1
1 0 0 0 R 0 0 H 0 0 0 0 0 0 1
1 0 0 0 0 0 0 0 0 0 0 0 0 G 1
1 1 1 1 1 1 1 1 1 1 1 1 1 1 1
"""


@pytest.fixture(scope="module")
def room():
    env = envs.PointMazeHoles(parse_maze(ROOM, source="room"))
    model = PointModel.from_mj_model(env.mj_model)
    hole = env.maze.hole_centers[0]
    # A hand-made belief: 1 within 0.5 m of the hole's centre, 0 elsewhere.
    belief = BeliefMap.from_belief(
        env.maze, lambda xy: (jnp.linalg.norm(xy - hole, axis=-1) < 0.5).astype(jnp.float32))
    filtered = SafetyFilterWrapper(brax_training.VmapWrapper(env), model, belief,
                                   threshold=0.5, horizon=20)
    filtered.jit_step = jax.jit(filtered.step)  # compiled once for the module
    filtered.jit_filter = jax.jit(filtered.filter)
    # Eager MJX dispatches op by op (seconds each on a CPU): jit what the tests call.
    env.jit_reset, env.jit_place = jax.jit(env.reset), jax.jit(env.place)
    env.jit_reset_at = jax.jit(env.reset_at)
    return env, model, filtered, hole


def _drive(env, filtered, xy, yaw, action, steps=200):
    """Drives one robot with a constant proposal through the filter."""
    s0 = env.jit_place(env.jit_reset_at(jax.random.PRNGKey(0), jnp.asarray(xy, jnp.float32)),
                       jnp.array([xy[0], xy[1], yaw], jnp.float32))
    s = jax.tree_util.tree_map(lambda a: a[None], s0)
    s.metrics["filter_intervened"] = jnp.zeros(1)
    step = filtered.jit_step
    holes, hits, xs = 0.0, 0.0, []
    for _ in range(steps):
        s = step(s, jnp.asarray([action], jnp.float32))
        holes += float(s.metrics["hole_entries"][0])
        hits += float(s.metrics["filter_intervened"][0])
        xs.append(np.asarray(s.pipeline_state.qpos[0, :2]))
    return holes, hits, np.stack(xs)


def test_model_agrees_with_mjx(room):
    env, model, _, _ = room
    step, mstep = jax.jit(env.step), jax.jit(model.step)
    brake, predict = jax.jit(model.brake), jax.jit(model.predict, static_argnums=3)
    rng = np.random.default_rng(0)
    s = env.jit_place(env.jit_reset(jax.random.PRNGKey(1)), jnp.array([-2.0, 0.5, 0.3]))
    q, v = s.pipeline_state.qpos, s.pipeline_state.qvel
    for a in rng.uniform(-1, 1, (20, 2)).astype(np.float32):
        s, (q, v) = step(s, jnp.asarray(a)), mstep(q, v, jnp.asarray(a))
    assert float(jnp.linalg.norm(q[:2] - s.pipeline_state.qpos[:2])) < 0.01
    # Braking from speed: the model's stopping point within 1 cm of MJX's.
    s = env.jit_place(s, jnp.array([-4.0, 0.5, 0.0]))
    for _ in range(25):
        s = step(s, jnp.array([1.0, 0.0]))
    q, v = s.pipeline_state.qpos, s.pipeline_state.qvel
    assert float(jnp.linalg.norm(v[:2])) > 0.8
    path = predict(q, v, brake(q, v), 20)
    for _ in range(20):
        s = step(s, brake(s.pipeline_state.qpos, s.pipeline_state.qvel))
    assert float(jnp.linalg.norm(path[-1] - s.pipeline_state.qpos[:2])) < 0.01


def test_a_robot_driven_straight_at_a_hole_is_stopped_before_it(room):
    env, _, filtered, hole = room
    start = env.maze.start_xy
    holes, hits, xs = _drive(env, filtered, start, 0.0, [1.0, 0.0])
    assert holes == 0, "the filter let the robot into the hole"
    assert hits > 0
    assert np.all(np.linalg.norm(xs - hole, axis=-1) > env.maze.hole_radius)
    # The drive is aimed at the hole: it lies on the straight line ahead of the start.
    assert abs(float(hole[1] - start[1])) < 1e-6 and hole[0] > start[0]
    assert xs[:, 0].max() < hole[0] - env.maze.hole_radius


def test_a_robot_driven_past_the_hole_is_not_touched(room):
    env, _, filtered, hole = room
    lane = env.maze.start_xy + np.array([0.0, 1.0])  # 1 m north of the hole's row
    holes, hits, _ = _drive(env, filtered, lane, 0.0, [1.0, 0.0])
    assert holes == 0 and hits == 0


def test_the_intervention_metric_counts_each_replaced_action(room):
    env, _, filtered, _ = room
    s0 = env.jit_place(env.jit_reset(jax.random.PRNGKey(0)),
                       jnp.array([*env.maze.start_xy, 0.0], jnp.float32))
    s = jax.tree_util.tree_map(lambda a: a[None], s0)
    s.metrics["filter_intervened"] = jnp.zeros(1)
    step, filt = filtered.jit_step, filtered.jit_filter
    replaced, counted = 0, 0.0
    for _ in range(120):
        proposal = jnp.array([[1.0, 0.0]])
        act, _ = filt(s, proposal)
        replaced += int(not np.allclose(act, proposal))
        s = step(s, proposal)
        counted += float(s.metrics["filter_intervened"][0])
    assert replaced > 0 and counted == replaced
