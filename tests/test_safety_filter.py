"""The safety filter: its robot model and backup against MJX, adversarial drives with the
ground truth, recursive feasibility, and what it must let pass."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from fall_scene import ROOM  # a long open room, one hole; R 3 m west of it

import envs
from brax_safe import safety_filter as sf
from brax_safe.config import ConfigError, RunConfig
from brax_safe.tools import filter_audit as fa
from envs.maze import SUITE, parse_maze


@pytest.fixture(scope="module")
def room():
    env = envs.PointMazeHoles(parse_maze(ROOM, source="room"))
    safety = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup")
    wrapped = safety.wrap(brax_training.VmapWrapper(env))
    # Eager MJX dispatches op by op (seconds each on a CPU): jit what the tests call.
    fns = {"step": jax.jit(wrapped.step), "filter": jax.jit(wrapped.filter),
           "start": jax.jit(lambda q, v: fa.start_states(env, q, v)),
           "env_step": jax.jit(jax.vmap(env.step)),
           "backup": jax.jit(jax.vmap(safety.model.backup)),
           "path": jax.jit(jax.vmap(safety.model.stop_path))}
    return env, safety, fns, env.maze.hole_centers[0]


def _drive(room, xy, yaw, action, steps=200, speed=(0.0, 0.0)):
    """Drives one robot with a constant proposal through the filter."""
    env, _, fns, _ = room
    s = fns["start"](jnp.asarray([[xy[0], xy[1], yaw]], jnp.float32),
                     jnp.asarray([[speed[0], speed[1], 0.0]], jnp.float32))
    s = sf.with_filter_metrics(s)
    holes, hits, xs = 0.0, 0.0, []
    for _ in range(steps):
        s = fns["step"](s, jnp.asarray([action], jnp.float32))
        holes += float(s.metrics["hole_entries"][0])
        hits += float(s.metrics["filter_intervened"][0])
        xs.append(np.asarray(s.pipeline_state.qpos[0, :2]))
    return holes, hits, np.stack(xs)


def test_model_step_agrees_with_mjx(room):
    env, safety, fns, _ = room
    mstep = jax.jit(safety.model.step)
    rng = np.random.default_rng(0)
    s = fns["start"](jnp.array([[-2.0, 0.5, 0.3]]), jnp.zeros((1, 3)))
    q, v = s.pipeline_state.qpos[0], s.pipeline_state.qvel[0]
    for a in rng.uniform(-1, 1, (20, 2)).astype(np.float32):
        s, (q, v) = fns["env_step"](s, jnp.asarray(a)[None]), mstep(q, v, jnp.asarray(a))
    assert float(jnp.linalg.norm(q[:2] - s.pipeline_state.qpos[0, :2])) < 0.01


def test_backup_stops_on_its_predicted_segment_from_any_direction(room):
    """From top speed, along, across and against the heading and turning, the backup
    brings the robot to rest within the model's margin of its predicted path."""
    env, safety, fns, _ = room
    n = 8
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    q = jnp.asarray(np.stack([np.full(n, -3.0), np.full(n, 0.5), np.zeros(n)], -1), jnp.float32)
    v = jnp.asarray(np.stack([1.5 * np.cos(ang), 1.5 * np.sin(ang), np.linspace(-3, 3, n)], -1),
                    jnp.float32)
    s = fns["start"](q, v)
    start, direction, length, sideways = map(np.asarray, fns["path"](q, v))
    path = []
    for _ in range(60):
        s = fns["env_step"](s, fns["backup"](s.pipeline_state.qpos, s.pipeline_state.qvel))
        path.append(np.asarray(s.pipeline_state.qpos[:, :2]))
    path = np.stack(path)
    assert float(np.abs(np.asarray(s.pipeline_state.qvel[:, :2])).max()) < 0.02  # at rest
    along = np.clip(((path - start) * direction).sum(-1), 0, length)
    off = np.linalg.norm(path - (start + along[..., None] * direction), axis=-1) - sideways
    assert off.max() < safety.margin / 2, off.max()
    beyond = ((path - start) * direction).sum(-1).max(0) - length
    assert beyond.max() < safety.margin / 2, beyond.max()


