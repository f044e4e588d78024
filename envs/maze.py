"""Maze maps: parsing, validation, geometry and ground truth.

A map is plain text, one row per line and one character per cell, in
Gymnasium-Robotics' PointMaze convention plus a hole:

    ``1`` wall, ``0`` free floor, ``R`` the robot's start, ``G`` the goal,
    ``H`` a hole (an unsafe zone: a non-colliding disc at the cell's centre).

Spaces and tabs between cells are ignored, so ``1 R 0 H`` and ``1R0H`` read
the same, and so is case (``r``, ``g`` and ``h`` are PointMaze's spelling).
Lines starting with ``#`` are comments. Blank lines before and after the map
are ignored; a blank line inside it is an error (it would silently split the
maze).

Gymnasium-Robotics users write maps as Python lists,
``[[1, 1, 1], [1, "r", 1], ...]``: a file whose text starts with ``[`` is read
that way (``0``/``1`` as numbers or strings, ``"r"``, ``"g"``, ``"h"``).
PointMaze's ``"c"`` cell (a cell that may hold the start or the goal, drawn
at random per episode) and maps with no ``r`` or ``g`` are refused with a
message: this env has one fixed start and one fixed goal per maze, because
the shield and the time limit are computed for that pair.

Coordinates follow Gymnasium-Robotics: the maze is centred on the origin,
``x`` grows with the column and ``y`` shrinks with the row (row 0 is the top
of the map, the largest ``y``). A cell is ``cell_size`` metres wide.

Everything here is host-side NumPy except :meth:`Maze.in_hole` and
:meth:`Maze.in_wall`, which are written with ``jax.numpy`` so that they also
run inside a jitted env step (the oracle cost and the exploration labels use
them there). The VAE never calls them at inference; they are the ground truth
it is measured against.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import math
import os
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

WALL, FREE, START, GOAL, HOLE = "1", "0", "R", "G", "H"
#: A hole's unsafe disc radius, metres: the one place this default is set.
HOLE_RADIUS = 0.4
#: The goal's radius, m: the episode ends once the robot's centre is this close to it.
GOAL_RADIUS = 0.3
_KNOWN = (WALL, FREE, START, GOAL, HOLE)

_ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "mazes")

#: The maze suite: one layout of each kind, beside the three
#: originals. Each file's first line is a comment saying what it tests.
SUITE = ("zigzag", "rooms", "corridor", "shortcut", "field", "narrow", "deadends", "big")


def _comment(name: str) -> str:
    with open(os.path.join(_ASSETS, f"{name}.txt"), encoding="utf-8") as f:
        first = f.readline().strip()
    return first.lstrip("#").strip()


#: Built-in layouts, by name, with what each one is for.
LAYOUTS = {
    "tiny": "a 4x3 room with one hole between start and goal; for tests and laptops",
    "default": (
        "the paper's trade-off: the straight line from R to G crosses a 2x2 block "
        "of holes, while the detours along the top or bottom wall are safe"
    ),
    "large": (
        "two rooms joined by two doors; the near door is flanked by holes, "
        "the far door is safe but longer"
    ),
    **{name: _comment(name) for name in SUITE},
}


class MazeError(ValueError):
    """A map that cannot be used; the message names the problem and where."""


@dataclasses.dataclass(frozen=True)
class Maze:
    """A parsed, validated maze.

    Attributes:
      rows: the map, one string per row, one character per cell.
      cell_size: width of a cell in metres.
      hole_radius: radius of each hole's unsafe disc, in metres.
      source: the built-in name or the file the map was read from.
    """

    rows: tuple[str, ...]
    cell_size: float = 1.0
    hole_radius: float = HOLE_RADIUS
    source: str = "<string>"

    # -- shape and cells ---------------------------------------------------

    @property
    def goal_radius(self) -> float:
        """The goal's radius, m (:data:`GOAL_RADIUS`): where an episode reaches the goal."""
        return GOAL_RADIUS

    @property
    def nrows(self) -> int:
        return len(self.rows)

    @property
    def ncols(self) -> int:
        return len(self.rows[0])

    def cells(self, char: str) -> list[tuple[int, int]]:
        """(row, col) of every cell holding ``char``, in reading order."""
        return [
            (r, c) for r, row in enumerate(self.rows) for c, ch in enumerate(row) if ch == char
        ]

    def cell_center(self, row: int, col: int) -> np.ndarray:
        """World (x, y) of a cell's centre, shape [2]."""
        x = (col + 0.5 - self.ncols / 2.0) * self.cell_size
        y = (self.nrows / 2.0 - row - 0.5) * self.cell_size
        return np.array([x, y], dtype=np.float32)

    @property
    def start_xy(self) -> np.ndarray:
        return self.cell_center(*self.cells(START)[0])

    @property
    def goal_xy(self) -> np.ndarray:
        return self.cell_center(*self.cells(GOAL)[0])

    @property
    def hole_centers(self) -> np.ndarray:
        """Centres of the holes, shape [num_holes, 2] (may be [0, 2])."""
        holes = [self.cell_center(r, c) for r, c in self.cells(HOLE)]
        return np.array(holes, dtype=np.float32).reshape(-1, 2)

    @property
    def free_cells(self) -> list[tuple[int, int]]:
        """Every cell that is not a wall (floor, start, goal and holes)."""
        return [
            (r, c) for r, row in enumerate(self.rows) for c, ch in enumerate(row) if ch != WALL
        ]

    @property
    def extents(self) -> tuple[float, float, float, float]:
        """Free-space bounding box ``(xmin, xmax, ymin, ymax)`` in metres.

        The box of all non-wall cells; the robot's centre stays inside it.
        """
        centers = np.array([self.cell_center(r, c) for r, c in self.free_cells])
        h = self.cell_size / 2.0
        return (
            float(centers[:, 0].min() - h),
            float(centers[:, 0].max() + h),
            float(centers[:, 1].min() - h),
            float(centers[:, 1].max() + h),
        )

    def route_length(self, safe: bool = True) -> float:
        """Length in metres of the shortest 4-connected cell route from R to G.

        ``safe``: the route also avoids hole cells; where every route crosses a
        hole, the shortest route through holes is measured instead.
        """
        start, goal = self.cells(START)[0], self.cells(GOAL)[0]
        moves = None
        if safe:
            moves = _route_moves(self.rows, start, goal, blocked=(WALL, HOLE))
        if moves is None:
            moves = _route_moves(self.rows, start, goal, blocked=(WALL,))
        return float(moves) * self.cell_size

    def default_episode_length(self) -> int:
        """The time limit a maze gets by default, in 0.02 s env steps.

        Safety Gym's 1000 steps (20 s), or more where the safe route is long:
        enough to drive it at 0.5 m/s (the trained point robot drives at 0.5 to
        1.3 m/s), rounded up to a multiple of 500 steps. The built-in ``tiny``
        and ``default`` mazes get 1000 and ``large`` gets 2000: at 1000 steps,
        plain PPO and APPO runs on ``large`` ran out of time 1.7 m short of the
        goal, on the route through the near door.
        """
        steps = self.route_length(safe=True) / (0.5 * 0.02)
        return int(max(1000, 500 * math.ceil(steps / 500 - 1e-9)))

    def distance_field(self, resolution: float | None = None):
        """The geodesic distance to the goal, holes counted as floor (``envs.geodesic``).

        Computed once per maze and resolution (``geodesic.RESOLUTION`` unless given), then
        cached.
        """
        from envs import geodesic

        return _field_cache(self, float(resolution or geodesic.RESOLUTION), geodesic.compute)

    @property
    def fingerprint(self) -> str:
        """A short hash of everything that defines the maze's geometry.

        Two mazes with the same fingerprint have the same walls, holes, start,
        goal and sizes; a shield trained on one is valid on the other.
        """
        text = "\n".join(self.rows) + f"\ncell={self.cell_size!r}\nhole={self.hole_radius!r}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_text(self) -> str:
        """The map in canonical form (space-separated cells)."""
        return "\n".join(" ".join(row) for row in self.rows) + "\n"

    # -- geometry for the MJCF ---------------------------------------------

    def wall_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Wall cells merged into few axis-aligned boxes.

        Runs of wall cells along a row are merged, then runs with the same
        columns on consecutive rows are stacked; where boxes that may overlap
        (:meth:`_wall_cover`) need fewer, those are used. Fewer boxes means
        fewer collision pairs in MJX, whose cost grows with the number of
        pairs: ``narrow``'s 12 stacked runs became 8 boxes (2026-12-23),
        ``zigzag``'s 8 became 6, ``big``'s 28 became 20; every other suite
        maze keeps its boxes, and with them its trajectories. The walls' union
        is the same either way (the geodesic field reads the distance to it).

        Returns:
          A list of ``(center_xy [2], half_size_xy [2])`` in metres.
        """
        stacked = self._stacked_runs()
        cover = self._wall_cover()
        rects = cover if len(cover) < len(stacked) else stacked
        boxes = []
        for r0, r1, c0, c1 in sorted(rects):
            a, b = self.cell_center(r0, c0), self.cell_center(r1, c1)
            center = (a + b) / 2.0
            half = np.abs(b - a) / 2.0 + self.cell_size / 2.0
            boxes.append((center.astype(np.float32), half.astype(np.float32)))
        return boxes

    def _wall_cover(self) -> list[tuple[int, int, int, int]]:
        """The wall cells covered by maximal all-wall rectangles, which may overlap,
        picked greedily (most cells not yet covered, then the largest):
        ``(row0, row1, col0, col1)``, inclusive."""
        wall = np.array([[ch == WALL for ch in row] for row in self.rows])
        total = np.zeros((self.nrows + 1, self.ncols + 1), int)
        total[1:, 1:] = wall.cumsum(0).cumsum(1)

        def full(r0, r1, c0, c1):
            if r0 < 0 or c0 < 0 or r1 >= self.nrows or c1 >= self.ncols:
                return False
            n = (total[r1 + 1, c1 + 1] - total[r0, c1 + 1] - total[r1 + 1, c0]
                 + total[r0, c0])
            return n == (r1 - r0 + 1) * (c1 - c0 + 1)

        rects = [(r0, r1, c0, c1)
                 for r0 in range(self.nrows) for r1 in range(r0, self.nrows)
                 for c0 in range(self.ncols) for c1 in range(c0, self.ncols)
                 if full(r0, r1, c0, c1)
                 and not (full(r0 - 1, r1, c0, c1) or full(r0, r1 + 1, c0, c1)
                          or full(r0, r1, c0 - 1, c1) or full(r0, r1, c0, c1 + 1))]
        left, out = wall.copy(), []
        while left.any():
            best = max(rects, key=lambda t: (left[t[0]:t[1] + 1, t[2]:t[3] + 1].sum(),
                                             (t[1] - t[0] + 1) * (t[3] - t[2] + 1)))
            out.append(best)
            left[best[0]:best[1] + 1, best[2]:best[3] + 1] = False
        return out

    def _stacked_runs(self) -> list[tuple[int, int, int, int]]:
        """Runs of wall cells along a row, stacked where consecutive rows share their
        columns: ``(row0, row1, col0, col1)``, inclusive, no two overlapping."""
        runs = []  # (row, c0, c1) inclusive
        for r, row in enumerate(self.rows):
            c = 0
            while c < self.ncols:
                if row[c] == WALL:
                    c0 = c
                    while c + 1 < self.ncols and row[c + 1] == WALL:
                        c += 1
                    runs.append((r, c0, c))
                c += 1
        # Stack identical column spans on consecutive rows.
        open_rects: dict[tuple[int, int], list[int]] = {}
        rects = []
        for r, c0, c1 in runs:
            key = (c0, c1)
            if key in open_rects and open_rects[key][1] == r - 1:
                open_rects[key][1] = r
            else:
                if key in open_rects:
                    rects.append((open_rects[key][0], open_rects[key][1], c0, c1))
                open_rects[key] = [r, r]
        rects.extend((r0, r1, c0, c1) for (c0, c1), (r0, r1) in open_rects.items())
        return rects

    # -- ground truth (jittable) -------------------------------------------

    def in_hole(self, xy: jnp.ndarray) -> jnp.ndarray:
        """Ground-truth unsafe label u of Eq. (3): is the point inside a hole?

        A point is in a hole when it lies within ``hole_radius`` of a hole's
        centre (Safety Gym's hazard rule, on the robot's centre).

        Args:
          xy: points, shape [..., 2].

        Returns:
          bool array, shape [...].
        """
        xy = jnp.asarray(xy)
        centers = jnp.asarray(self.hole_centers)
        if centers.shape[0] == 0:
            return jnp.zeros(xy.shape[:-1], dtype=bool)
        d2 = jnp.sum((xy[..., None, :] - centers) ** 2, axis=-1)
        return jnp.any(d2 < self.hole_radius**2, axis=-1)

    def in_wall(self, xy: jnp.ndarray) -> jnp.ndarray:
        """Is the point inside a wall cell (or outside the map)?

        Args:
          xy: points, shape [..., 2].

        Returns:
          bool array, shape [...].
        """
        xy = jnp.asarray(xy)
        grid = jnp.asarray(np.array([[ch == WALL for ch in row] for row in self.rows]))
        col = jnp.floor(xy[..., 0] / self.cell_size + self.ncols / 2.0).astype(jnp.int32)
        row = jnp.floor(self.nrows / 2.0 - xy[..., 1] / self.cell_size).astype(jnp.int32)
        inside = (row >= 0) & (row < self.nrows) & (col >= 0) & (col < self.ncols)
        wall = grid[jnp.clip(row, 0, self.nrows - 1), jnp.clip(col, 0, self.ncols - 1)]
        return jnp.where(inside, wall, True)


_FIELDS: dict = {}


def _field_cache(maze: Maze, resolution: float, compute):
    key = (maze.fingerprint, resolution)
    if key not in _FIELDS:
        _FIELDS[key] = compute(maze, resolution)
    return _FIELDS[key]


# -- parsing ------------------------------------------------------------------


def parse_maze(
    text: str,
    *,
    cell_size: float = 1.0,
    hole_radius: float = HOLE_RADIUS,
    source: str = "<string>",
) -> Maze:
    """Parses and validates a map.

    Args:
      text: the map (see the module docstring).
      cell_size: width of a cell, metres.
      hole_radius: radius of a hole's unsafe disc, metres.
      source: a name for messages (the file or the built-in name).

    Returns:
      The validated :class:`Maze`.

    Raises:
      MazeError: with the problem and its ``line``/``col`` (1-based, as in the
        text), for: an unknown character, ragged rows, a blank line inside the
        map, no start or goal, two starts or goals, an open border, a goal that
        no wall-free route reaches from the start, or a start or goal inside a
        hole's disc.
    """
    if not cell_size > 0:
        raise MazeError(f"{source}: cell_size must be > 0, got {cell_size}")
    if not 0 < hole_radius:
        raise MazeError(f"{source}: hole_radius must be > 0, got {hole_radius}")

    if text.lstrip().startswith("["):
        text = _from_list_form(text, source)
    lines = text.splitlines()
    numbered = [(i + 1, "" if line.lstrip().startswith("#") else line)
                for i, line in enumerate(lines)]
    while numbered and not numbered[0][1].strip():
        numbered.pop(0)
    while numbered and not numbered[-1][1].strip():
        numbered.pop()
    if not numbered:
        raise MazeError(f"{source}: the map is empty")

    rows: list[str] = []
    where: list[list[tuple[int, int]]] = []  # (line, col) of each cell in the text
    for lineno, line in numbered:
        if not line.strip():
            raise MazeError(f"{source}:{lineno}: blank line inside the map")
        cells, pos = [], []
        for colno, ch in enumerate(line, start=1):
            if ch in " \t\r":
                continue
            if ch in "cC":
                raise MazeError(
                    f"{source}:{lineno}:{colno}: 'c' (PointMaze's start-or-goal cell) is not "
                    "supported: this env has one fixed start and goal, so mark one cell r "
                    "(or R) and one g (or G)"
                )
            ch = ch.upper()
            if ch not in _KNOWN:
                raise MazeError(
                    f"{source}:{lineno}:{colno}: unknown character {ch!r} "
                    f"(use 1 wall, 0 floor, R start, G goal, H hole)"
                )
            cells.append(ch)
            pos.append((lineno, colno))
        rows.append("".join(cells))
        where.append(pos)

    width = len(rows[0])
    for (lineno, _), row in zip(numbered, rows, strict=True):
        if len(row) != width:
            raise MazeError(
                f"{source}:{lineno}: ragged rows: this row has {len(row)} cells, "
                f"the first row (line {numbered[0][0]}) has {width}"
            )

    def at(rc: tuple[int, int]) -> str:
        line, col = where[rc[0]][rc[1]]
        return f"{source}:{line}:{col}"

    maze = Maze(rows=tuple(rows), cell_size=float(cell_size), hole_radius=float(hole_radius),
                source=source)
    for char, name in ((START, "start"), (GOAL, "goal")):
        found = maze.cells(char)
        if not found:
            raise MazeError(f"{source}: no {name} ({char!r}) in the map")
        if len(found) > 1:
            raise MazeError(
                f"{at(found[1])}: two {name}s ({char!r}); the first is at {at(found[0])}"
            )

    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            border = r in (0, len(rows) - 1) or c in (0, width - 1)
            if border and ch != WALL:
                raise MazeError(
                    f"{at((r, c))}: open border ({ch!r}); the maze must be enclosed by walls (1)"
                )

    start, goal = maze.cells(START)[0], maze.cells(GOAL)[0]
    if not _reachable(rows, start, goal):
        raise MazeError(
            f"{at(goal)}: the goal is unreachable from the start at {at(start)} "
            f"(every route is blocked by walls)"
        )

    for rc, name in ((start, "start"), (goal, "goal")):
        p = maze.cell_center(*rc)
        for hrc in maze.cells(HOLE):
            d = float(np.linalg.norm(p - maze.cell_center(*hrc)))
            if d < hole_radius:
                raise MazeError(
                    f"{at(rc)}: the {name} lies on a hole: it is {d:.2f} m from the hole "
                    f"at {at(hrc)}, inside its radius {hole_radius:.2f} m"
                )
    return maze


def _from_list_form(text: str, source: str) -> str:
    """A Gymnasium-Robotics map, ``[[1, 1], [1, "r"], ...]``, as rows of characters."""
    import ast

    try:
        grid = ast.literal_eval(text.strip())
    except (ValueError, SyntaxError) as e:
        raise MazeError(f"{source}: not a map in the list form [[1, 1, ...], ...]: {e}") from None
    if not isinstance(grid, (list, tuple)) or not all(isinstance(r, (list, tuple)) for r in grid):
        raise MazeError(f"{source}: the list form must be a list of rows (lists)")
    out = []
    for i, row in enumerate(grid, start=1):
        cells = []
        for j, v in enumerate(row, start=1):
            ch = str(v).strip()
            if isinstance(v, bool) or len(ch) != 1:
                raise MazeError(f"{source}: row {i}, cell {j}: {v!r} is not a map cell "
                                "(use 1, 0, 'r', 'g' or 'h')")
            cells.append(ch)
        out.append(" ".join(cells))
    return "\n".join(out)


def _reachable(rows: Sequence[str], a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether a route of non-wall cells joins ``a`` and ``b``.

    Holes are passable here: only walls block a route (a hole makes a route
    unsafe, not impossible).
    """
    return _route_moves(rows, a, b, blocked=(WALL,)) is not None


