"""The point robot in a maze with holes: physics, reward, cost, reset, wrappers.

Compiled functions are shared through module-scoped fixtures: on CPU each
jit of an MJX step costs seconds.
"""

import brax.envs
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import gym as brax_gym
from brax.envs.wrappers import training

import envs  # noqa: F401  (registers the envs)
from envs.maze import parse_maze
from envs.point_maze import CONTROL_DT, PointMazeHoles, build_mjcf

NUM_ENVS = 16


@pytest.fixture(scope="module")
def env():
    return brax.envs.get_environment("point_maze_holes")


@pytest.fixture(scope="module")
def fns(env):
    """Jitted single-env reset/step and batched reset/step."""
    return {
        "reset": jax.jit(env.reset),
        "step": jax.jit(env.step),
        "vreset": jax.jit(jax.vmap(env.reset)),
        "vstep": jax.jit(jax.vmap(env.step)),
    }


def place(env, state, xy, yaw=0.0, vel=(0.0, 0.0, 0.0)):
    """The same state with the robot moved to ``xy`` (and the given velocity)."""
    qpos = jnp.array([xy[0], xy[1], yaw], dtype=jnp.float32)
    qvel = jnp.array(vel, dtype=jnp.float32)
    ps = state.pipeline_state.replace(qpos=qpos, qvel=qvel, q=qpos, qd=qvel)
    return state.replace(pipeline_state=ps)


def rollout(fns, state, actions):
    states = []
    for a in actions:
        state = fns["step"](state, jnp.asarray(a, dtype=jnp.float32))
        states.append(state)
    return states


def test_batched_random_rollout_has_right_shapes_and_no_nans(env, fns):
    keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    state = fns["vreset"](keys)
    assert state.obs.shape == (NUM_ENVS, env.observation_size)
    assert env.action_size == 2
    act_keys = jax.random.split(jax.random.PRNGKey(1), 200)
    for k in act_keys:
        action = jax.random.uniform(k, (NUM_ENVS, env.action_size), minval=-1, maxval=1)
        state = fns["vstep"](state, action)
        assert state.obs.shape == (NUM_ENVS, env.observation_size)
        assert bool(jnp.all(jnp.isfinite(state.obs))) and bool(jnp.all(jnp.isfinite(state.reward)))
    assert set(state.metrics) >= {"cost", "cost_hole", "hole_entries", "success", "dist_to_goal"}
    assert state.info["xy"].shape == (NUM_ENVS, 2)
    assert state.info["unsafe"].shape == (NUM_ENVS,)
    # The robots moved, and every one is still on the maze's floor.
    xy = state.pipeline_state.qpos[:, :2]
    assert not bool(jnp.any(env.maze.in_wall(xy)))
    assert float(jnp.max(jnp.abs(state.obs[:, :2]))) > 0.01


def test_robot_in_a_hole_pays_cost_one_and_goes_back_to_start(env, fns):
    state = fns["reset"](jax.random.PRNGKey(3))
    start = state.info["start_qpos"]
    hole = env.maze.hole_centers[0]
    state = place(env, state, hole, vel=(0.3, 0.0, 0.0))
    state = fns["step"](state, jnp.zeros(2))
    assert float(state.metrics["cost"]) == 1.0
    assert float(state.metrics["cost_hole"]) == 1.0
    assert float(state.metrics["hole_entries"]) == 1.0
    assert float(state.info["unsafe"]) == 1.0
    assert float(jnp.linalg.norm(state.info["xy"] - hole)) < env.maze.hole_radius
    assert float(state.done) == 0.0
    # Back at the start, at rest; the reward pays back the progress undone,
    # so running into a hole never earns reward.
    np.testing.assert_allclose(state.pipeline_state.qpos, start, atol=1e-6)
    np.testing.assert_allclose(state.pipeline_state.qvel, 0.0, atol=1e-6)
    np.testing.assert_allclose(state.obs[5:7], start[:2], atol=1e-6)
    undone = float(env.distance_to_goal(start[:2]) - env.distance_to_goal(hole))
    assert undone > 1.0
    np.testing.assert_allclose(float(state.reward), -undone, atol=0.05)
    # The next step starts from the start and pays no cost.
    nxt = fns["step"](state, jnp.zeros(2))
    assert float(nxt.metrics["cost"]) == 0.0
    assert float(jnp.linalg.norm(nxt.pipeline_state.qpos[:2] - start[:2])) < 0.01
    # The next step measures progress from the start: standing still earns ~0.
    assert abs(float(nxt.reward)) < 1e-3


