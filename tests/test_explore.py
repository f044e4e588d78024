"""Exploration's starts (``--explore_start``): where walks begin, and what an unsafe record is."""

import jax
import numpy as np
import pytest

import envs
from brax_safe import explore as ex


@pytest.fixture(scope="module")
def env():
    return envs.PointMazeHoles("default")


def _hole_distance(maze, xy):
    c = np.asarray(maze.hole_centers)
    return (np.hypot(xy[:, None, 0] - c[:, 0], xy[:, None, 1] - c[:, 1]).min(-1)
            - maze.hole_radius)


def test_floor_starts_are_never_inside_or_beside_a_hole_and_start_starts_are_r(env):
    maze = env.maze
    key = jax.random.PRNGKey(0)
    floor = np.asarray(jax.jit(lambda k: ex.start_points(maze, k, 20_000, "floor"))(key))
    assert _hole_distance(maze, floor).min() > 0.02
    assert not np.asarray(maze.in_wall(floor)).any()
    # Spread over the floor, not collapsed onto the start.
    assert np.mean(np.all(np.isclose(floor, maze.start_xy), -1)) < 0.01
    anywhere = np.asarray(ex.start_points(maze, key, 20_000, "anywhere"))
    assert (_hole_distance(maze, anywhere) < 0).mean() > 0.01  # the paper's placement does
    start = np.asarray(ex.start_points(maze, key, 10, "start"))
    np.testing.assert_allclose(start, np.broadcast_to(maze.start_xy, (10, 2)))


def test_with_floor_starts_every_unsafe_record_is_a_fall(env):
    """A walk's first record is safe, and an unsafe record always follows a safe one of
    the same walk (the env sends a fallen robot back to the start): each one is a step
    that drove into a hole."""
    segment = ex.make_explorer(env, num_envs=2048, horizon=50, start="floor")
    xy, u = map(np.asarray, segment(jax.random.PRNGKey(1)))
    assert u.sum() > 0  # some walks fell
    assert not u[0].any()
    assert not (u[1:] * u[:-1]).any()
    np.testing.assert_array_equal(np.asarray(env.maze.in_hole(xy.reshape(-1, 2))),
                                  u.reshape(-1) > 0)


def test_the_start_is_saved_and_bad_starts_are_refused(env, tmp_path):
    data = ex.explore(env, num_samples=2048, num_envs=256, seed=0, horizon=8, start="floor")
    assert data.start == "floor" and data.falls == int(data.unsafe.sum())
    path = str(tmp_path / "d.npz")
    data.save(path)
    assert ex.Exploration.load(path).start == "floor"
    with pytest.raises(ValueError, match="start must be one of"):
        ex.explore(env, num_samples=10, num_envs=10, start="hole")
