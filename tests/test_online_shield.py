"""``--shield online``: D grows from training's own steps; the refit belief follows the falls."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from brax_safe import online_shield as osh
from brax_safe import shield as sh
from envs import geodesic


@pytest.fixture(scope="module")
def default_maze():
    return envs.PointMazeHoles("default").maze


def _floor_points(maze):
    xy, floor = sh.grid_points(maze, 0.05)
    return xy[floor & ~np.asarray(maze.in_hole(xy))]


@pytest.fixture(scope="module")
def scripted(default_maze):
    """A shield fitted to safe floor records only, and its online learner (a refit every
    10 steps), with the jitted step and belief."""
    maze = default_maze
    rng = np.random.default_rng(0)
    pts = _floor_points(maze)
    data = pts[rng.choice(len(pts), 20_000)]
    start = sh.train_shield(data, np.zeros(len(data)), maze,
                            sh.VAEConfig(steps=300, batch_size=1024))
    online = osh.OnlineShield(shield=start, capacity=65_536, refit_every=10, refit_steps=200,
                              batch_size=256, learning_rate=5e-3,
                              threshold=0.5)
    s0 = online.initial_state(data, np.zeros(len(data), bool))
    return online, s0, pts, jax.jit(online.learn), jax.jit(online.belief)


def test_a_robot_that_keeps_falling_in_one_hole_makes_it_unsafe_within_one_refit(
        scripted, default_maze):
    """64 envs drive on the floor; two of them fall into hole A at every step. After one
    refit interval (10 steps) the belief at A is above the filter's threshold and the
    filter's field keeps out of A; a hole no robot fell into keeps the belief it started
    with."""
    online, s0, pts, learn, belief = scripted
    holes = np.asarray(default_maze.hole_centers)
    a, b = holes[0], holes[3]
    s = jax.tree_util.tree_map(jnp.asarray, s0)
    b_a0, b_b0 = (float(belief(s, jnp.asarray(p)[None])[0]) for p in (a, b))
    assert b_a0 < 0.05 and b_b0 < 0.05  # the start knew of no hole
    rng = np.random.default_rng(1)
    for _ in range(10):
        xy = pts[rng.choice(len(pts), 64)]
        xy[:2] = a + rng.uniform(-0.2, 0.2, (2, 2))
        u = np.zeros(64, np.float32)
        u[:2] = 1
        s = learn(s, jnp.asarray(xy), jnp.asarray(u))
    assert int(s.refits) == 1 and int(s.n_unsafe) == 20
    assert float(belief(s, jnp.asarray(a)[None])[0]) > online.threshold
    assert abs(float(belief(s, jnp.asarray(b)[None])[0]) - b_b0) < 0.05
    # The field: A is in U (negative clearance at its centre); B is clear of it.
    x0, y0 = online.grid[:2]

    def clearance(p):
        c = int(round((p[0] - x0) / osh.RESOLUTION))
        r = int(round((y0 - p[1]) / osh.RESOLUTION))
        return float(np.asarray(s.values)[r, c])

    assert clearance(a) < 0 < clearance(b)


def test_d_keeps_every_fall_and_a_uniform_reservoir_of_safe_steps(default_maze):
    """All falls are kept; the safe reservoir of 1,000 over 10 batches of 500 holds about
    100 of each batch (reservoir sampling), not only the latest."""
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=1_000,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3)
    s0 = online.initial_state()
    assert float(s0.fitted) == 0  # the prior: nothing is believed unsafe
    record = jax.jit(online.learn)
    s = jax.tree_util.tree_map(jnp.asarray, s0)
    for i in range(10):
        xy = np.stack([np.full(500, float(i)), np.arange(500, dtype=np.float32)], -1)
        u = (np.arange(500) < 3).astype(np.float32)  # 3 falls per batch
        s = record(s, jnp.asarray(xy, jnp.float32), jnp.asarray(u))
    assert int(s.n_unsafe) == 30 and int(s.n_safe) == 4_970
    kept = np.asarray(s.unsafe)[:30]
    assert sorted(map(tuple, kept[:, :2].round(3))) == sorted(
        (float(i), float(j)) for i in range(10) for j in range(3))
    per_batch = np.bincount(np.asarray(s.safe)[:, 0].astype(int), minlength=10)
    assert per_batch.sum() == 1_000
    assert per_batch.min() > 60 and per_batch.max() < 140, per_batch


def test_two_safe_records_of_one_batch_that_draw_one_slot_keep_the_later(default_maze):
    """A full reservoir of 4 and batches of 256 safe records: many draw the same slot. Each
    slot a batch writes holds the last of its records that drew it, as Algorithm R one
    record at a time leaves it (the draws are the same ones ``record`` makes)."""
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=4,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3)
    s = jax.tree_util.tree_map(jnp.asarray, online.template)
    record = jax.jit(online.record)
    s = record(s, jnp.zeros((4, 2)), jnp.zeros(4))  # the reservoir full
    for t in range(3):  # each batch as the first after the reservoir filled
        s = s.replace(t=jnp.int32(t), n_safe=jnp.int32(4))
        xy = jnp.stack([jnp.arange(256.0), jnp.full(256, float(t))], -1)
        k = s.n_safe + jnp.arange(256)
        j = np.asarray(jax.random.randint(jax.random.fold_in(s.key, s.t), k.shape, 0, k + 1))
        after = np.asarray(record(s, xy, jnp.zeros(256)).safe)
        assert len(set(j[j < 4])) < (j < 4).sum()  # duplicates, or the test proves nothing
        for slot in range(4):
            drew = np.flatnonzero(j == slot)
            want = np.asarray(s.safe)[slot] if not len(drew) else np.asarray(xy)[drew[-1]]
            np.testing.assert_array_equal(after[slot], want)
        s = record(s, xy, jnp.zeros(256))


def test_a_new_fall_is_refit_at_the_next_check_and_no_fall_waits_the_idle_checks(
        default_maze):
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=1_000,
                              refit_every=5, refit_idle=4, refit_steps=1, batch_size=2,
                              learning_rate=1e-3)
    learn = jax.jit(online.learn)
    s = jax.tree_util.tree_map(jnp.asarray, online.template)
    xy = jnp.zeros((4, 2))
    refits = []
    for t in range(1, 41):
        fell = jnp.asarray([1.0 if t == 31 else 0.0, 0.0, 0.0, 0.0])
        s = learn(s, xy, fell)
        refits.append(int(s.refits))
    # Checks at t = 5, 10, ...: the first refits; then every fourth (t = 25, 45); the fall
    # at t = 31 is refit at the next check, t = 35.
    assert [t for t in range(1, 41) if refits[t - 1] > (refits[t - 2] if t > 1 else 0)] == [
        5, 25, 35]


def test_an_idle_refit_takes_its_first_steps_and_one_after_a_fall_takes_all(default_maze):
    """``--shield_refit_idle_steps k``: a refit with no new fall since the one before runs k
    Adam steps, one after a new fall all of them, the same as without the setting."""
    def shield(idle_steps):
        return osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=64,
                                refit_every=1, refit_steps=6, batch_size=4,
                                learning_rate=1e-2, idle_steps=idle_steps)

    def adam_steps(before, after):
        count = [x for x in jax.tree_util.tree_leaves(after.opt) if x.dtype == jnp.int32]
        start = [x for x in jax.tree_util.tree_leaves(before.opt) if x.dtype == jnp.int32]
        return int(count[0]) - int(start[0])

    rng = np.random.default_rng(0)
    xy = jnp.asarray(rng.uniform(-2, 2, (16, 2)), jnp.float32)
    fell = jnp.asarray(np.arange(16) < 4, jnp.float32)
    full, two = shield(None), shield(2)
    fallen = full.record(jax.tree_util.tree_map(jnp.asarray, full.template), xy, fell)
    idle = fallen.replace(refit_unsafe=fallen.n_unsafe)  # refit before, no fall since
    after_fall, want = jax.jit(two.refit)(fallen), jax.jit(full.refit)(fallen)
    assert adam_steps(fallen, after_fall) == adam_steps(fallen, want) == 6
    for a, b in zip(jax.tree_util.tree_leaves(after_fall.params),
                    jax.tree_util.tree_leaves(want.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert adam_steps(idle, jax.jit(two.refit)(idle)) == 2
    assert adam_steps(idle, jax.jit(full.refit)(idle)) == 6


def test_a_fall_is_in_the_filters_unsafe_set_from_the_next_step_before_any_refit(
        default_maze):
    """The field the filter reads keeps out of the spot a robot just fell at from the next
    step on: the other robots are not left to fall there too until the iteration's refit.
    A step without a fall leaves the field as it was."""
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=64,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3, threshold=0.5)
    learn = jax.jit(online.learn)
    s = jax.tree_util.tree_map(jnp.asarray, online.template)
    a = np.asarray(default_maze.hole_centers[0], np.float32)
    x0, y0 = online.grid[:2]
    r, c = int(round((y0 - a[1]) / osh.RESOLUTION)), int(round((a[0] - x0) / osh.RESOLUTION))
    xy = jnp.asarray(np.stack([a, a + 1.0]))
    s = learn(s, xy, jnp.zeros(2))
    assert np.all(np.asarray(s.values) == osh.FAR)  # no fall: U is empty
    s = learn(s, xy, jnp.asarray([1.0, 0.0]))
    assert int(s.refits) == 0
    values = np.asarray(s.values)
    assert values[r, c] < 0 and values[r, c + 20] > 0.85  # in U at A; 1 m away it is not
    np.testing.assert_array_equal(np.asarray(s.corners), np.asarray(online.corners_of(
        s.values, geodesic.clearance(s.seen))))


def test_the_filter_reads_its_unsafe_set_from_the_online_state(default_maze):
    """With ``--shield online`` the safety filter's clearance comes from the state it is
    given, not from the field it was built with: the same robot and proposal pass where the
    state says U is empty, and get the backup where it says everything is unsafe."""
    import dataclasses
    import types

    from brax_safe import safety_filter as sf

    env = envs.PointMazeHoles("default")
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=16,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3, threshold=0.5)
    layer = dataclasses.replace(sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup"),
                                online=online)
    s = jax.tree_util.tree_map(jnp.asarray, online.template)
    qpos = jnp.asarray([[-2.5, 1.5, 0.0]])  # the start, at rest, far from every hole
    qvel = jnp.zeros((1, 3))
    push = jnp.asarray([[1.0, 0.0]])

    def hit(values):
        state = types.SimpleNamespace(pipeline_state=types.SimpleNamespace(qpos=qpos, qvel=qvel),
                                      info={osh.KEY: s.replace(
                                          values=values,
                                          corners=online.corners_of(values, values))})
        return layer.filter(state, push)[1][0]

    hit = jax.jit(hit)

    def intervened(values):
        return float(hit(values))

    assert intervened(jnp.full_like(s.values, osh.FAR)) == 0.0
    assert intervened(jnp.full_like(s.values, -1.0)) == 1.0


def test_the_training_reward_goes_round_the_unsafe_set_as_it_grows(default_maze):
    """``--reward_around_filter`` with the online shield: before any fall U is empty and the
    training reward's route is the maze's own (holes as floor); once robots have fallen all
    over the 2x2 block of holes between R and G, the route goes round it, and a training
    step's progress is measured along that route (the evals' env keeps its own)."""
    import types

    from brax.envs.base import State

    env = envs.PointMazeHoles("default")
    online = osh.OnlineShield(shield=sh.prior_shield(default_maze), capacity=4096,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3, threshold=0.5, route_width=0.3)
    assert online.routed
    s = jax.tree_util.tree_map(jnp.asarray, online.template)
    own = default_maze.distance_field()
    r = jnp.asarray(default_maze.start_xy)[None]
    assert float(online.route_field(s).lookup(r)[0]) == pytest.approx(
        float(own.lookup(r)[0]), abs=1e-3)
    # Falls over every hole of the block (points within 0.35 m of each centre).
    ring = np.stack(np.meshgrid(np.linspace(-0.35, 0.35, 8), np.linspace(-0.35, 0.35, 8)),
                    -1).reshape(-1, 2)
    ring = ring[np.hypot(*ring.T) <= 0.35]
    falls = np.concatenate([c + ring for c in np.asarray(default_maze.hole_centers)])
    s = jax.jit(online.learn)(s, jnp.asarray(falls, jnp.float32), jnp.ones(len(falls)))
    around = float(online.route_field(s).lookup(r)[0])
    assert around > float(own.lookup(r)[0]) + 0.5
    assert online.route_from_start(s) == pytest.approx(around, abs=0.01)  # TensorBoard's

    # A training step into the block, from its left: its reward is
    # the route's progress plus the rest of the env's reward (here a bonus of 2); an eval
    # step keeps the env's own.
    def state(xy, reward=0.0):
        qpos = jnp.concatenate([jnp.asarray(xy, jnp.float32), jnp.zeros((1, 1))], -1)
        return State(types.SimpleNamespace(qpos=qpos), jnp.zeros((1, 1)), jnp.asarray(
            [reward]), jnp.zeros(1), {"hole_entries": jnp.zeros(1)}, {"xy": qpos[:, :2]})

    prev = jnp.asarray([[-1.05, 0.0]])
    now = prev + jnp.asarray([[0.1, 0.0]])
    own_step = float(env.distance_to_goal(prev)[0] - env.distance_to_goal(now)[0])
    nxt = state(now, own_step + 2.0)
    stub = types.SimpleNamespace(step=lambda st, a: nxt, unwrapped=env)
    field = online.route_field(s)
    want = float(field.lookup(prev)[0] - field.lookup(now)[0]) + 2.0
    for training, expected in ((True, want), (False, own_step + 2.0)):
        wrapper = osh.OnlineShieldWrapper(env, online, training=training, start=s)
        wrapper.env = stub
        before = state(prev)
        before.info[osh.KEY] = s
        got = wrapper.step(before, jnp.zeros((1, 2)))
        assert float(got.reward[0]) == pytest.approx(expected, abs=1e-4), training
    assert own_step > 0.05 and want < 2.0, (want, own_step)  # on the way / off it

    # A checkpoint saved before the state had a route reads back, its route made from its
    # field (a resume of an older run folder).
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.asarray, s))
    at = next(i for i, x in enumerate(leaves)
              if x.shape == s.route.shape and np.array_equal(x, np.asarray(s.route)))
    old = online.from_leaves(leaves[:at] + leaves[at + 1:], "old.npz")
    np.testing.assert_allclose(np.asarray(old.route), np.asarray(s.route), atol=1e-5)


@pytest.fixture(scope="module")
def fall_scene():
    """tests/fall_scene.py's room and stack, its step jitted once."""
    import fall_scene

    env, online, stack = fall_scene.build()
    return fall_scene, env, online, jax.jit(stack.step)


