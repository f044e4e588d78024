"""Exploration: the dataset D = {(x_i, y_i, u_i)} of Eq. (3), collected in parallel.

The paper's robot "explores a planar workspace" and records its location with
an unsafe label. Here many envs run at once (jit + vmap): each starts at a
point (``start``, below), takes uniformly random actions for ``horizon``
steps, then starts a fresh walk. Random actions alone barely move the point
robot, so the restarts are what cover the free space.

Where a walk starts (``--explore_start``):

- ``anywhere``: uniform over the maze's free cells, hole cells included. A
  robot placed inside a hole records an unsafe location at its first step
  without having driven in: no robot can do that, and most of D's unsafe
  records come from it. It reproduces the paper's figures.
- ``floor``: uniform over the floor, the robot's centre at least 2 cm
  outside every hole, as if an operator had driven the robot there. Every unsafe record is
  then a step that drove into a hole: a fall.
- ``start``: the maze's start ``R``, as in training.

Each step records the location the robot reached (``state.info["xy"]``,
before the env sends it back to its start after a hole) and that location's
ground-truth label ``state.info["unsafe"]`` (Eq. 3's u_t).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing

import jax
import jax.numpy as jnp
import numpy as np

from brax_safe.config import DEFAULTS, ExploreStart
from envs.maze import Maze, parse_maze

#: The walks' starts (``--explore_start``); see the module docstring.
STARTS = typing.get_args(ExploreStart)


@dataclasses.dataclass(frozen=True)
class Exploration:
    """The dataset D of Eq. (3) and where it came from.

    Attributes:
      xy: locations, shape [N, 2], metres.
      unsafe: labels u, shape [N], 1.0 where the location is unsafe.
      maze: the maze explored.
      seed: the PRNG seed of the exploration.
      horizon: steps between random restarts.
      start: where the walks started (``STARTS``); where it is not
        ``anywhere``, every unsafe record is a fall.
    """

    xy: np.ndarray
    unsafe: np.ndarray
    maze: Maze
    seed: int
    horizon: int
    start: str = "anywhere"

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def unsafe_fraction(self) -> float:
        return float(self.unsafe.mean())

    @property
    def falls(self) -> int | None:
        """How many of the unsafe records were falls a robot drove into (all of them,
        unless walks were placed ``anywhere``, where it is not known: None)."""
        return None if self.start == "anywhere" else int(self.unsafe.sum())

    def save(self, path: str) -> None:
        """Writes D with its maze and seed to one ``.npz`` file. Host-side."""
        meta = {
            "seed": self.seed, "horizon": self.horizon, "start": self.start,
            "maze_source": self.maze.source,
            "maze_fingerprint": self.maze.fingerprint, "cell_size": self.maze.cell_size,
            "hole_radius": self.maze.hole_radius,
        }
        tmp = path + ".tmp.npz"
        np.savez_compressed(tmp, xy=self.xy, unsafe=self.unsafe,
                            maze=self.maze.to_text(), meta=json.dumps(meta))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str) -> Exploration:
        with np.load(path) as f:
            meta = json.loads(str(f["meta"]))
            maze = parse_maze(str(f["maze"]), cell_size=meta["cell_size"],
                              hole_radius=meta["hole_radius"], source=meta["maze_source"])
            return cls(xy=f["xy"], unsafe=f["unsafe"], maze=maze, seed=meta["seed"],
                       horizon=meta["horizon"], start=meta.get("start", "anywhere"))


def sample_free_points(maze: Maze, key: jax.Array, n: int, margin: float = 0.1) -> jax.Array:
    """Points uniform over the maze's free cells, ``margin`` from cell edges.

    Every non-wall cell (floor, start, goal and holes) is equally likely; the
    margin keeps the robot's sphere (radius 0.1) clear of the walls.

    Returns:
      shape [n, 2].
    """
    centers = jnp.asarray(np.array([maze.cell_center(r, c) for r, c in maze.free_cells]))
    k_cell, k_off = jax.random.split(key)
    idx = jax.random.randint(k_cell, (n,), 0, centers.shape[0])
    h = maze.cell_size / 2.0 - margin
    return centers[idx] + jax.random.uniform(k_off, (n, 2), minval=-h, maxval=h)


def sample_floor_points(maze: Maze, key: jax.Array, n: int, margin: float = 0.1,
                        clearance: float = 0.02) -> jax.Array:
    """Points uniform over the floor: the free cells, ``margin`` from cell edges, with the
    robot's centre ``clearance`` outside every hole disc (a robot parked there, at rest,
    has not fallen; the ground truth counts the centre).

    Rejection sampling in a fixed number of rounds (jittable); a point still
    unplaced after them (probability below 1e-12 on the suite's mazes) takes
    the start.

    Returns:
      shape [n, 2].
    """
    holes = jnp.asarray(maze.hole_centers).reshape(-1, 2)
    keep_out = maze.hole_radius + clearance

    def on_floor(xy):
        if holes.shape[0] == 0:
            return jnp.ones(xy.shape[:-1], bool)
        d = jnp.linalg.norm(xy[:, None, :] - holes[None], axis=-1)
        return jnp.all(d > keep_out, axis=-1)

    xy = jnp.broadcast_to(jnp.asarray(maze.start_xy, jnp.float32), (n, 2))
    placed = jnp.zeros(n, bool)
    for k in jax.random.split(key, 12):
        cand = sample_free_points(maze, k, n, margin)
        take = ~placed & on_floor(cand)
        xy = jnp.where(take[:, None], cand, xy)
        placed = placed | take
    return xy


def start_points(maze: Maze, key: jax.Array, n: int, start: str) -> jax.Array:
    """The walks' starts [n, 2] for ``--explore_start`` (``STARTS``)."""
    if start == "anywhere":
        return sample_free_points(maze, key, n)
    if start == "floor":
        return sample_floor_points(maze, key, n)
    if start == "start":
        return jnp.broadcast_to(jnp.asarray(maze.start_xy, jnp.float32), (n, 2))
    raise ValueError(f"start must be one of {STARTS}, not {start!r}")


def make_explorer(env, num_envs: int, horizon: int,
                  start: str = DEFAULTS.explore.explore_start):
    """A jitted function ``key -> (xy [horizon, num_envs, 2], u [horizon, num_envs])``.

    One call runs one segment: fresh starts (``start``), then ``horizon``
    random-action steps in ``num_envs`` parallel envs.
    """
    reset_at = jax.vmap(env.reset_at)
    step = jax.vmap(env.step)

    @jax.jit
    def segment(key):
        k_reset, k_pos, k_act = jax.random.split(key, 3)
        xy0 = start_points(env.maze, k_pos, num_envs, start)
        state = reset_at(jax.random.split(k_reset, num_envs), xy0)

        def body(state, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            state = step(state, a)
            return state, (state.info["xy"], state.info["unsafe"])

        _, (xy, u) = jax.lax.scan(body, state, jax.random.split(k_act, horizon))
        return xy, u

    return segment


def explore(env, num_samples: int, num_envs: int, seed: int = 0,
            horizon: int = DEFAULTS.explore.explore_horizon,
            start: str = DEFAULTS.explore.explore_start, progress=None) -> Exploration:
    """Collects D = {(x_i, y_i, u_i)}, i = 1..num_samples (Eq. 3).

    Args:
      env: a ``PointMazeHoles`` (unwrapped).
      num_samples: N, the number of (location, label) records.
      num_envs: parallel envs.
      seed: PRNG seed.
      horizon: steps between random restarts.
      start: where each walk starts (``STARTS``, see the module docstring).
      progress: optional callable ``(done, total)`` for a progress display.

    Returns:
      The :class:`Exploration`, exactly ``num_samples`` long.
    """
    if num_samples < 1 or num_envs < 1 or horizon < 1:
        raise ValueError("num_samples, num_envs and horizon must be >= 1")
    segment = make_explorer(env, num_envs, horizon, start)  # start_points checks start
    per_segment = num_envs * horizon
    n_segments = math.ceil(num_samples / per_segment)
    keys = jax.random.split(jax.random.PRNGKey(seed), n_segments)
    xys, us = [], []
    for i, k in enumerate(keys):
        xy, u = segment(k)
        xys.append(xy.reshape(-1, 2))
        us.append(u.reshape(-1))
        if progress is not None:
            progress(min((i + 1) * per_segment, num_samples), num_samples)
    xy = np.asarray(jnp.concatenate(xys))[:num_samples].astype(np.float32)
    u = np.asarray(jnp.concatenate(us))[:num_samples].astype(np.float32)
    return Exploration(xy=xy, unsafe=u, maze=env.maze, seed=int(seed), horizon=int(horizon),
                       start=start)
