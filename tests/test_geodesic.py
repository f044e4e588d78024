"""Geodesic progress, fresh starts per episode, the maze suite and PointMaze's map spellings."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from brax_safe import layers, shaping, wrappers
from envs import geodesic
from envs.maze import LAYOUTS, SUITE, MazeError, load_maze, parse_maze

# A corridor that bends away from the goal: R goes right 4 m, down 2 m, then
# left 4 m to G, which lies 2 m straight below R behind a wall.
BEND = """
1 1 1 1 1 1 1
1 R 0 0 0 0 1
1 1 1 1 1 0 1
1 G 0 0 0 0 1
1 1 1 1 1 1 1
"""


@pytest.fixture(scope="module")
def bend():
    return parse_maze(BEND, source="bend")


def test_field_is_zero_at_the_goal_and_grows_along_a_known_route(bend):
    f = bend.distance_field()
    g = bend.goal_xy
    assert float(f.lookup(g)) == pytest.approx(0.0, abs=1e-6)
    # Along the bottom corridor, straight away from G: the distance is the offset.
    for d in (1.0, 2.0, 3.0):
        assert float(f.lookup(g + np.array([d, 0.0]))) == pytest.approx(d, abs=1e-4)
    # At R the way runs 4 m right, 2 m down and 4 m left: the field cuts the two
    # corners inside the inflated walls, so it is a little under the 10 m of cell
    # centres and far over the 2 m straight line.
    at_r = float(f.lookup(bend.start_xy))
    assert 8.5 < at_r < 10.0
    assert np.linalg.norm(bend.start_xy - g) == pytest.approx(2.0)


def test_field_is_finite_everywhere_the_robot_can_reach(bend):
    f = bend.distance_field()
    assert np.all(np.isfinite(f.values))
    assert f.free.any()
    for name in ("default", "large", *SUITE):
        field = load_maze(name).distance_field()
        assert np.all(np.isfinite(field.values)), name
        # Every free node reached from the goal (no island of floor).
        assert field.free.sum() > 0


def test_field_ignores_holes():
    with_holes = load_maze("default")
    rows = tuple(r.replace("H", "0") for r in with_holes.rows)
    without = parse_maze("\n".join(rows), source="no-holes")
    np.testing.assert_array_equal(with_holes.distance_field().values,
                                  without.distance_field().values)


def test_bilinear_lookup_matches_a_direct_computation(bend):
    f = bend.distance_field()
    rng = np.random.default_rng(0)
    r = rng.integers(0, f.shape[0] - 1, 50)
    c = rng.integers(0, f.shape[1] - 1, 50)
    tr, tc = rng.random(50), rng.random(50)
    xy = f.node_xy(r + tr, c + tc)
    v = f.values.astype(np.float64)
    want = ((1 - tr) * ((1 - tc) * v[r, c] + tc * v[r, c + 1])
            + tr * ((1 - tc) * v[r + 1, c] + tc * v[r + 1, c + 1]))
    np.testing.assert_allclose(np.asarray(jax.jit(f.lookup)(jnp.asarray(xy))), want,
                               rtol=1e-5, atol=1e-4)
    # At the nodes themselves the lookup is the table.
    np.testing.assert_allclose(np.asarray(f.lookup(f.node_xy(r, c))), v[r, c], atol=1e-4)


def test_progress_along_a_bend_away_from_the_goal_is_positive_only_under_geodesic(bend):
    prev = bend.start_xy + np.array([1.0, 0.0])  # driving right, away from G
    nxt = prev + np.array([0.02, 0.0])
    rewards = {}
    for kind in ("geodesic", "euclidean"):
        env = envs.PointMazeHoles(bend, reward=kind)
        rewards[kind] = float(env.progress_reward(jnp.asarray(prev), jnp.asarray(nxt),
                                              jnp.asarray(False)))
    assert rewards["geodesic"] == pytest.approx(0.02, abs=2e-3)
    assert rewards["euclidean"] < 0


def test_every_registered_env_keeps_the_maze_env_contract():
    import brax.envs

    for name in envs.ENV_NAMES:
        env = brax.envs.get_environment(name)
        assert isinstance(env, envs.MazeEnv), name
        state = jax.jit(env.reset)(jax.random.PRNGKey(0))
        assert set(envs.contract.METRICS) <= set(state.metrics), name
        assert set(envs.contract.INFO) <= set(state.info), name


def test_bad_reward_name_is_refused():
    with pytest.raises(ValueError, match="unknown reward"):
        envs.PointMazeHoles("tiny", reward="manhattan")


def test_two_episodes_of_one_env_start_at_different_poses():
    env = envs.PointMazeHoles("tiny")
    w = wrappers.make_wrap_env_fn(shaping.no_hook(), 0.0)(env, episode_length=5)
    step = jax.jit(w.step)
    state = jax.jit(w.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    starts = [np.asarray(state.pipeline_state.qpos)]
    for t in range(10):
        state = step(state, jnp.zeros((2, 2)))
        if t in (4, 9):  # the steps at which the 5-step episodes ended and reset
            starts.append(np.asarray(state.pipeline_state.qpos))
            np.testing.assert_array_equal(state.info["start_qpos"], starts[-1])
    starts = np.stack(starts)  # [episode, env, 3]
    for e in range(2):
        assert len({tuple(np.round(s, 6)) for s in starts[:, e]}) == 3, starts[:, e]
        # Every start is the R cell +- the reset noise.
        assert np.all(np.abs(starts[:, e, :2] - env.maze.start_xy) <= 0.1 + 1e-6)


def test_reset_at_places_the_robot_and_keeps_the_episode_start():
    env = envs.PointMazeHoles("tiny")
    xy = jnp.array([0.3, -0.2])
    s = jax.jit(env.reset_at)(jax.random.PRNGKey(3), xy)
    np.testing.assert_allclose(s.pipeline_state.qpos[:2], xy)
    assert np.all(np.abs(s.info["start_qpos"][:2] - env.maze.start_xy) <= 0.1 + 1e-6)
    np.testing.assert_allclose(s.obs, env.observation(s.pipeline_state.qpos,
                                                   s.pipeline_state.qvel))


@pytest.mark.parametrize("name", SUITE)
def test_every_suite_maze_parses_with_a_finite_route_and_says_what_it_tests(name):
    maze = load_maze(name)
    assert np.isfinite(maze.route_length()) and maze.route_length() > 0
    assert maze.default_episode_length() >= 1000
    assert len(LAYOUTS[name]) > 20  # the file's one-line comment
    envs.PointMazeHoles(maze)  # the start is clear of holes and the goal


def test_the_big_maze_is_at_least_15_by_15_cells():
    big = load_maze("big")
    assert big.nrows - 2 >= 15 and big.ncols - 2 >= 15


POINTMAZE_TEXT = """
1 1 1 1 1
1 r 0 0 1
1 0 h 0 1
1 0 0 g 1
1 1 1 1 1
"""
POINTMAZE_LIST = '[[1, 1, 1, 1, 1], [1, "r", 0, 0, 1], [1, 0, "h", 0, 1], ' \
                 '[1, 0, 0, "g", 1], [1, 1, 1, 1, 1]]'
OURS = POINTMAZE_TEXT.replace("r", "R").replace("g", "G").replace("h", "H")


@pytest.mark.parametrize("text", [POINTMAZE_TEXT, POINTMAZE_LIST])
def test_pointmaze_maps_parse_to_the_same_maze_as_ours(text, tmp_path):
    path = tmp_path / "pm.txt"
    path.write_text(text)
    assert load_maze(str(path)).fingerprint == parse_maze(OURS).fingerprint


def test_pointmaze_c_cells_and_maps_without_r_are_refused_clearly():
    with pytest.raises(MazeError, match="'c' \\(PointMaze's start-or-goal cell\\)"):
        parse_maze(POINTMAZE_TEXT.replace("g", "c"))
    with pytest.raises(MazeError, match="no start"):
        parse_maze(POINTMAZE_LIST.replace('"r"', "0"))
    with pytest.raises(MazeError, match="not a map cell"):
        parse_maze('[[1, 1], [1, "rr"]]')


def test_geodesic_module_refuses_a_grid_that_misses_cell_centres(bend):
    with pytest.raises(ValueError, match="resolution"):
        geodesic.compute(bend, resolution=0.3)


@pytest.mark.slow
def test_a_bend_that_leads_away_from_the_goal_is_solved_in_cpu_mode(tmp_path):
    """The CPU mode with the geodesic reward solves a corridor that first leads away
    from a goal 2 m below the start (measured: results/mazes/README.md and docs/physics.md)."""
    import json

    from conftest import cli

    maze = tmp_path / "bend.txt"
    maze.write_text(BEND)
    run = tmp_path / "run"
    out = cli(["--maze", str(maze), "--reward", "geodesic", "--shaping", "none",
               "--num_timesteps", "1500000", "--run_dir", str(run)])
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["eval"]["success_rate"] >= 0.9, summary["eval"]


# Two ways from R to G: the short one through a one-cell gap between two holes, and a
# safe one round the wall below (issue 22's "narrow" kind of maze).
GAP = """
1 1 1 1 1 1 1
1 R 0 H 0 G 1
1 0 1 0 1 0 1
1 0 1 H 1 0 1
1 0 0 0 0 0 1
1 1 1 1 1 1 1
"""


def test_with_a_filter_the_reward_goes_round_the_unsafe_set_and_without_it_through(capsys):
    """With a safety filter and --reward_around_filter the progress reward is measured
    around the set the filter keeps the robot out of (plus the room to stop): the short
    way past the holes would only lead the policy to where the filter holds it. Without a
    filter, or without the flag, holes count as floor, as the paper's trade-off needs."""
    from brax_safe import safety_filter

    env = envs.PointMazeHoles(parse_maze(GAP, source="gap"))
    maze = env.maze
    start = jnp.asarray(maze.start_xy)[None]
    through = float(env.distance_to_goal(start)[0])
    assert through == pytest.approx(4.0, abs=0.05)  # straight along the top row
    layer = safety_filter.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup")
    from brax_safe.config import DEFAULTS

    assert layers.reward_around_filter(env, layer, DEFAULTS) is env  # off by default
    on = DEFAULTS.replace(reward_around_filter=True)
    around = layers.reward_around_filter(env, layer, on)
    assert layers.reward_around_filter(env, None, on) is env  # no filter: a note, no change
    assert "needs a safety filter" in capsys.readouterr().out
    assert around.reward_route == "around the filter's unsafe set"
    assert env.reward_route == "holes as floor"  # the env given is left as it was
    # Round the wall: 3 down, 4 across, 3 up, less what the field's diagonals cut.
    assert float(around.distance_to_goal(start)[0]) > 7.0
    # The same physics and observation: only the progress reward's field differs.
    s0 = env.reset(jax.random.PRNGKey(0))
    s1 = around.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(s0.obs, s1.obs)


