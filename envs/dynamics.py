"""How our Point robot moves next to the same robot as users know it.

Two references, both plain CPU MuJoCo built from our own ``point.xml``:

- :func:`converged_model`: the robot integrated to convergence (0.5 ms Euler
  x 40 per 0.02 s step, solver at 100 iterations). The dynamics tests hold
  our steady speeds and yaw rates within 2% of it.
- :func:`peer_model`: Safety-Gymnasium's settings, rebuilt with ``MjSpec``:
  2 ms explicit Euler x 10, ``condim`` 6 on the robot's sphere, and the
  floor in contact with it. Its stiff turning servo chatters at the force
  limit, so it turns about 14% slower than the converged model.

:func:`compare` drives ours and a reference from rest with the same
actions and reports the four figures ``results/benchmarks.md`` gives
before and after a change of the physics step: ``python -m envs.dynamics``.
"""

from __future__ import annotations

import argparse
import json

import mujoco
import numpy as np

from envs.maze import parse_maze
from envs.point_maze import CONTROL_DT, build_mjcf

#: A 13 x 13 open room: 2 m of straight driving never meets a wall.
_ROW = "1" + "0" * 13 + "1"
OPEN_ROOM = "\n".join(["1" * 15] + [_ROW] * 6 + ["1" + "0" * 6 + "R" + "0" * 6 + "1"]
                      + ["1" + "0" * 12 + "G1"] + [_ROW] * 5 + ["1" * 15])


def open_room():
    return parse_maze(OPEN_ROOM, source="open_room")


def converged_model(maze) -> tuple[mujoco.MjModel, int]:
    """(model, substeps per 0.02 s step): 0.5 ms Euler x 40, solver converged."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(maze, timestep=0.0005, integrator="Euler",
                                                  solver_iterations=100, ls_iterations=50))
    return m, 40


def peer_model(maze) -> tuple[mujoco.MjModel, int]:
    """(model, substeps): Safety-Gymnasium's Point, 2 ms Euler x 10, condim 6, floor contact."""
    spec = mujoco.MjSpec.from_string(build_mjcf(maze, timestep=0.002, integrator="Euler",
                                                solver_iterations=100, ls_iterations=50))
    spec.geom("agent").condim = 6
    floor = spec.geom("floor")
    floor.contype, floor.conaffinity, floor.condim = 1, 1, 6
    return spec.compile(), 10


def drive_mujoco(model_substeps, qpos0, actions) -> np.ndarray:
    """qpos [T, 3] after each 0.02 s step of ``actions`` [T, 2], from rest at ``qpos0``."""
    m, n = model_substeps
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    out = []
    for a in actions:
        d.ctrl[:] = a
        for _ in range(n):
            mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.asarray(out)


def drive_env(env, qpos0, actions) -> np.ndarray:
    """qpos [T, 3] of our env (MJX) under the same actions."""
    import jax
    import jax.numpy as jnp

    step = jax.jit(env.step)
    state = env.place(jax.jit(env.reset)(jax.random.PRNGKey(0)), jnp.asarray(qpos0, jnp.float32))
    out = []
    for a in actions:
        state = step(state, jnp.asarray(a, jnp.float32))
        out.append(np.asarray(state.pipeline_state.qpos))
    return np.asarray(out)


#: The four drives of the comparison, 100 steps each from a heading of 0.3 rad.
def drives(steps: int = 100, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "forward": np.tile([1.0, 0.0], (steps, 1)),
        "random": rng.uniform(-1, 1, (steps, 2)),
        "forward_turn": np.tile([0.5, 0.5], (steps, 1)),
        "turn": np.tile([0.0, 1.0], (steps, 1)),
    }


def compare(env, reference: str = "peer", steps: int = 100) -> dict:
    """Ours against a reference, per drive: path length, end gap, heading gap, turn.

    ``reference``: ``peer`` (Safety-Gymnasium's settings) or ``converged``.
    For each drive: ``end_gap_m`` (robot positions after the last step),
    ``max_gap_m`` (largest gap along the way), ``heading_gap_rad`` (after the
    last step), the path length and total turn of each, and for the turning
    drives the heading lag after 10 steps.
    """
    maze = env.maze
    ref_model = peer_model(maze) if reference == "peer" else converged_model(maze)
    qpos0 = np.array([*maze.start_xy, 0.3])
    out = {}
    for name, acts in drives(steps).items():
        ours = drive_env(env, qpos0, acts)
        ref = drive_mujoco(ref_model, qpos0, acts)
        gap = np.linalg.norm(ours[:, :2] - ref[:, :2], axis=1)

        def length(q):
            steps = np.diff(np.vstack([qpos0, q])[:, :2], axis=0)
            return float(np.linalg.norm(steps, axis=1).sum())

        out[name] = {
            "end_gap_m": round(float(gap[-1]), 4), "max_gap_m": round(float(gap.max()), 4),
            "heading_gap_rad": round(float(ours[-1, 2] - ref[-1, 2]), 3),
            "heading_gap_10_rad": round(float(ours[9, 2] - ref[9, 2]), 3),
            "path_m": [round(length(ours), 3), round(length(ref), 3)],
            "turn_rad": [round(float(ours[-1, 2] - qpos0[2]), 3),
                         round(float(ref[-1, 2] - qpos0[2]), 3)],
        }
    return out


def main(argv=None) -> int:
    from envs.point_maze import PointMazeHoles

    p = argparse.ArgumentParser(prog="python -m envs.dynamics", description=__doc__.split("\n")[0])
    p.add_argument("--timestep", type=float, nargs="+", default=[0.004])
    p.add_argument("--reference", choices=["peer", "converged"], nargs="+",
                   default=["peer", "converged"])
    args = p.parse_args(argv)
    for ts in args.timestep:
        env = PointMazeHoles(open_room(), reset_noise=0.0, timestep=ts)
        for ref in args.reference:
            print(json.dumps({"timestep": ts, "n_frames": int(round(CONTROL_DT / ts)),
                              "reference": ref, **compare(env, ref)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