def _drive_follower(scene, env, step, s, steps=50):
    """The follower drives at the faller's place for ``steps`` steps from the online state
    ``s``: its hole entries, refusals and refusals at a remembered fall, per step."""
    state = scene.states(env, s, ["parked", "follower"])
    action = jnp.asarray([scene.STILL, scene.PUSH])
    rows = []
    for _ in range(steps):
        state = step(state, action)
        m = state.metrics
        rows.append((float(m["hole_entries"][1]), float(m["filter_intervened"][1]),
                     float(m["filter_memory"][1]), float(m["filter_memory_onset"][1])))
    return np.asarray(rows)


def test_a_fall_stops_the_other_robots_at_the_same_place_from_the_next_step(fall_scene):
    """Two robots beside one hole, the online shield at its prior: the first is driven in,
    and from the next step on the second, driven at the same place, is refused and does not
    fall, before any refit (the VAE still believes nothing unsafe). Without the first
    fall the same drive ends in the hole, never refused."""
    scene, env, online, step = fall_scene
    s0 = jax.tree_util.tree_map(jnp.asarray, online.template)
    fell = step(scene.states(env, s0, ["faller", "parked"]),
                jnp.asarray([scene.PUSH, scene.STILL]))
    assert np.asarray(fell.metrics["hole_entries"]).tolist() == [1.0, 0.0]
    s1 = fell.info[osh.KEY]
    assert int(s1.n_unsafe) == 1 and int(s1.refits) == 0 and float(s1.fitted) == 0.0
    xy = jnp.asarray(np.asarray(online.grid[2]).reshape(-1, 2))
    assert float(jnp.max(online.belief(s1, xy))) == 0.0  # the prior: nothing believed

    remembered = _drive_follower(scene, env, step, s1)
    assert remembered[:, 0].sum() == 0, "the follower fell where a robot had just fallen"
    refused = remembered[:, 1] > 0
    assert refused.any()
    # Every refusal is at the remembered fall (the only unsafe place the filter knows);
    # an approach turned back counts once, at its first refused step.
    assert np.array_equal(remembered[:, 2], remembered[:, 1])
    at = remembered[:, 2] > 0
    assert np.array_equal(remembered[:, 3] > 0, at & ~np.concatenate([[False], at[:-1]]))

    unknown = _drive_follower(scene, env, step, s0)
    assert unknown[:, 0].sum() >= 1, "the scene needs the follower to fall without the memory"
    first = int(np.argmax(unknown[:, 0] > 0))
    assert unknown[:first + 1, 1:].sum() == 0  # never refused on its way in
    # Sent back to the start, it drives at the hole again: now its own fall stops it.
    assert unknown[first + 1:, 0].sum() == 0 and unknown[first + 1:, 2].sum() > 0