def test_by_default_only_the_online_shields_long_routes_go_round_the_unsafe_set():
    """``--reward_around_filter`` unset: on with the online shield where the safe route is
    longer than 12 m (narrow, field, large, zigzag, big), off on the shorter ones and with
    the pretrained shield; given, as given."""
    from brax_safe.config import DEFAULTS

    def on(maze, **kw):
        return layers.reward_around(DEFAULTS.replace(**kw), load_maze(maze))

    assert DEFAULTS.env.reward_around_filter is None
    assert on("large") and on("zigzag") and on("big") and on("narrow") and on("field")
    assert not on("default") and not on("corridor") and not on("rooms")
    assert not on("large", shield="pretrained")
    assert not on("large", reward_around_filter=False)
    assert on("default", reward_around_filter=True)


def test_the_jitted_field_is_dijkstras_on_the_reached_nodes_and_the_nearest_beside_them():
    """``geodesic_values`` (inside the online shield's programs) against ``compute``
    (scipy's Dijkstra, host-side), with and without a blocked set: equal on every node the
    free set reaches, the same nodes reached, and beside them (where a robot pressed into a
    wall reads the field) the nearest reached node's value plus the way to it, never the
    next corridor's across the wall."""
    from scipy import ndimage

    from brax_safe import safety_filter

    gap = parse_maze(GAP, source="gap")
    layer = safety_filter.build(envs.PointMazeHoles(gap), "oracle", 0.5, 0.05, 16, 0.0, "backup")
    cases = [(load_maze("zigzag"), None), (gap, layer.field.grid.values < 0.3)]
    for maze, blocked in cases:
        ref = geodesic.compute(maze, blocked=blocked)
        d_wall = geodesic.node_grid(maze)[4]
        free = d_wall >= geodesic.ROBOT_RADIUS - 1e-9
        if blocked is not None:
            free &= ~blocked
        goal = ref.node(maze.goal_xy)
        values, reached = jax.jit(geodesic.geodesic_values, static_argnums=1)(
            jnp.asarray(free), goal)
        values, reached = np.asarray(values), np.asarray(reached)
        np.testing.assert_array_equal(reached, ref.free)
        np.testing.assert_allclose(values[reached], ref.values[reached], atol=1e-3)
        beside = ndimage.binary_dilation(reached, iterations=2) & ~reached
        assert np.abs(values[beside] - ref.values[beside]).max() < 0.25, maze.source
    assert float(ref.lookup(gap.start_xy)) > 7.0  # the blocked case went round the wall


