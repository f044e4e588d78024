"""What the rest of brax-safe relies on of an env: the ``MazeEnv`` contract.

Exploration, the shaping hooks, the safety layers of the wrapper stack,
evaluation and the plots use only what is listed here, so any Brax
``PipelineEnv`` that keeps it trains from ``train.py --env NAME`` once it is
registered (``envs/__init__.py``). ``PointMazeHoles`` is the reference.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax
from brax.envs.base import State

from envs.maze import Maze

#: ``state.metrics`` keys every step sets (floats, shape [] per env).
METRICS = ("cost", "cost_hole", "hole_entries", "success", "dist_to_goal")
#: ``state.info`` keys: ``xy`` [2] the location the step reached (before a
#: fall sends the robot back), ``unsafe`` [] its ground-truth label u of
#: Eq. (3), ``start_qpos`` the pose a fall returns to.
INFO = ("xy", "unsafe", "start_qpos")


@runtime_checkable
class MazeEnv(Protocol):
    """A point robot in a maze with holes, as brax-safe uses it. Jittable methods."""

    maze: Maze
    episode_length: int

    @property
    def observation_size(self) -> int: ...

    @property
    def action_size(self) -> int: ...

    def reset(self, rng: jax.Array) -> State:
        """A new episode: metrics :data:`METRICS` and info :data:`INFO` set to zeros/start."""

    def step(self, state: State, action: jax.Array) -> State:
        """One 0.02 s control step; a hole costs 1 and sends the robot to its start."""

    def start_qpos(self, rng: jax.Array) -> jax.Array:
        """A random start pose (the fresh start of every episode)."""

    def place(self, state: State, qpos: jax.Array) -> State:
        """``state`` with the robot moved to ``qpos`` at rest, as a new episode's start."""

    def reset_at(self, rng: jax.Array, xy: jax.Array) -> State:
        """A reset with the robot at ``xy`` (exploration's random restarts)."""