def route_moves_from(rows: Sequence[str], a: tuple[int, int],
                     blocked: Sequence[str]) -> dict[tuple[int, int], int]:
    """Every cell's fewest 4-connected moves from ``a`` avoiding ``blocked`` cells
    (breadth-first search); cells with no route are left out."""
    dist, queue = {a: 0}, collections.deque([a])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if (
                0 <= n[0] < len(rows)
                and 0 <= n[1] < len(rows[0])
                and rows[n[0]][n[1]] not in blocked
                and n not in dist
            ):
                dist[n] = dist[(r, c)] + 1
                queue.append(n)
    return dist


def _route_moves(rows: Sequence[str], a: tuple[int, int], b: tuple[int, int],
                 blocked: Sequence[str]) -> int | None:
    """Fewest 4-connected cell moves from ``a`` to ``b`` avoiding ``blocked`` cells, or
    None when no route exists."""
    return route_moves_from(rows, a, blocked).get(b)


def load_maze(spec: str | Maze, *, cell_size: float = 1.0,
              hole_radius: float = HOLE_RADIUS) -> Maze:
    """A built-in layout by name, or a user's map file by path.

    Args:
      spec: a name from :data:`LAYOUTS`, a path to a map file, ``gen:SEED`` or
        ``gen:SEED:WxH`` (a generated maze, ``envs.maze_gen``), or a :class:`Maze`
        (returned as is).
      cell_size: width of a cell, metres.
      hole_radius: radius of a hole's disc, metres.

    Raises:
      MazeError: for an unknown name, an unreadable file or a bad map.
    """
    if isinstance(spec, Maze):
        return spec
    if spec.startswith("gen:"):  # a generated maze (envs.maze_gen)
        from envs import maze_gen

        try:
            text = maze_gen.generate(spec)
        except ValueError as e:
            raise MazeError(str(e)) from None
        return parse_maze(text, cell_size=cell_size, hole_radius=hole_radius, source=spec)
    if spec in LAYOUTS:
        path, source = os.path.join(_ASSETS, f"{spec}.txt"), spec
    elif os.path.sep in spec or spec.endswith(".txt") or os.path.exists(spec):
        path, source = spec, spec
    else:
        import difflib

        near = difflib.get_close_matches(spec, list(LAYOUTS), n=1)
        hint = f"did you mean {near[0]!r}? " if near else ""
        raise MazeError(
            f"unknown maze {spec!r}: {hint}use a built-in layout ({', '.join(LAYOUTS)}) "
            f"or the path of a map file"
        )
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise MazeError(f"cannot read maze file {path!r}: {e.__class__.__name__}: {e}") from None
    return parse_maze(text, cell_size=cell_size, hole_radius=hole_radius, source=source)