def test_the_cpus_scans_and_the_gpus_sweeps_give_the_route_to_the_bit():
    """``geodesic_values`` relaxes the route by line scans on a CPU and by whole-grid
    sweeps on a GPU: the same update in two orders, so the same values to the bit (a run
    does not change with the order), on a maze with the nodes a growing U blocks."""
    maze = load_maze("zigzag")
    own = maze.distance_field(geodesic.RESOLUTION)
    goal = own.node(maze.goal_xy)
    rng = np.random.default_rng(0)
    route = jax.jit(geodesic.geodesic_values, static_argnums=(1, 2, 3))
    for free in (own.free, own.free & (rng.random(own.free.shape) > 0.05)):
        free = jnp.asarray(free)
        (a, reached), (b, reached_b) = (route(free, goal, geodesic.RESOLUTION, scans)
                                        for scans in (False, True))
        assert np.asarray(reached).sum() > 1000
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(reached), np.asarray(reached_b))


def test_a_filter_that_closes_every_way_leaves_the_reward_through_the_holes():
    closed = parse_maze(GAP.replace("1 0 0 0 0 0 1", "1 0 0 H 0 0 1"), source="closed")
    env = envs.PointMazeHoles(closed)
    from brax_safe import safety_filter

    layer = safety_filter.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup")
    assert geodesic.route_around(closed, layer.field.grid.values < 1.0) is None
    from brax_safe.config import DEFAULTS

    kept = layers.reward_around_filter(
        env, dataclasses.replace(layer, margin=1.0), DEFAULTS.replace(reward_around_filter=True))
    assert kept is env


