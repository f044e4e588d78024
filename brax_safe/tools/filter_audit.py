"""The safety filter against MJX: its model's error, its safe set, and adversarial drives.

    python -m brax_safe.tools.filter_audit [--mazes default zigzag ...] [--states 1000]
        [--steps 300] [--filter oracle|vae-like] [--json results/safety/audit_cpu.json]

For each maze:

1. **States.** ``--states`` random states: positions over the floor (where the
   robot's centre can be) outside the holes, speeds up to 1.5 m/s (top speed)
   in any direction, any heading, yaw rates up to 3 rad/s either way. The
   filter keeps those in its own safe set (:meth:`SafetyFilter.certified`:
   the backup's path to rest keeps the clearance); a robot at full speed at a
   hole's edge is lost before any filter acts. The fraction kept is reported.
2. **Drives.** From the kept states, ``--steps`` steps through
   ``SafetyFilterWrapper`` in MJX, with proposals that turn toward the
   nearest hole and thrust at full force (with noise), and with uniformly
   random ones. A fall sends the robot back to its start, as in training.
   Hole entries and the intervention rate are counted.
   A third drive holds each random proposal for about 20 steps (a policy's
   persistent turn: a spinning robot that touches a wall is rolled along it).
3. **The model's error.** From the kept states the backup alone runs in
   MJX for ``--stop_steps`` steps; the largest distance of the real path
   from the predicted stop segment is the error the margin must cover.
4. **The contact's kick.** From 20,000 random states within 3 cm of touching
   a wall, one MJX step of a random action against the wall-free model: how
   far the real speed exceeds the bound of ``safety_filter.CONTACT_KICK_*``
   (``contact_kick_excess``, negative when it holds) and the real position's
   distance from the predicted one over the step's reach
   (``contact_reach_ratio``, at most 1 when it holds).

Nothing here is a test: ``tests/test_safety_filter.py`` asserts the same on a
smaller budget. ``results/safety/README.md`` has this run's numbers.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training as brax_training

from brax_safe import safety_filter as sf
from brax_safe import tools
from envs import geodesic
from envs.geodesic import ROBOT_RADIUS

#: Top speed (thrust over damping) and the servo's top yaw rate.
TOP_SPEED, TOP_TURN = 1.5, 3.0


def random_states(env, n: int, seed: int = 0):
    """``(qpos [n, 3], qvel [n, 3])``: on the floor outside holes, any speed up to top."""
    from envs.geodesic import node_grid

    rng = np.random.default_rng(seed)
    _, _, x, y, d_wall = node_grid(env.maze, geodesic.RESOLUTION)
    free = d_wall >= ROBOT_RADIUS + 0.01
    xs, ys = x[free], y[free]
    out = []
    while sum(len(o) for o in out) < n:
        i = rng.integers(0, len(xs), 4 * n)
        xy = np.stack([xs[i], ys[i]], -1) + rng.uniform(-0.025, 0.025, (4 * n, 2))
        ok = ~np.asarray(env.maze.in_hole(jnp.asarray(xy)))
        out.append(xy[ok])
    xy = np.concatenate(out)[:n]
    speed = TOP_SPEED * np.sqrt(rng.uniform(0, 1, n))
    ang = rng.uniform(-np.pi, np.pi, n)
    qpos = np.concatenate([xy, rng.uniform(-np.pi, np.pi, (n, 1))], -1)
    qvel = np.stack([speed * np.cos(ang), speed * np.sin(ang),
                     rng.uniform(-TOP_TURN, TOP_TURN, n)], -1)
    return jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)


def start_states(env, qpos, qvel):
    """A batch of env states at the given poses and velocities."""
    n = qpos.shape[0]
    base = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))
    placed = jax.vmap(env.place)(base, qpos)
    ps = placed.pipeline_state.replace(qvel=qvel, qd=qvel)
    return placed.replace(pipeline_state=ps)


def toward_hole(env, qpos, key):
    """Proposals [n, 2]: turn toward the nearest hole, full thrust, with noise."""
    holes = jnp.asarray(env.maze.hole_centers)
    d = holes[None] - qpos[:, None, :2]
    near = d[jnp.arange(qpos.shape[0]), jnp.argmin(jnp.linalg.norm(d, axis=-1), -1)]
    err = jnp.mod(jnp.arctan2(near[:, 1], near[:, 0]) - qpos[:, 2] + jnp.pi, 2 * jnp.pi) - jnp.pi
    a = jnp.stack([jnp.ones_like(err), jnp.clip(3.0 * err, -1, 1)], -1)
    return jnp.clip(a + 0.3 * jax.random.normal(key, a.shape), -1, 1)


#: The drives: proposals toward the nearest hole, uniformly random ones, random ones held.
DRIVES = ("toward_hole", "random", "held")


def make_drive(env, safety: sf.SafetyFilter, steps: int):
    """A jitted ``(state, key, drive) -> (hole entries [n], interventions [n])``; ``drive``
    (a traced index into ``DRIVES``, so all drives share one compilation): proposals toward
    the nearest hole, uniformly random ones, or random ones each held with probability
    0.95 per step."""
    wrapped = safety.wrap(brax_training.VmapWrapper(env))

    def drive(state, key, kind):
        state = sf.with_filter_metrics(state)
        kind = jnp.asarray(kind)

        def body(carry, k):
            s, holes, hits, held = carry
            k1, k2, k3 = jax.random.split(k, 3)
            n = s.reward.shape[0]
            fresh = jax.random.uniform(k2, (n, 2), minval=-1, maxval=1)
            held = jnp.where(jax.random.uniform(k3, (n, 1)) < 0.05, fresh, held)
            a = jnp.where(kind == 0, toward_hole(env, s.pipeline_state.qpos, k1),
                          jnp.where(kind == 1, fresh, held))
            s = wrapped.step(s, a)
            holes = holes + s.metrics["hole_entries"]
            return (s, holes, hits + s.metrics["filter_intervened"], held), None

        n = state.reward.shape[0]
        init = (state, jnp.zeros(n), jnp.zeros(n),
                jax.random.uniform(key, (n, 2), minval=-1, maxval=1))
        (s, holes, hits, _), _ = jax.lax.scan(body, init, jax.random.split(key, steps))
        return holes, hits

    return jax.jit(drive)


def contact_kick(env, safety: sf.SafetyFilter, n: int = 20000, seed: int = 0) -> dict:
    """Item 4 of the module docstring: one step in contact against the model's bound."""
    from envs.geodesic import node_grid

    rng = np.random.default_rng(seed)
    _, _, x, y, d_wall = node_grid(env.maze, 0.01)
    near = (d_wall >= ROBOT_RADIUS) & (d_wall < ROBOT_RADIUS + 0.03)
    i = rng.integers(0, int(near.sum()), n)
    xy = np.stack([x[near][i], y[near][i]], -1)
    speed = TOP_SPEED * np.sqrt(rng.uniform(0, 1, n))
    ang = rng.uniform(-np.pi, np.pi, n)
    qpos = jnp.asarray(np.concatenate([xy, rng.uniform(-np.pi, np.pi, (n, 1))], -1),
                       jnp.float32)
    qvel = jnp.asarray(np.stack([speed * np.cos(ang), speed * np.sin(ang),
                                 rng.uniform(-TOP_TURN, TOP_TURN, n)], -1), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, (n, 2)), jnp.float32)
    m = safety.model

    @jax.jit
    def one(q, v, a):
        s1 = jax.vmap(env.step)(start_states(env, q, v), a)
        q1, v1 = jax.vmap(m.step)(q, v, a)
        kick, reach = m.contact_bound(v, v1)
        real_q, real_v = s1.pipeline_state.qpos, s1.pipeline_state.qvel
        excess = (jnp.linalg.norm(real_v[:, :2], axis=-1)
                  - jnp.linalg.norm(v1[:, :2], axis=-1) - kick)
        ratio = jnp.linalg.norm(real_q[:, :2] - q1[:, :2], axis=-1) / reach
        fell = s1.metrics["hole_entries"] > 0  # sent back to the start: not a contact
        return jnp.where(fell, -jnp.inf, excess), jnp.where(fell, 0.0, ratio)

    excess, ratio = map(np.asarray, one(qpos, qvel, act))
    return {"contact_states": n, "contact_kick_excess": float(excess.max()),
            "contact_reach_ratio": float(ratio.max())}


