"""A reverse curriculum for long routes: training episodes start near the goal and, as the
policy reaches the goal from there, further back along the route, until they start at R.

Florensa et al. (2017)'s reverse curriculum with a radius along the route: a resetting
training env starts at R with probability :data:`AT_START`, else at a floor cell (never a
hole) within the reach, half of those at its frontier; the reach grows by a cell each time
``window`` frontier episodes have ended with at least :data:`THRESHOLD` of them at the goal
(only the frontier's count: the short episodes near the goal would move it on too soon),
and stops at R's distance (:class:`StartCurriculum`). Its state is three scalars every
training env carries (``State.info[KEY]``), counted over Brax's pmap axis. Why, and what it
measured on the long routes: docs/method.md, "The start curriculum".
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.maze import HOLE, WALL, Maze, route_moves_from

#: The entry of ``State.info`` that holds the curriculum's state.
KEY = "start_curriculum"
#: The share of the curriculum's episodes that start at R all along.
AT_START = 0.25
#: The share of a window's episodes that must reach the goal for the reach to grow.
THRESHOLD = 0.5
#: ``--start_curriculum auto`` turns it on where the safe route is longer than this (m),
#: 1.5 times the default maze's 8 m: ``narrow`` and ``field`` (13 m), ``large`` (16 m),
#: ``zigzag`` (18 m) and ``big`` (28 m) of the suite; ``rooms`` (12 m) and the shorter
#: mazes are solved from R. Until 2026-12-21 it was 14 m, and ``narrow`` (a gap between
#: two holes in each of two walls) ended at 0.59, 0 and 0 eval success on seeds 0-2, with
#: it 0.91, 0.94 and 0.78 (results/mazes).
AUTO_ROUTE_M = 12.0
#: A run with the curriculum gets at least this many times the default maze's budget
#: (``config.budget_for_maze``): the walk back to R took 2.1M-3.7M CPU steps on every maze
#: of 13-18 m, and the policy 1-2M more from R to 90% eval success. At 1.6 times (5.32M)
#: ``narrow`` and ``field`` ended at 78-88% on one seed each (2026-12-21); at 2.0 times
#: (6.55M; ``zigzag`` 7.37M by its route) one seed each of ``narrow``, ``field`` and
#: ``zigzag`` walked back to R last, after 4.4M-5.9M steps, and ended at 0.85-0.86; the two
#: latest of them at 2.5 times (8.19M) ended at 1.000 and 0.977 (2026-12-23, results/mazes).
MIN_BUDGET = 2.5
#: The most ended frontier episodes one decision of the reach counts (``window``: the
#: training envs' number, at most this). CPU mode's 64 envs count 64, as they always did;
#: a GPU's 2048 counted 2048 until 2026-12-23, and on ``big`` (H200, 106.5M steps, seed 0)
#: the reach walked back only 14 of R's 28 cells in 96M steps, each step waiting for 2,048
#: frontier episodes (about 6.8M env steps) where 64 tell 50% from a policy that cannot
#: drive from the frontier (the standard error of a share near 0.5 over 64 is 0.06).
MAX_WINDOW = 64
#: ``--start_curriculum auto`` on a route of at most :data:`AUTO_ROUTE_M` with at least this
#: many training envs: ``spread``, the starts over the whole route from the first step
#: (:func:`resolve`). Each of a fleet's envs lives through few episodes of a run, so with
#: every episode from R most of the batch is robots far into stale episodes, and the
#: states near R that the eval starts from are rare (results/speed: at 2048 envs on
#: the default maze, first 90% at 2.9M steps with spread starts, never by 4.1M from R).
FLEET_ENVS = 1024


def route_distances(maze: Maze) -> dict[tuple[int, int], int]:
    """Each floor cell's fewest 4-connected moves to the goal round walls and hole cells
    (``Maze.route_length``'s search, from G); cells with no such route are left out."""
    return route_moves_from(maze.rows, maze.cells("G")[0], blocked=(WALL, HOLE))


def window_for(num_envs: int) -> int:
    """How many ended frontier episodes each decision of the reach counts."""
    return min(int(num_envs), MAX_WINDOW)


def fleet(num_envs: int) -> bool:
    """Whether ``num_envs`` training envs are a fleet (:data:`FLEET_ENVS` or more), whose
    defaults are spread starts, the reward round U and staggered first episodes."""
    return num_envs >= FLEET_ENVS


def resolve(mode: str, maze: Maze, num_envs: int = 1) -> str:
    """``--start_curriculum`` (``auto``, ``on``, ``spread``, ``off``) for ``maze`` and
    ``num_envs`` training envs, as ``on``, ``spread`` or ``off``: ``auto`` is ``on`` where
    the safe route is longer than :data:`AUTO_ROUTE_M`, else ``spread`` for a
    :func:`fleet`, else ``off``."""
    if mode != "auto":
        return mode
    if maze.route_length(safe=True) > AUTO_ROUTE_M:
        return "on"
    return "spread" if fleet(num_envs) else "off"


def wanted(mode: str, maze: Maze, num_envs: int = 1) -> bool:
    """Whether ``--start_curriculum`` draws the training starts (``on`` or ``spread``) for
    ``maze`` and ``num_envs`` training envs (:func:`resolve`)."""
    return resolve(mode, maze, num_envs) != "off"


@dataclasses.dataclass(frozen=True)
class StartCurriculum:
    """The start cells and the rule (module docstring). Build it with :meth:`for_maze`.

    Attributes:
      centers: the start cells' centres [K, 2], nearest the goal first.
      moves: their route distances to the goal in cells [K].
      start_moves: R's.
      window: how many ended frontier episodes each decision counts
        (:func:`window_for`: the training envs' number, at most :data:`MAX_WINDOW`).
      first_reach: the reach at the first reset: one cell, or a resumed run's reach at
        its checkpoint (:meth:`from_reach`).
      spread: ``--start_curriculum spread``: the reach is R's distance from the first
        step (the starts over the whole route, as the walk back ends).
    """

    centers: np.ndarray
    moves: np.ndarray
    start_moves: int
    start_xy: np.ndarray
    window: int
    first_reach: float = 1.0
    spread: bool = False

    @classmethod
    def for_maze(cls, maze: Maze, window: int, spread: bool = False) -> StartCurriculum:
        dist = route_distances(maze)
        start = maze.cells("R")[0]
        if start not in dist:
            raise ValueError(f"maze {maze.source!r}: no route from R to G outside the holes; "
                             "a start curriculum needs one")
        cells = sorted((d, rc) for rc, d in dist.items() if d > 0)
        out = cls(centers=np.array([maze.cell_center(*rc) for _, rc in cells], np.float32),
                  moves=np.array([d for d, _ in cells], np.int32),
                  start_moves=int(dist[start]),
                  start_xy=np.asarray(maze.start_xy, np.float32), window=int(window),
                  spread=spread)
        return out.from_reach(out.start_moves) if spread else out

    def from_reach(self, reach: float) -> StartCurriculum:
        """The same curriculum from ``reach`` cells (a resumed run goes on from its
        checkpoint's reach: a restart from one cell would walk back along the route again);
        kept within one cell and R's distance; R's distance with :attr:`spread`."""
        reach = self.start_moves if self.spread else reach
        return dataclasses.replace(
            self, first_reach=float(min(max(reach, 1.0), self.start_moves)))

    def initial(self, batch: int) -> dict:
        """The state at the first reset: reach :attr:`first_reach`, nothing counted, for
        ``batch`` envs (``start``: each env's start distance in cells; R's until its first
        start)."""
        one = jnp.ones((batch,), jnp.float32)
        return {"reach": self.first_reach * one, "wins": 0 * one, "episodes": 0 * one,
                "start": self.start_moves * one}

    def starts(self, state: dict, keys: jax.Array, start_qpos) -> tuple[jax.Array, jax.Array]:
        """Each env's next start pose [B, 3] and its distance to the goal in cells [B]:
        ``start_qpos`` (the env's, at R, [3] from a key) moved to a start cell, or left at
        R (:data:`AT_START`)."""
        centers, moves = jnp.asarray(self.centers), jnp.asarray(self.moves, jnp.float32)
        start_xy = jnp.asarray(self.start_xy)

        def one(reach, key):
            k_r, k_cell, k_at, k_front = jax.random.split(key, 4)
            qpos = start_qpos(k_r)
            near = moves <= reach
            front = near & (moves >= reach - 1)
            pick = jnp.where(jax.random.uniform(k_front) < 0.5, front, near)
            cell = jax.random.categorical(k_cell, jnp.where(pick, 0.0, -jnp.inf))
            moved = qpos.at[:2].add(centers[cell] - start_xy)
            at_r = jax.random.uniform(k_at) < AT_START
            return (jnp.where(at_r, qpos, moved),
                    jnp.where(at_r, jnp.float32(self.start_moves), moves[cell]))

        return jax.vmap(one)(state["reach"], keys)

    def update(self, state: dict, ended: jax.Array, won: jax.Array,
               axis_name: str | None = None) -> dict:
        """Counts this step's ended episodes that started at the frontier and those of them
        that reached the goal (``ended``, ``won``: [B]), over every device; a full window
        moves the reach on one cell (up to R's distance) or starts the counts again."""
        reach = state["reach"][0]
        front = ended * (state["start"] >= reach - 1) * (state["start"] <= reach)
        wins, episodes = jnp.sum(won * front), jnp.sum(front)
        if axis_name is not None and jax.lax.axis_size(axis_name) > 1:
            wins, episodes = jax.lax.psum(wins, axis_name), jax.lax.psum(episodes, axis_name)
        wins, episodes = state["wins"][0] + wins, state["episodes"][0] + episodes
        full = episodes >= self.window
        grow = full & (wins >= THRESHOLD * episodes)
        reach = jnp.minimum(reach + grow.astype(jnp.float32), float(self.start_moves))
        zero = jnp.zeros(())
        out = {"reach": reach, "wins": jnp.where(full, zero, wins),
               "episodes": jnp.where(full, zero, episodes)}
        return {**{k: jnp.broadcast_to(v, state[k].shape) for k, v in out.items()},
                "start": state["start"]}

    def started(self, state: dict, ended: jax.Array, moves: jax.Array) -> dict:
        """The state with the start distance of each env whose episode ended (``ended``
        [B]) set to its new start's (``moves`` [B])."""
        return {**state, "start": jnp.where(ended, moves, state["start"])}
