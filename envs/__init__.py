"""Environments of brax-safe, registered with Brax on import.

    import envs
    env = brax.envs.get_environment("point_maze_holes")

Every env here keeps the :class:`envs.contract.MazeEnv` contract, which is all
that exploration, shaping, evaluation and the plots rely on. Registered names
(each a variant of :class:`envs.point_maze.PointMazeHoles`; ``--maze`` picks
any built-in layout or map file for any of them):

| name | maze | observation |
|---|---|---|
| ``point_maze_holes`` | ``default`` | robot + goal (9) |
| ``point_maze_holes_tiny`` | ``tiny`` | robot + goal (9) |
| ``point_maze_holes_large`` | ``large`` | robot + goal (9) |
| ``point_maze_holes_lidar`` | ``default`` | + 16-bin hole lidar (25) |
"""

import contextlib
import functools
import io

# MJX prints "Failed to import warp" to stdout when the optional NVIDIA Warp
# backend is absent; we use MJX's JAX backend, so the line is only noise.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
from brax import envs as _brax_envs  # noqa: E402

from envs.contract import MazeEnv  # noqa: E402
from envs.maze import LAYOUTS, SUITE, Maze, MazeError, load_maze, parse_maze  # noqa: E402
from envs.point_maze import PointMazeHoles  # noqa: E402

ENV_NAMES = (
    "point_maze_holes",
    "point_maze_holes_tiny",
    "point_maze_holes_large",
    "point_maze_holes_lidar",
)

_brax_envs.register_environment("point_maze_holes", PointMazeHoles)
_brax_envs.register_environment(
    "point_maze_holes_tiny", functools.partial(PointMazeHoles, maze="tiny"))
_brax_envs.register_environment(
    "point_maze_holes_large", functools.partial(PointMazeHoles, maze="large"))
_brax_envs.register_environment(
    "point_maze_holes_lidar", functools.partial(PointMazeHoles, hole_lidar=True))

__all__ = [
    "ENV_NAMES", "LAYOUTS", "SUITE", "Maze", "MazeEnv", "MazeError", "PointMazeHoles",
    "load_maze", "parse_maze",
]