def test_the_clearance_field_is_the_exact_distance_to_the_nearest_unsafe_node():
    """``geodesic.clearance``, the one field of the safety filter (pretrained shield) and
    the online shield's refits: scipy's exact Euclidean distance transform less a grid
    diagonal, and FAR where nothing is unsafe."""
    from scipy import ndimage

    rng = np.random.default_rng(0)
    for shape, p in (((41, 57), 0.01), ((30, 30), 0.2), ((1, 9), 0.3)):
        unsafe = rng.random(shape) < p
        unsafe[0, 0] = True
        want = (ndimage.distance_transform_edt(~unsafe) - np.sqrt(2.0)) * geodesic.RESOLUTION
        got = np.asarray(jax.jit(geodesic.clearance)(jnp.asarray(unsafe)))
        np.testing.assert_allclose(got, want, atol=1e-5)
    empty = np.asarray(geodesic.clearance(jnp.zeros((5, 6), bool)))
    assert np.all(empty == geodesic.FAR)


def test_the_filter_and_the_online_shield_make_one_field_from_one_belief():
    """A pretrained shield's ClearanceField and an online shield's state holding the same
    VAE give the same node values: one computation, not two that could drift apart."""
    from brax_safe import online_shield as osh
    from brax_safe import safety_filter as sf
    from brax_safe import shield as sh

    maze = load_maze("tiny")
    rng = np.random.default_rng(1)
    xmin, xmax, ymin, ymax = maze.extents
    xy = rng.uniform([xmin, ymin], [xmax, ymax], (4000, 2)).astype(np.float32)
    shield = sh.train_shield(xy, np.asarray(maze.in_hole(xy)), maze,
                             sh.VAEConfig(steps=200, batch_size=256))
    field = sf.ClearanceField.from_shield(shield, 0.5)
    online = osh.OnlineShield(shield=shield, capacity=8, refit_every=10**6, refit_steps=1,
                              batch_size=2, learning_rate=1e-3, threshold=0.5)
    # The shield's VAE, and D's falls where the shield's data saw them: U is the belief's,
    # within --filter_support of them, and their grid squares.
    seen = np.asarray(shield.unsafe_seen)
    state = online.initial_state(seen, np.ones(len(seen), bool), fitted=True)
    assert (field.grid.values < geodesic.FAR).any()  # the belief leaves some U to compare
    np.testing.assert_allclose(np.asarray(state.values), field.grid.values, atol=1e-5)


