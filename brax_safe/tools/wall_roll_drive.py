"""Long drives through the oracle filter that find the contact ratchet (results/safety/README.md,
"The contact rule"). From random states in the filter's safe set, STEPS steps of proposals
that follow the geodesic route with noise (as a policy does), that head for the nearest hole,
or random ones each held for about 20 steps; prints each drive's hole entries, and the last
steps before the first entry (position, velocity, proposal, replaced or not, the stop path's
clearance, the position's clearance).

    python -m brax_safe.tools.wall_roll_drive MAZE STEPS ENVS

At 9bb9460, `narrow 2000 256` entered 1 hole on the route drive and 1 on the held one, each a
spinning robot rolled along a wall; at 6f799d5 (the contact rule) 0 and 0, and 0 on `field`.
2-core CPU, about 1.5 minutes per maze.
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training as brax_training

import envs
from brax_safe import safety_filter as sf
from brax_safe.tools import filter_audit as fa


def route(env, qpos, key):
    """Turn onto the geodesic field's descent, full thrust, with noise."""
    xy, h = qpos[:, :2], 0.01
    dx = env.distance_to_goal(xy + jnp.array([h, 0])) - env.distance_to_goal(xy - jnp.array([h, 0]))
    dy = env.distance_to_goal(xy + jnp.array([0, h])) - env.distance_to_goal(xy - jnp.array([0, h]))
    err = jnp.mod(jnp.arctan2(-dy, -dx) - qpos[:, 2] + jnp.pi, 2 * jnp.pi) - jnp.pi
    a = jnp.stack([jnp.ones_like(err), jnp.clip(3.0 * err, -1, 1)], -1)
    return jnp.clip(a + 0.5 * jax.random.normal(key, a.shape), -1, 1)


def main(maze: str, steps: int, n: int) -> None:
    env = envs.PointMazeHoles(maze)
    safety = sf.build(env, "oracle", 0.5, 0.05, 16, 0.0, "backup")
    wrapped = safety.wrap(brax_training.VmapWrapper(env))

    @jax.jit
    def drive(state, key, mode):
        state = sf.with_filter_metrics(state)

        def body(carry, k):
            s, holes, held = carry
            k1, k2, k3 = jax.random.split(k, 3)
            m = s.reward.shape[0]
            fresh = jax.random.uniform(k2, (m, 2), minval=-1, maxval=1)
            held = jnp.where(jax.random.uniform(k3, (m, 1)) < 0.05, fresh, held)
            q = s.pipeline_state.qpos
            a = jnp.where(mode == 0, route(env, q, k1),
                          jnp.where(mode == 1, fa.toward_hole(env, q, k1), held))
            s2 = wrapped.step(s, a)
            e = s2.metrics["hole_entries"]
            rec = (e > 0, q, s.pipeline_state.qvel, a, s2.metrics["filter_intervened"])
            return (s2, holes + e, held), rec

        m = state.reward.shape[0]
        init = (state, jnp.zeros(m), jnp.zeros((m, 2)))
        (_, holes, _), recs = jax.lax.scan(body, init, jax.random.split(key, steps))
        return holes, recs

    qpos, qvel = fa.random_states(env, 4 * n, 0)
    keep = np.asarray(jax.jit(jax.vmap(safety.certified))(qpos, qvel))
    state = jax.jit(lambda q, v: fa.start_states(env, q, v))(qpos[keep][:n], qvel[keep][:n])
    path = jax.jit(safety.path_clearance)
    for mode, name in enumerate(("route", "toward_hole", "held")):
        t0 = time.time()
        holes, recs = drive(state, jax.random.PRNGKey(1 + mode), jnp.asarray(mode))
        entered, q, v, a, replaced = map(np.asarray, recs)
        print(f"{name}: {int(holes.sum())} entries in {n} envs x {steps} steps "
              f"({time.time() - t0:.0f} s)", flush=True)
        for t, e in np.argwhere(entered)[:1]:
            for k in range(max(0, t - 12), t + 1):
                pc = float(path(jnp.asarray(q[k, e]), jnp.asarray(v[k, e])))
                d = float(safety.field(jnp.asarray(q[k, e][None, :2]))[0])
                print(f"  step {k}: qpos {q[k, e].round(4)} qvel {v[k, e].round(3)} "
                      f"proposal {a[k, e].round(2)} replaced {int(replaced[k, e])} "
                      f"path clearance {pc:.4f} clearance {d:.4f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
