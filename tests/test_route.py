"""The route check (issue: a maze the shield closes says so before training): whether the
safety filter's unsafe set U leaves a way from the start to the goal, and where it closes."""

import numpy as np
import pytest

import envs
from brax_safe import safety_filter as sf
from envs import geodesic
from envs.maze import SUITE, parse_maze

# The only way from the top row to the bottom one runs between two holes (centres 2 m
# apart, 1.2 m between their edges), through cell (2, 2).
GAP = """
1 1 1 1 1
1 R 0 0 1
1 H 0 H 1
1 0 0 G 1
1 1 1 1 1
"""


def _blocked(field: sf.ClearanceField, clearance: float) -> np.ndarray:
    return field.grid.values < clearance


def test_a_belief_over_the_gap_closes_the_way_there_and_the_truth_leaves_it_open():
    maze = parse_maze(GAP, source="gap")
    truth = sf.ClearanceField.oracle(maze)
    open_ = geodesic.route_check(maze, _blocked(truth, 0.1))
    assert open_["open"] and open_["closed_at"] == []
    assert open_["length_m"] >= open_["maze_route_m"] > 0
    # A belief that joins the two holes into one band across row 2 (y in [-0.5, 0.5]),
    # where robots fell into both holes at their edges beside the gap (the belief counts
    # within --filter_support of a fall).
    (ax, ay), (bx, by) = sorted(np.asarray(maze.hole_centers).tolist())
    r = maze.hole_radius - 0.01
    falls = np.asarray([[ax + r, ay], [bx - r, by]], np.float32)
    band = sf.ClearanceField.from_belief(
        maze, lambda xy: (abs(xy[:, 1]) < 0.5).astype(np.float32), threshold=0.5,
        unsafe_seen=falls)
    closed = geodesic.route_check(maze, _blocked(band, 0.1))
    assert not closed["open"] and closed["length_m"] is None
    assert closed["closed_at"] == [[2, 2]]  # the gap's cell, and only it
    # The same belief with no fall beside it is no evidence of a hole: the way stays open.
    unseen = sf.ClearanceField.from_belief(
        maze, lambda xy: (abs(xy[:, 1]) < 0.5).astype(np.float32), threshold=0.5)
    assert geodesic.route_check(maze, _blocked(unseen, 0.1))["open"]


@pytest.mark.parametrize("maze", SUITE)
def test_the_oracle_filter_leaves_every_suite_maze_a_route(maze):
    """Every suite maze's holes leave a way, so the ground-truth filter's U must too."""
    env = envs.PointMazeHoles(maze)
    layer = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "nearest")
    check = geodesic.route_check(env.maze, _blocked(layer.field, layer.clearance))
    assert check["open"], (maze, check["closed_at"])


def test_the_online_filter_from_an_empty_d_leaves_the_way_open():
    """From an empty D the online shield's U is empty (its belief reads 0 until the first
    refit), so the check before training is open: it reads the field the filter reads
    from the state, not the unfitted VAE's own belief (which closed `field` once)."""
    from brax_safe import layers, shaping
    from brax_safe import online_shield as osh
    from brax_safe import shield as sh

    env = envs.PointMazeHoles("field")
    online = osh.OnlineShield(shield=sh.prior_shield(env.maze), capacity=1_000,
                              refit_every=10, refit_steps=10, batch_size=64,
                              learning_rate=5e-3, threshold=0.5)
    layer = sf.build(env, "vae", 0.5, 0.05, 16, 0.0, "nearest", shield=online.shield,
                     online=online)
    lay = layers.Layers(env=env, hook=shaping.no_hook(), alpha=0.0, filter=layer,
                        online=online, online_state=online.template)
    check, blocked = layers.route_check(lay)
    assert check["open"] and not blocked.any(), check["closed_at"]


def test_a_goal_inside_u_is_still_reached_within_its_radius():
    """An episode reaches the goal once the robot's centre is within GOAL_RADIUS of it: U
    over the goal's own node (a hole beside it, U's margin over it) leaves the way open
    where a node that near is reachable (gen:6, seed 2, 2026-12-25: training reached the
    goal in 38% of episodes while the check said CLOSED); U over the whole radius closes it."""
    from envs.maze import GOAL_RADIUS

    maze = parse_maze(GAP, source="gap")
    f = maze.distance_field(geodesic.RESOLUTION)
    to_goal = np.linalg.norm(f.node_xy(*np.indices(f.shape)) - np.asarray(maze.goal_xy), axis=-1)
    assert not geodesic.route_check(maze, to_goal <= GOAL_RADIUS + 0.05)["open"]
    check = geodesic.route_check(maze, to_goal < GOAL_RADIUS - 0.1)
    assert check["open"] and check["closed_at"] == []
    # the way to the radius' edge: shorter than the maze's own route to the centre
    assert check["maze_route_m"] - GOAL_RADIUS <= check["length_m"] < check["maze_route_m"]