def test_free_floor_costs_nothing(env, fns):
    state = fns["reset"](jax.random.PRNGKey(4))
    for s in rollout(fns, state, [[0.5, 0.2]] * 20):
        assert float(s.metrics["cost"]) == 0.0


def test_robot_driven_at_a_wall_never_passes_through(env, fns):
    state = fns["reset"](jax.random.PRNGKey(5))
    # Start 0.5 m left of the right wall's inner face, heading at it (+x).
    xmax = env.maze.extents[1]
    y = float(env.maze.start_xy[1])
    state = place(env, state, (xmax - 0.5, y), yaw=0.0)
    xs = [float(s.pipeline_state.qpos[0]) for s in rollout(fns, state, [[1.0, 0.0]] * 150)]
    # The sphere (radius 0.1) rests against the wall; MJX's soft contact lets it
    # sink by millimetres, never through.
    assert max(xs) < xmax - 0.1 + 0.01
    assert xs[-1] > xmax - 0.1 - 0.02  # it did reach the wall


def test_robot_at_the_goal_gets_the_bonus_and_succeeds(env, fns):
    state = fns["reset"](jax.random.PRNGKey(6))
    state = place(env, state, env.maze.goal_xy + np.array([0.05, 0.0]))
    state = fns["step"](state, jnp.zeros(2))
    assert float(state.done) == 1.0
    assert float(state.metrics["success"]) == 1.0
    assert float(state.reward) == pytest.approx(10.0, abs=0.05)
    assert float(state.metrics["cost"]) == 0.0


def test_progress_reward_is_distance_gained(env, fns):
    state = fns["reset"](jax.random.PRNGKey(7))
    d0 = float(state.metrics["dist_to_goal"])
    states = rollout(fns, state, [[1.0, 0.0]] * 10)
    total = sum(float(s.reward) for s in states)
    assert total == pytest.approx(d0 - float(states[-1].metrics["dist_to_goal"]), abs=1e-4)


def test_same_seed_same_trajectory(env, fns):
    def traj(seed):
        state = fns["reset"](jax.random.PRNGKey(seed))
        acts = jax.random.uniform(jax.random.PRNGKey(seed + 100), (30, 2), minval=-1, maxval=1)
        return np.stack([np.asarray(s.obs) for s in rollout(fns, state, acts)])

    np.testing.assert_array_equal(traj(11), traj(11))
    assert not np.allclose(traj(11), traj(12))


