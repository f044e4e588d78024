"""Random mazes from a seed: ``--maze gen:SEED`` (or ``gen:SEED:WxH``), printed as a map
file by ``python -m brax_safe.tools.maze_gen SEED``.

A maze is a grid of one-cell passages between one-cell walls, carved by a randomized
depth-first search (a perfect maze: one way between any two cells), braided on half of the
seeds (some dead ends opened into a neighbouring passage, so that loops give other ways).
R and G are the two ends of the longest route (the farthest cell from the farthest cell
from a random one). Holes go beside the route (a side passage's first cell) and at the
ends of dead ends, never on the route from R to G, so the way stays open; a hole's disc
(0.4 m) leaves 0.6 m to the middle of the passage beside it. Without a size the seed
draws one whose route is 6-40 m (the default maze's is 6.2 m). The same seed gives the
same maze on every machine (Python's ``random.Random``).
"""

from __future__ import annotations

import collections
import random

#: Passage cells across and down, drawn from these where the spec gives no size.
WIDTHS, HEIGHTS = range(3, 10), range(2, 8)
#: The route lengths, m, a drawn size must give (tries the next draw otherwise).
ROUTE_M = (6.0, 40.0)
#: A maze's route length m per cell of route.
CELL_M = 1.0


def parse_spec(spec: str) -> tuple[int, tuple[int, int] | None]:
    """``(seed, (width, height) or None)`` of ``gen:SEED`` or ``gen:SEED:WxH`` (the map's
    size in cells, walls included: odd numbers from 5 up).

    Raises:
      ValueError: not of that form.
    """
    parts = spec.split(":")
    if len(parts) not in (2, 3) or parts[0] != "gen" or not parts[1].isdigit():
        raise ValueError(f"maze {spec!r}: a generated maze is gen:SEED or gen:SEED:WxH "
                         "(e.g. gen:7 or gen:7:15x13)")
    size = None
    if len(parts) == 3:
        try:
            w, h = (int(x) for x in parts[2].lower().split("x"))
        except ValueError:
            raise ValueError(f"maze {spec!r}: the size is WxH, e.g. 15x13") from None
        if w < 5 or h < 5 or w % 2 == 0 or h % 2 == 0 or w * h > 61 * 61:
            raise ValueError(f"maze {spec!r}: width and height are odd, from 5 up (walls "
                             "included), and at most 61 x 61")
        size = (w, h)
    return int(parts[1]), size


def _carve(rng: random.Random, cw: int, ch: int, braid: bool) -> list[list[str]]:
    """The grid (``1`` wall, ``0`` floor) of ``cw`` x ``ch`` passage cells."""
    w, h = 2 * cw + 1, 2 * ch + 1
    grid = [["1"] * w for _ in range(h)]
    start = (rng.randrange(cw), rng.randrange(ch))
    stack, seen = [start], {start}
    grid[2 * start[1] + 1][2 * start[0] + 1] = "0"
    while stack:
        x, y = stack[-1]
        nbrs = [(x + dx, y + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if 0 <= x + dx < cw and 0 <= y + dy < ch and (x + dx, y + dy) not in seen]
        if not nbrs:
            stack.pop()
            continue
        nx, ny = rng.choice(nbrs)
        grid[y + ny + 1][x + nx + 1] = "0"  # the wall between (x, y) and (nx, ny)
        grid[2 * ny + 1][2 * nx + 1] = "0"
        seen.add((nx, ny))
        stack.append((nx, ny))
    if braid:
        for y in range(ch):
            for x in range(cw):
                r, c = 2 * y + 1, 2 * x + 1
                if _floor_neighbours(grid, r, c) == 1 and rng.random() < 0.5:
                    walls = [(r + dr, c + dc) for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0))
                             if 0 < r + 2 * dr < h - 1 and 0 < c + 2 * dc < w - 1
                             and grid[r + dr][c + dc] == "1"]
                    if walls:
                        wr, wc = rng.choice(walls)
                        grid[wr][wc] = "0"
    return grid


def _floor_neighbours(grid, r: int, c: int) -> int:
    return sum(grid[r + dr][c + dc] != "1" for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)))


def _bfs(grid, src):
    """Distances in cells from ``src`` over the floor, and each cell's parent."""
    dist, parent = {src: 0}, {src: None}
    queue = collections.deque([src])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            n = (r + dr, c + dc)
            if grid[n[0]][n[1]] != "1" and n not in dist:
                dist[n], parent[n] = dist[(r, c)] + 1, (r, c)
                queue.append(n)
    return dist, parent


def _layout(rng: random.Random, cw: int, ch: int) -> tuple[list[list[str]], int, bool]:
    braid = rng.random() < 0.5
    grid = _carve(rng, cw, ch, braid)
    cells = [(r, c) for r in range(len(grid)) for c in range(len(grid[0])) if grid[r][c] == "0"]
    first = rng.choice(cells)
    d, _ = _bfs(grid, first)
    start = max(sorted(d), key=lambda k: d[k])
    d, parent = _bfs(grid, start)
    goal = max(sorted(d), key=lambda k: d[k])
    route, node = set(), goal
    while node is not None:
        route.add(node)
        node = parent[node]
    grid[start[0]][start[1]], grid[goal[0]][goal[1]] = "R", "G"
    # Holes: at dead ends, and at a side passage's first cell beside the route.
    dead = [p for p in cells if p not in route and _floor_neighbours(grid, *p) == 1]
    beside = sorted({(r + dr, c + dc) for r, c in route
                     for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0))
                     if grid[r + dr][c + dc] == "0" and (r + dr, c + dc) not in route})
    want = max(1, len(route) // 5)
    picks = rng.sample(beside, min(len(beside), (want + 1) // 2))
    rest = [p for p in dead if p not in picks]
    picks += rng.sample(rest, min(len(rest), want - len(picks)))
    for r, c in picks:
        grid[r][c] = "H"
    return grid, d[goal], braid


def generate(spec: str) -> str:
    """The map text of ``gen:SEED`` or ``gen:SEED:WxH`` (:func:`parse_spec`), a comment
    first that names it.

    Raises:
      ValueError: a bad spec.
    """
    seed, size = parse_spec(spec)
    rng = random.Random(seed)
    for _ in range(1000):
        if size is None:
            cw, ch = rng.choice(WIDTHS), rng.choice(HEIGHTS)
        else:
            cw, ch = (size[0] - 1) // 2, (size[1] - 1) // 2
        grid, cells, braid = _layout(rng, cw, ch)
        route_m = cells * CELL_M
        holes = sum(row.count("H") for row in grid)
        if holes and (size is not None or ROUTE_M[0] <= route_m <= ROUTE_M[1]):
            break
    else:
        raise ValueError(f"maze {spec!r}: no layout of this size has room for a hole off "
                         "its route")
    w, h = 2 * cw + 1, 2 * ch + 1
    kind = "braided" if braid else "perfect"
    head = (f"# generated maze {spec}: {w} x {h} cells, {kind}, {holes} holes, "
            f"{route_m:.0f} cells of route from R to G")
    return "\n".join([head, *(" ".join(row) for row in grid)]) + "\n"
