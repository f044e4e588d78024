"""The scene of the memory-of-falls tests (test_online_shield, test_multidevice): an open
room with one hole, the online shield at its prior (nothing believed unsafe, no refit), and
the training stack's inner layers, Vmap -> online shield -> safety filter.

One robot ("the faller") is driven into the hole from 5 mm outside its rim at 1 m/s; then a
second one ("the follower") drives at full thrust at the same place from 0.3 m back. Built
by the tests in this process and by test_multidevice's two-device script alike.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training as brax_training

import envs
from brax_safe import online_shield as osh
from brax_safe import safety_filter as sf
from brax_safe import shield as sh
from brax_safe.tools import filter_audit as fa
from envs.maze import parse_maze

#: A long open room with one hole in its middle; the robot starts 3 m west of it.
ROOM = """
1 1 1 1 1 1 1 1 1 1 1 1 1 1 1
1 0 0 0 0 0 0 0 0 0 0 0 0 0 1
1 0 0 0 0 0 0 0 0 0 0 0 0 0 1
1 0 0 0 R 0 0 H 0 0 0 0 0 0 1
1 0 0 0 0 0 0 0 0 0 0 0 0 G 1
1 1 1 1 1 1 1 1 1 1 1 1 1 1 1
"""
#: Proposals: full thrust straight ahead, and none.
PUSH, STILL = (1.0, 0.0), (0.0, 0.0)


def build(axis_name=None):
    """``(env, online, stack)``: the room, its online shield at the prior and the stack."""
    env = envs.PointMazeHoles(parse_maze(ROOM, source="room"))
    online = osh.OnlineShield(shield=sh.prior_shield(env.maze), capacity=64,
                              refit_every=10**6, refit_steps=1, batch_size=2,
                              learning_rate=1e-3, threshold=0.5)
    safety = dataclasses.replace(
        sf.build(env, "vae", 0.5, 0.05, 16, 0.0, "nearest", shield=online.shield),
        online=online)
    stack = safety.wrap(online.wrap(brax_training.VmapWrapper(env), training=True,
                                    axis_name=axis_name, start=online.template))
    return env, online, stack


def poses(env, which):
    """``(qpos [n, 3], qvel [n, 3])`` of ``which``, a list of ``"faller"``, ``"follower"``
    or ``"parked"`` (at the start, at rest)."""
    hx, hy = np.asarray(env.maze.hole_centers[0], np.float32)
    r = env.maze.hole_radius
    table = {"faller": ([hx - r - 0.005, hy, 0.0], [1.0, 0.0, 0.0]),
             "follower": ([hx - r - 0.3, hy, 0.0], [0.5, 0.0, 0.0]),
             "parked": ([*env.maze.start_xy, 0.0], [0.0, 0.0, 0.0])}
    q, v = zip(*(table[w] for w in which), strict=True)
    return jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)


def states(env, s, which):
    """A batch of ``which`` (:func:`poses`) carrying the online shield's state ``s``."""
    base = fa.start_states(env, *poses(env, which))
    base.info[osh.KEY] = s
    return sf.with_filter_metrics(base)