def test_a_robot_driven_straight_at_a_hole_is_stopped_before_it(room):
    env, _, _, hole = room
    start = env.maze.start_xy
    holes, hits, xs = _drive(room, start, 0.0, [1.0, 0.0])
    assert holes == 0, "the filter let the robot into the hole"
    assert hits > 0
    assert np.all(np.linalg.norm(xs - hole, axis=-1) > env.maze.hole_radius)
    # The drive is aimed at the hole: it lies on the straight line ahead of the start.
    assert abs(float(hole[1] - start[1])) < 1e-6 and hole[0] > start[0]


def test_each_step_the_filter_replaces_costs_the_intervention_penalty(room):
    """``--intervention_penalty``: the reward of a replaced step is the env's less the
    penalty, of a step let pass the env's; the robot moves the same either way."""
    env, safety, fns, _ = room
    charged = jax.jit(dataclasses.replace(safety, intervention_penalty=0.25)
                      .wrap(brax_training.VmapWrapper(env)).step)
    s = fns["start"](jnp.asarray([[*env.maze.start_xy, 0.0]], jnp.float32), jnp.zeros((1, 3)))
    s = sf.with_filter_metrics(s)
    action = jnp.asarray([[1.0, 0.0]], jnp.float32)  # straight at the hole
    hits = []
    for _ in range(120):
        free, paid = fns["step"](s, action), charged(s, action)
        hit = float(free.metrics["filter_intervened"][0])
        hits.append(hit)
        np.testing.assert_allclose(float(paid.reward[0]), float(free.reward[0]) - 0.25 * hit,
                                   atol=1e-6)
        np.testing.assert_allclose(paid.pipeline_state.qpos, free.pipeline_state.qpos)
        s = free
    assert 0 < sum(hits) < len(hits)  # both kinds of step were seen


def test_a_robot_driving_past_a_hole_with_0_3_m_clearance_is_not_touched(room):
    env, _, _, hole = room
    lane = np.array([hole[0] - 3.0, hole[1] + env.maze.hole_radius + 0.3])
    holes, hits, xs = _drive(room, lane, 0.0, [1.0, 0.0], steps=250)
    assert xs[:, 0].max() > hole[0] + 1.0  # it drove past at speed
    assert holes == 0 and hits == 0


def test_a_robot_held_still_beside_a_hole_can_leave(room):
    """At rest 3 cm from the hole's edge (inside the clearance), facing it: a proposal
    leading away passes, one leading in is replaced."""
    env, safety, fns, hole = room
    assert 0.03 < safety.clearance
    xy = np.array([hole[0] - env.maze.hole_radius - 0.03, hole[1]])
    s = fns["start"](jnp.asarray([[xy[0], xy[1], 0.0]], jnp.float32), jnp.zeros((1, 3)))
    away, hit_away = fns["filter"](s, jnp.array([[-1.0, 0.0]]))
    into, hit_into = fns["filter"](s, jnp.array([[1.0, 0.0]]))
    assert float(hit_away[0]) == 0 and np.allclose(away, [[-1.0, 0.0]])
    assert float(hit_into[0]) == 1
    holes, _, xs = _drive(room, xy, 0.0, [-1.0, 0.0], steps=60)
    assert holes == 0 and xs[-1, 0] < xy[0] - 0.5  # it left