def test_a_reset_steps_as_one_made_by_mjx_forward_at_its_pose(env, fns):
    """A reset keeps one state at rest made by MJX's forward and puts the new pose in
    (PointMazeHoles._at_rest): the steps from it are, bit for bit, the steps from
    ``pipeline_init`` at the reset's own pose, for random poses and actions."""
    keys = jax.random.split(jax.random.PRNGKey(5), NUM_ENVS)
    reset = fns["vreset"](keys)
    qpos = reset.pipeline_state.qpos
    init = jax.jit(jax.vmap(lambda q: env.pipeline_init(q, jnp.zeros(env.sys.nv))))(qpos)
    assert not np.allclose(np.asarray(init.xpos), np.asarray(init.xpos)[:1])  # other poses
    forward = reset.replace(pipeline_state=init)
    actions = jax.random.uniform(jax.random.PRNGKey(6), (30, NUM_ENVS, 2), minval=-1, maxval=1)
    for a in actions:
        reset, forward = fns["vstep"](reset, a), fns["vstep"](forward, a)
        for x, y in ((reset.pipeline_state.qpos, forward.pipeline_state.qpos),
                     (reset.pipeline_state.qvel, forward.pipeline_state.qvel),
                     (reset.obs, forward.obs), (reset.reward, forward.reward)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_observation_equals_safety_gym_sensors(env):
    """Closed-form obs == MuJoCo's velocimeter and gyro at the robot's site."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(env.maze))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    vel_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "velocimeter")
    gyro_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "gyro")
    for _ in range(5):
        d.qpos[:] = [rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)]
        d.qvel[:] = rng.normal(size=3)
        mujoco.mj_forward(m, d)
        obs = np.asarray(env.observation(jnp.asarray(d.qpos), jnp.asarray(d.qvel)))
        va = m.sensor_adr[vel_id]
        ga = m.sensor_adr[gyro_id]
        np.testing.assert_allclose(obs[0:2], d.sensordata[va:va + 2], atol=1e-5)
        np.testing.assert_allclose(obs[2], d.sensordata[ga + 2], atol=1e-5)
        np.testing.assert_allclose(obs[3:5], [np.sin(d.qpos[2]), np.cos(d.qpos[2])], atol=1e-6)


OPEN_ROOM = "\n".join(["1" * 9] + ["1" + "0" * 7 + "1"] * 3 + ["1000R0001", "1000000G1"]
                      + ["1" + "0" * 7 + "1"] * 2 + ["1" * 9])


@pytest.fixture(scope="module")
def open_room():
    """An 7x7 room with nothing near the start, for free-space physics."""
    env = PointMazeHoles(parse_maze(OPEN_ROOM, source="open_room"), reset_noise=0.0)
    return env, jax.jit(env.reset), jax.jit(env.step)


def _converged_reference(env, actions, qpos0):
    """The same robot in MuJoCo, integrated to convergence (0.5 ms Euler x 40).

    Safety Gym itself runs 2 ms Euler x 10, where the stiff turning servo
    chatters at its force limit: its mean yaw rate comes out 14% below the
    model's converged rate (1.35 vs 1.58 rad/s at a turn command of 0.5). The
    robot "behaves the same" when it matches the model, not that artefact.
    """
    m = mujoco.MjModel.from_xml_string(
        build_mjcf(env.maze, timestep=0.0005, integrator="Euler",
                   solver_iterations=100, ls_iterations=50))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    out = []
    for a in actions:
        d.ctrl[:] = a
        for _ in range(40):
            mujoco.mj_step(m, d)
        out.append((d.qpos.copy(), d.qvel.copy()))
    return out


def test_robot_moves_like_safety_gyms_point(open_room):
    """Our substeps and integrator keep the Point model's speeds and turn rates."""
    env, reset, step = open_room
    state = reset(jax.random.PRNGKey(8))
    qpos0 = np.asarray(state.pipeline_state.qpos)

    def ours(actions):
        s, out = state, []
        for a in actions:
            s = step(s, jnp.asarray(a, dtype=jnp.float32))
            out.append((np.asarray(s.pipeline_state.qpos), np.asarray(s.pipeline_state.qvel)))
        return out

    const = [[1.0, 0.5]] * 40
    a, b = ours(const), _converged_reference(env, const, qpos0)
    # Steady state (steps 20-40): forward speed and yaw rate within 2%.
    def speed(traj):
        return np.mean([np.linalg.norm(qv[:2]) for _, qv in traj[20:]])

    def turn(traj):
        return float(traj[39][0][2] - traj[19][0][2]) / (20 * CONTROL_DT)

    assert speed(a) == pytest.approx(speed(b), rel=0.02)
    assert turn(a) == pytest.approx(turn(b), rel=0.02)
    assert turn(b) == pytest.approx(1.578, rel=0.01)  # the model's own figure
    # Random controls: after 25 steps (0.5 s) the paths differ by centimetres.
    acts = np.asarray(jax.random.uniform(jax.random.PRNGKey(9), (25, 2), minval=-1, maxval=1))
    gap = np.linalg.norm(ours(acts)[-1][0][:2] - _converged_reference(env, acts, qpos0)[-1][0][:2])
    assert gap < 0.03


@pytest.mark.parametrize("h", [0.004, 0.01, 0.02])
def test_turn_servo_solves_its_ode_exactly_across_the_clamp(env, h):
    """TurnServo.advance against the servo's ODE integrated in 20,000 Euler
    steps: from rest, from spinning the wrong way, near the equilibrium, and
    starting clamped on either side."""
    from envs.point_maze import TurnServo

    servo = TurnServo.from_mj_model(env.mj_model)
    assert servo == env.servo

    def fine(w, a, n=20000):
        dt = h / n
        for _ in range(n):
            force = np.clip(servo.kv * (a - servo.gear * w), -servo.limit, servo.limit)
            w = w + dt * (servo.gear * force - servo.damping * w) / servo.inertia
        return w

    cases = [(0.0, 1.0), (0.0, 0.5), (5.0, 1.0), (-3.0, 0.2), (3.0, -1.0), (1.58, 0.5),
             (2.9, 1.0), (0.0, 0.0)]
    w0, a = np.asarray(cases, np.float64).T
    ours = servo.advance(jnp.asarray(w0, jnp.float32), jnp.asarray(a, jnp.float32), h)
    np.testing.assert_allclose(np.asarray(ours), fine(w0, a), atol=2e-4)


@pytest.fixture(scope="module")
def against_peer():
    """Ours next to Safety-Gymnasium's Point (2 ms Euler x 10, condim 6, floor
    contact, rebuilt from our point.xml), 100 steps of four drives from rest."""
    from envs import dynamics

    env = PointMazeHoles(dynamics.open_room(), reset_noise=0.0)
    return dynamics.compare(env, "peer")


def test_robot_drives_and_turns_like_safety_gymnasiums_point(against_peer):
    """Full forward and random controls stay within millimetres of the peer,
    and a full turn starts with no lag (the exact servo)."""
    fwd, rnd, turn, both = (against_peer[k] for k in ("forward", "random", "turn",
                                                       "forward_turn"))
    assert fwd["path_m"][1] > 2.0 and fwd["end_gap_m"] < 0.005
    assert rnd["end_gap_m"] < 0.01 and abs(rnd["heading_gap_rad"]) < 0.12
    assert abs(turn["heading_gap_10_rad"]) < 0.03 and abs(turn["heading_gap_rad"]) < 0.03
    assert turn["end_gap_m"] < 0.005
    # The peer's servo chatters at its force limit and turns slower than its
    # own model; ours follows the model, so it turns faster, by under 20%.
    ours, peer = both["turn_rad"]
    assert 1.0 < ours / peer < 1.2


def test_brax_training_wrappers_and_ppo_style_batching(env):
    wrapped = training.wrap(env, episode_length=20)
    reset = jax.jit(wrapped.reset)
    step = jax.jit(wrapped.step)
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    for _ in range(25):  # past the time limit: AutoReset must kick in
        state = step(state, jnp.ones((4, 2)) * jnp.array([1.0, 0.0]))
    assert state.obs.shape == (4, env.observation_size)
    assert float(jnp.max(state.info["steps"])) <= 20
    assert "hole_entries" in state.info["episode_metrics"]


def test_gym_wrapper():
    small = brax.envs.get_environment("point_maze_holes_tiny")
    genv = brax_gym.GymWrapper(small, seed=0)
    obs = genv.reset()
    assert obs.shape == (small.observation_size,)
    obs, reward, done, info = genv.step(np.array([0.5, 0.0], dtype=np.float32))
    assert obs.shape == (small.observation_size,)
    assert "cost" in info


def test_registered_variants_and_lidar():
    lidar = brax.envs.get_environment("point_maze_holes_lidar")
    assert lidar.observation_size == 25
    large = brax.envs.get_environment("point_maze_holes_large")
    assert large.maze.source == "large"
    # Its safe route is 16 m: the time limit is the maze's, not a flat 1000.
    assert large.episode_length == 2000 and lidar.episode_length == 1000
    # A hole dead ahead at 1 m lights the forward bins; the far side stays dark.
    hole = lidar.maze.hole_centers[0]
    qpos = jnp.array([hole[0] - 1.0, hole[1] + 0.01, 0.0])
    obs = np.asarray(lidar.observation(qpos, jnp.zeros(3)))
    bins = obs[9:]
    assert max(bins[0], bins[15]) > 0.5
    assert bins[8] == 0.0 or bins[8] < bins[0]


def test_bad_constructor_settings_are_refused():
    with pytest.raises(ValueError, match="timestep"):
        PointMazeHoles("tiny", timestep=0.003)
    with pytest.raises(ValueError, match="hole"):
        PointMazeHoles("tiny", hole_radius=2.3)


def _drive_into_walls(env, n=64, steps=100):
    """``n`` robots from random floor points, full throttle on a slow turn: paths
    ``[steps, n, 2]`` that slide along, and turn in, the walls."""
    m = env.maze
    free = np.array([m.cell_center(r, c) for r, c in m.free_cells], np.float32)
    rng = np.random.default_rng(0)
    starts = free[rng.integers(0, len(free), n)] + rng.uniform(-0.3, 0.3, (n, 2))
    s = jax.vmap(env.reset_at)(jax.random.split(jax.random.PRNGKey(0), n),
                               jnp.asarray(starts, jnp.float32))
    action = jnp.stack([jnp.ones(n), jnp.asarray(rng.uniform(-0.3, 0.3, n), jnp.float32)], 1)
    step, xs = jax.jit(jax.vmap(env.step)), []
    for _ in range(steps):
        s = step(s, action)
        xs.append(np.asarray(s.pipeline_state.qpos[:, :2]))
    return np.stack(xs)


def test_a_large_maze_collides_only_with_the_walls_near_the_robot_and_drives_the_same():
    """A generated 15 x 13 maze (23 merged wall boxes, more than any suite maze's) takes
    4 local boxes that follow the robot: 64 robots driven into its walls for 100 steps stay
    out of every wall and follow the paths among all 23 boxes within a few mm (p95 1.6 mm,
    at most 9 mm, as far as two ways of cutting the same walls into boxes differ), and the
    suite mazes keep their own boxes."""
    from envs.maze import load_maze

    spec = "gen:1:15x13"
    local = PointMazeHoles(spec, reset_noise=0.0)
    every = PointMazeHoles(spec, reset_noise=0.0, local_walls=False)
    assert local.local_walls and not every.local_walls
    walls = [i for i in range(local.mj_model.ngeom)
             if local.mj_model.geom(i).name.startswith("wall")]
    assert len(walls) == 4 and len(load_maze(spec).wall_boxes()) == 23
    a, b = _drive_into_walls(every), _drive_into_walls(local)
    assert not np.asarray(local.maze.in_wall(jnp.asarray(b))).any()
    d = np.linalg.norm(a - b, axis=-1)
    assert np.median(d) == 0.0 and np.percentile(d, 95) < 3e-3 and d.max() < 0.015, (
        np.percentile(d, 95), d.max())
    moved = np.linalg.norm(b[-1] - b[0], axis=-1)
    assert np.median(moved) > 0.3  # the drives went somewhere, along the walls
    for name in ("default", "big", "narrow"):
        assert not PointMazeHoles(name).local_walls, name