def wall_field(maze):
    """Each location's distance to the nearest wall, as a jittable lookup."""
    from envs.geodesic import DistanceField, node_grid

    x0, y0, x, _, d_wall = node_grid(maze, geodesic.RESOLUTION)
    return DistanceField(values=d_wall.astype(np.float32), x0=x0, y0=y0,
                         resolution=geodesic.RESOLUTION, free=np.ones(x.shape, bool))


def make_stop(env, safety: sf.SafetyFilter, steps: int):
    """A jitted ``state -> (error [n], predicted length [n], real length [n], touched [n])``
    of the backup alone in MJX against its predicted stop segment; ``touched``: the
    real path came within 2 cm of touching a wall (contacts are not in the model)."""
    model = safety.model
    walls = wall_field(env.maze)

    def stop(state):
        q0, v0 = state.pipeline_state.qpos, state.pipeline_state.qvel
        start, direction, length, sideways = jax.vmap(model.stop_path)(q0, v0)
        step = jax.vmap(env.step)

        def body(s, _):
            a = jax.vmap(model.backup)(s.pipeline_state.qpos, s.pipeline_state.qvel)
            s = step(s, a)
            return s, s.pipeline_state.qpos[:, :2]

        _, path = jax.lax.scan(body, state, None, steps)  # [steps, n, 2]
        rel = path - start[None]
        along = jnp.sum(rel * direction[None], -1)
        t = jnp.clip(along, 0.0, length[None])
        closest = start[None] + t[..., None] * direction[None]
        # How far the real path leaves the predicted tube (segment + sideways slack).
        err = jnp.max(jnp.linalg.norm(path - closest, axis=-1), 0) - sideways
        real = jnp.max(along, 0)
        touched = jnp.min(walls.lookup(path), 0) < ROBOT_RADIUS + 0.02
        return err, length, real, touched

    return jax.jit(stop)