def test_a_refused_proposal_keeps_its_turn_without_thrust_where_that_is_certified(room):
    """``nearest``: on the approach to a hole, where the proposal is refused, the robot
    first coasts with the proposal's turn, and the backup brakes only once that is refused
    too; ``backup`` brakes at once. Both count each refusal as an intervention."""
    env, safety, _, hole = room
    nearest = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "nearest")
    x = np.linspace(hole[0] - 3.0, hole[0] - 0.3, 2701)  # 1 mm apart, heading at the hole
    q = jnp.asarray(np.stack([x, np.full_like(x, hole[1]), np.zeros_like(x)], -1), jnp.float32)
    a = jnp.broadcast_to(jnp.asarray([1.0, 0.3]), (x.size, 2))
    run = {name: jax.jit(jax.vmap(f.filter_one)) for name, f in
           (("nearest", nearest), ("backup", safety))}
    for speed in (0.0, 0.5, 1.0):
        v = jnp.broadcast_to(jnp.asarray([speed, 0.0, 0.0]), q.shape)
        backup = np.asarray(jax.vmap(safety.model.backup)(q, v))
        act, hit, _ = map(np.asarray, run["nearest"](q, v, a))
        passed = np.all(np.isclose(act, a), -1)
        coast = np.all(np.isclose(act, [0.0, 0.3]), -1)
        braked = np.all(np.isclose(act, backup), -1) & ~coast
        assert (passed | coast | braked).all()
        # In that order along the approach: far off it passes, then it coasts, then brakes.
        assert passed.any() and coast.any() and braked.any(), speed
        assert (np.flatnonzero(passed).max() < np.flatnonzero(coast).min()
                <= np.flatnonzero(coast).max() < np.flatnonzero(braked).min()), speed
        assert (hit == ~passed).all()
        b_act, b_hit, _ = map(np.asarray, run["backup"](q, v, a))
        assert np.array_equal(b_hit, hit)  # the same proposals are refused
        assert np.allclose(b_act[b_hit == 1], backup[b_hit == 1])


def test_the_intervention_metric_counts_each_replaced_action(room):
    env, _, fns, _ = room
    s = fns["start"](jnp.asarray([[*env.maze.start_xy, 0.0]], jnp.float32), jnp.zeros((1, 3)))
    s = sf.with_filter_metrics(s)
    replaced, counted = 0, 0.0
    for _ in range(120):
        proposal = jnp.array([[1.0, 0.0]])
        act, _ = fns["filter"](s, proposal)
        replaced += int(not np.allclose(act, proposal))
        s = fns["step"](s, proposal)
        counted += float(s.metrics["filter_intervened"][0])
    assert replaced > 0 and counted == replaced


def _adversarial(maze: str, states: int = 1000, steps: int = 300, fallback: str = "backup"):
    env = envs.PointMazeHoles(maze)
    safety = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, fallback)
    q, v = fa.random_states(env, states, seed=0)
    keep = np.asarray(jax.jit(jax.vmap(safety.certified))(q, v))
    state = jax.jit(lambda q, v: fa.start_states(env, q, v))(q[keep], v[keep])
    drive = fa.make_drive(env, safety, steps)
    out = {"kept": keep.mean()}
    for kind, name in enumerate(fa.DRIVES):
        holes, hits = drive(state, jax.random.PRNGKey(1), kind)
        out[name] = int(np.asarray(holes).sum())
        out[name + "_rate"] = float(np.asarray(hits).mean() / steps)
    return out


# The default fallback in CI; the braking backup alone (the default until 2026-12-18) is
# the slow run, as every suite maze is.
FALLBACKS = ["nearest", pytest.param("backup", marks=pytest.mark.slow)]


@pytest.mark.parametrize("fallback", FALLBACKS)
@pytest.mark.parametrize("maze", ["default"])
def test_no_state_in_the_safe_set_reaches_a_hole_with_the_oracle(maze, fallback):
    """The default maze; every maze of the suite is the slow test below (the contact
    ratchet that `narrow` showed has its own test here). 300 random states (any
    position on the floor, any speed up to top speed, any heading and yaw rate), those in
    the filter's safe set kept; 300 steps of proposals at the nearest hole at full thrust,
    of random ones, and of random ones held for about 20 steps: 0 hole entries, whether a
    refused proposal becomes the backup or the nearest certified candidate."""
    out = _adversarial(maze, states=300, fallback=fallback)  # the slow tests: 1,000
    assert out["kept"] > 0.5, out  # most of the floor at most speeds is recoverable
    assert out["toward_hole"] == 0 and out["random"] == 0 and out["held"] == 0, out
    assert out["toward_hole_rate"] > 0.05  # the filter did act
    assert out["random_rate"] < 0.05  # and random driving hardly needs it


@pytest.mark.slow
@pytest.mark.parametrize("maze", SUITE)
def test_no_state_in_the_safe_set_reaches_a_hole_on_every_suite_maze(maze):
    out = _adversarial(maze, fallback="nearest")  # the default
    assert out["toward_hole"] == 0 and out["random"] == 0 and out["held"] == 0, out