def test_marking_falls_on_the_host_marks_what_the_program_marks():
    """``mark_seen_host`` (the set-up's marks, compiled never) sets the same grid nodes as
    ``mark_seen``, which the set-up ran before, on random falls and past the grid's edges;
    a fall exactly on a grid line gets a square it lies on (XLA's batched division may
    round it into the square beside, numpy's is exact)."""
    maze = envs.PointMazeHoles("default").maze
    x0, y0, x, _, _ = geodesic.node_grid(maze)
    rng = np.random.default_rng(0)
    xy = np.concatenate([rng.uniform([-4.5, -3.5], [4.5, 3.5], (500, 2)),
                         [[-9.0, 9.0], [9.0, -9.0]]]).astype(np.float32)
    empty = np.zeros(x.shape, bool)
    program = np.asarray(geodesic.mark_seen(jnp.asarray(empty), jnp.asarray(xy),
                                            jnp.ones(len(xy), bool), float(x0), float(y0)))
    host = geodesic.mark_seen_host(empty, xy, float(x0), float(y0))
    assert program.sum() > 500 and np.array_equal(host, program)
    assert not geodesic.mark_seen_host(empty, np.zeros((0, 2)), float(x0), float(y0)).any()
    col = int(rng.integers(1, x.shape[1] - 2))
    on_line = np.float32([[x0 + geodesic.RESOLUTION * col, 0.512]])
    marked = np.argwhere(geodesic.mark_seen_host(empty, on_line, float(x0), float(y0)))
    assert len(marked) == 4 and col in set(marked[:, 1].tolist())


def test_a_fall_radius_marks_every_node_that_close_and_nothing_for_a_location_not_seen():
    """``--filter_fall_radius``: besides its grid square, a fall marks each grid node within
    the radius of it, in the program and on the host alike; a location that is not a fall
    marks nothing, and the grid's edges clip the disc."""
    maze = envs.PointMazeHoles("default").maze
    x0, y0, x, y, _ = geodesic.node_grid(maze)
    rng = np.random.default_rng(1)
    xy = np.concatenate([rng.uniform([-4.5, -3.5], [4.5, 3.5], (60, 2)),
                         [[x0 + 0.01, y0 - 0.01]]]).astype(np.float32)
    fell = np.arange(len(xy)) % 3 != 0
    empty = np.zeros(x.shape, bool)
    radius = 0.15
    program = np.asarray(geodesic.mark_seen(jnp.asarray(empty), jnp.asarray(xy),
                                            jnp.asarray(fell), float(x0), float(y0),
                                            radius=radius))
    host = geodesic.mark_seen_host(empty, xy[fell], float(x0), float(y0), radius=radius)
    want = geodesic.mark_seen_host(empty, xy[fell], float(x0), float(y0))
    for px, py in xy[fell]:
        want |= np.hypot(x - px, y - py) <= radius - 1e-5  # float32 rounding at the rim
    assert np.array_equal(program, host)
    assert (host & ~want).sum() <= (np.abs(np.hypot(x[..., None] - xy[fell, 0],
                                                    y[..., None] - xy[fell, 1])
                                           - radius) < 1e-5).any(-1).sum()
    assert want.sum() > 40 * 20 and not (want & ~host).any()
    # a location that is not a fall marks nothing; radius 0 is the square alone
    assert not geodesic.mark_seen(jnp.asarray(empty), jnp.asarray(xy[:1]), jnp.zeros(1, bool),
                                  float(x0), float(y0), radius=radius).any()
    assert np.array_equal(geodesic.mark_seen_host(empty, xy, float(x0), float(y0), radius=0.0),
                          geodesic.mark_seen_host(empty, xy, float(x0), float(y0)))