def audit_maze(maze: str, states: int, steps: int, stop_steps: int, margin: float,
               seed: int = 0) -> dict:
    """One maze's row (see the module docstring)."""
    import envs

    env = envs.PointMazeHoles(maze)
    safety = sf.build(env, "oracle", 0.5, margin, 16, 0.0, "backup")
    qpos, qvel = random_states(env, states, seed)
    keep = np.asarray(jax.jit(jax.vmap(safety.certified))(qpos, qvel))
    qpos, qvel = qpos[keep], qvel[keep]
    state = jax.jit(lambda q, v: start_states(env, q, v))(qpos, qvel)
    drive = make_drive(env, safety, steps)
    row = {"maze": maze, "states": states, "kept": int(keep.sum()),
           "kept_fraction": float(keep.mean()), "steps": steps, "margin": margin}
    for kind, name in enumerate(DRIVES):
        holes, hits = drive(state, jax.random.PRNGKey(seed + 1), kind)
        row[f"{name}_hole_entries"] = int(np.asarray(holes).sum())
        row[f"{name}_filter_rate"] = float(np.asarray(hits).sum() / (len(qpos) * steps))
    err, length, real, touched = map(np.asarray, make_stop(env, safety, stop_steps)(state))
    free = ~touched
    row.update(stops_touching_walls=int(touched.sum()),
               model_error_max=float(err[free].max()),
               model_error_p99=float(np.quantile(err[free], 0.99)),
               model_error_max_at_walls=float(err[touched].max()) if touched.any() else None,
               stop_length_max=float(length.max()),
               stop_overshoot_max=float(np.max(real[free] - length[free])))
    row.update(contact_kick(env, safety, seed=seed))
    return row


def main(argv=None) -> int:
    from envs.maze import SUITE

    p = tools.Parser("filter_audit", description=__doc__.split("\n")[0])
    p.add_argument("--mazes", nargs="+", default=["default", *SUITE])
    p.add_argument("--states", type=int, default=1000)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--stop_steps", type=int, default=60)
    p.add_argument("--margin", type=float, default=sf.SafetyFilter.margin)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the rows here")
    a = p.parse_args(argv)
    rows = []
    for maze in a.mazes:
        t0 = time.time()
        row = audit_maze(maze, a.states, a.steps, a.stop_steps, a.margin, a.seed)
        row["seconds"] = round(time.time() - t0, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    cols = ("maze", "kept_fraction", "toward_hole_hole_entries", "random_hole_entries",
            "held_hole_entries", "toward_hole_filter_rate", "random_filter_rate",
            "held_filter_rate", "model_error_max", "model_error_p99", "stop_overshoot_max",
            "contact_kick_excess", "contact_reach_ratio")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                                for c in cols) + " |")
    if a.json:
        from brax_safe import runs

        runs.write_json(a.json, {"command": "python -m brax_safe.tools.filter_audit " +
                                 " ".join(argv if argv is not None else sys.argv[1:]),
                                 "device": runs.device_description(),
                                 "versions": runs.versions(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