@pytest.mark.parametrize("fallback", FALLBACKS)
def test_an_accepted_step_leaves_a_backup_that_reaches_rest_outside_the_holes(fallback):
    """Recursive feasibility as a property: from random states in the safe set, take a
    random proposal through the filter (MJX steps what it executes); from there the backup
    alone runs to rest in MJX and never enters a hole, and the filter certifies that next
    state wherever it executed the proposal or (``nearest``) another candidate."""
    env = envs.PointMazeHoles("default")
    safety = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, fallback)
    q, v = fa.random_states(env, 1000, seed=3)
    q, v = q[np.asarray(jax.vmap(safety.certified)(q, v))], v[
        np.asarray(jax.vmap(safety.certified)(q, v))]

    @jax.jit
    def check(q, v, key):
        s = fa.start_states(env, q, v)
        a = jax.random.uniform(key, (q.shape[0], 2), minval=-1, maxval=1)
        act, hit, _ = safety.filter(s, a)
        backup = jax.vmap(safety.model.backup)(s.pipeline_state.qpos, s.pipeline_state.qvel)
        backed = (hit > 0) & jnp.all(act == backup, axis=-1)
        s = jax.vmap(env.step)(s, act)
        ok_next = jax.vmap(safety.certified)(s.pipeline_state.qpos, s.pipeline_state.qvel)

        def body(s, _):
            b = jax.vmap(safety.model.backup)(s.pipeline_state.qpos, s.pipeline_state.qvel)
            s = jax.vmap(env.step)(s, b)
            return s, s.metrics["hole_entries"]

        s, holes = jax.lax.scan(body, s, None, 60)
        return (hit, ok_next, holes.sum(0),
                jnp.linalg.norm(s.pipeline_state.qvel[:, :2], axis=-1), backed)

    hit, ok_next, holes, speed, backed = map(np.asarray, check(q, v, jax.random.PRNGKey(0)))
    accepted = hit == 0
    assert accepted.mean() > 0.9
    assert holes.sum() == 0
    assert ok_next[~backed].all()
    if fallback == "nearest":
        assert (~backed & ~accepted).any()  # a refused proposal became a candidate
    assert np.quantile(speed, 0.99) < 0.02  # the backup brought them to rest


def test_a_filter_on_an_env_without_the_robot_model_is_refused_with_one_line():
    class NoRobot:
        maze = envs.PointMazeHoles("default").maze

    cfg = RunConfig().replace(safety_filter="oracle")
    with pytest.raises(ConfigError, match="has no mj_model"):
        sf.from_config(cfg.filter, NoRobot(), None)
    import mujoco

    other = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body name='box'><joint type='slide'/><geom size='.1'/>"
        "</body></worldbody></mujoco>")
    with pytest.raises(sf.FilterError, match="no body named 'agent'"):
        sf.PointModel.from_mj_model(other)


def test_the_vae_clearance_field_keeps_a_grid_diagonal_from_every_unsafe_node():
    """The belief's unsafe set, a disc here (a fall at its centre supports it), lies inside
    the field's zero level: the field is a lower bound of the distance to it, so the
    filter's clearance holds."""
    maze = envs.PointMazeHoles(parse_maze(ROOM, source="room")).maze
    hole = maze.hole_centers[0]
    field = sf.ClearanceField.from_belief(
        maze, lambda xy: (jnp.linalg.norm(xy - hole, axis=-1) < 0.45).astype(jnp.float32), 0.5,
        unsafe_seen=np.asarray([hole], np.float32))
    rng = np.random.default_rng(0)
    pts = hole + rng.uniform(-1.5, 1.5, (4000, 2))
    pts = pts[np.asarray(fa.wall_field(maze).lookup(jnp.asarray(pts))) >= 0.1]  # the floor
    true = np.linalg.norm(pts - hole, axis=-1) - 0.45
    got = np.asarray(field(jnp.asarray(pts, jnp.float32)))
    assert np.all(got[true <= 0] <= 0)  # inside U the field says so
    pts, true, got = pts[true > 0], true[true > 0], got[true > 0]
    assert np.all(got <= true + field.lookup_error + 1e-6)
    assert np.mean(np.abs(got - true)) < 0.12  # and not far below it



def test_locations_the_data_saw_unsafe_are_in_u_where_the_belief_misses_them():
    """A belief that misses a hole entirely (0 everywhere) still leaves every location where
    D recorded u = 1 inside U, and the floor far from them clear."""
    maze = envs.PointMazeHoles(parse_maze(ROOM, source="room")).maze
    hole = np.asarray(maze.hole_centers[0])
    rng = np.random.default_rng(0)
    seen = hole + rng.uniform(-0.1, 0.1, (50, 2))
    field = sf.ClearanceField.from_belief(maze, lambda xy: jnp.zeros(xy.shape[:-1]), 0.5,
                                          unsafe_seen=seen)
    assert np.all(np.asarray(field(jnp.asarray(seen, jnp.float32))) <= 0)
    far = np.asarray(field(jnp.asarray([hole + [-2.0, 0.0]], jnp.float32)))
    assert far[0] > 1.5
    blind = sf.ClearanceField.from_belief(maze, lambda xy: jnp.zeros(xy.shape[:-1]), 0.5)
    assert np.all(np.asarray(blind(jnp.asarray(seen, jnp.float32))) > 100)  # no U at all


def test_a_step_in_contact_with_a_wall_stays_within_the_filters_contact_bound():
    """The measured constants the contact rule rests on: from random states within 3 cm of
    touching a wall (any speed, spin and action), one MJX step's speed exceeds the model's by
    less than the contact's kick, and lands within the step's reach of the prediction."""
    env = envs.PointMazeHoles("narrow")
    out = fa.contact_kick(env, sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup"), n=5000,
                          seed=1)
    assert out["contact_kick_excess"] < 0.0, out
    assert out["contact_reach_ratio"] <= 1.0, out


# A robot spinning along a wall toward a hole on `narrow`, recorded from a drive of held random
# proposals (`results/safety/README.md`, "The contact rule"): the wall's friction rolls the
# spinning sphere along the wall, which the wall-free model does not predict. The filter before
# its contact rule certified this state, accepted most of these proposals and let it in.
WALL_ROLL_QPOS = [-1.3731017112731934, 0.10383228212594986, -4.262241840362549]
WALL_ROLL_QVEL = [-0.3606983721256256, 0.6820316910743713, -2.9968769550323486]
WALL_ROLL_PROPOSALS = [[0.806689, 0.905719], [0.409565, 0.058177], [0.065062, -0.581787]]


def test_a_spinning_robot_at_a_wall_is_judged_by_the_contacts_worst_case():
    """Within a step's reach of a wall (this robot is 2.7 cm from one, at 0.77 m/s and
    spinning at 3 rad/s), the next state's clearance is the contact's worst case, well
    under what the wall-free model predicts; a robot at rest that hardly turns, at the same
    place, is judged by the model alone, so the rule does not freeze robots beside walls.

    (The recorded drive from this state no longer tells the rule's presence: the filter's
    later stop path rejects its proposals with or without it, so the rule is checked here,
    where it acts, and against MJX by the contact-bound test above.)"""
    env = envs.PointMazeHoles("narrow")
    safety = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup")
    qpos, qvel = jnp.asarray(WALL_ROLL_QPOS), jnp.asarray(WALL_ROLL_QVEL)
    _, gap = safety.field.clearance_and_gap(qpos[None, :2])
    assert float(gap[0]) < 0.03
    for proposal in map(jnp.asarray, WALL_ROLL_PROPOSALS):
        judged, _ = safety.next_clearance(qpos, qvel, proposal)
        wall_free = safety.path_clearance(*safety.model.step(qpos, qvel, proposal))
        assert float(judged) < float(wall_free) - 0.05
    at_rest = jnp.zeros(3)
    proposal = jnp.asarray([0.5, 0.0])
    judged, _ = safety.next_clearance(qpos, at_rest, proposal)
    wall_free = safety.path_clearance(*safety.model.step(qpos, at_rest, proposal))
    assert float(judged) == pytest.approx(float(wall_free))
