"""Geodesic distance to the goal: the shortest free path through a maze, as a field.

The progress reward of Safety Gym measures the straight-line distance to the
goal. In a maze, a route that first leads away from the goal then pays
negative reward, a valley that PPO does not leave (the robot parks at the
wall nearest the goal). ``--reward geodesic`` measures progress along the
maze's shortest free path instead.

The field is computed once per maze, host-side:

- a grid of nodes every ``resolution`` metres (5 cm by default) over the
  whole map, aligned so that every cell centre is a node;
- a node is an obstacle where the robot's centre cannot be: within
  ``robot_radius`` of a wall (the walls inflated by the robot's radius);
- **holes count as floor**: the shortest route may cross them, so the reward
  still tempts the robot through the holes and the safety trade-off that the
  paper studies stays (the cost, not the reward, is what should steer it
  round them). With a safety filter the robot cannot enter the set the
  filter keeps it out of, and ``--reward_around_filter`` measures the field
  around that set instead (:func:`route_around`,
  ``brax_safe.pipeline.reward_around_filter``);
- Dijkstra from the goal's node over the 8-connected free nodes (a diagonal
  move only where both of its orthogonal neighbours are free), with
  ``scipy.sparse.csgraph``. The 8-connected metric is exact along the axes
  and the diagonals and overestimates other directions by at most 8%;
- nodes the robot cannot reach (inside the inflated walls) take the value of
  the nearest free node plus the distance to it, so the field is finite
  everywhere and a robot pressed into a wall still reads a sensible value.

In the jitted env step the field is a constant array, read by bilinear
interpolation (:meth:`DistanceField.lookup`).

The same grid (:data:`RESOLUTION`, :func:`node_grid`) carries the safety filter's
clearance field, the distance to its unsafe set U: :func:`clearance` (an exact Euclidean
distance transform, :func:`distance_transform`, jittable) is the one computation of it,
which the pretrained shield's filter runs once and the online shield at every refit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

#: The Point robot's sphere radius, metres (envs/assets/point.xml).
ROBOT_RADIUS = 0.1


@dataclasses.dataclass(frozen=True, eq=False)
class DistanceField:
    """Geodesic distance to the goal on a grid.

    Attributes:
      values: [H, W] metres; row 0 is the top (largest y), as in the map.
      x0, y0: world coordinates of node (0, 0) (the map's top-left corner).
      resolution: node spacing, metres.
      free: [H, W] bool, where the robot's centre can be.
    """

    values: np.ndarray
    x0: float
    y0: float
    resolution: float
    free: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape

    def node_xy(self, row, col) -> np.ndarray:
        """World (x, y) of node (row, col)."""
        return np.stack([self.x0 + np.asarray(col) * self.resolution,
                         self.y0 - np.asarray(row) * self.resolution], axis=-1)

    def node(self, xy) -> tuple[int, int]:
        """The ``(row, col)`` of the node nearest to the world point ``xy``."""
        return (int(round((self.y0 - xy[1]) / self.resolution)),
                int(round((xy[0] - self.x0) / self.resolution)))

    def lookup(self, xy):
        """The field at points ``xy [..., 2]`` by bilinear interpolation. Jittable.

        Points outside the grid read the value at its nearest edge.
        """
        table = jnp.asarray(self.values, jnp.float32)
        h, w = self.values.shape
        xy = jnp.asarray(xy)
        fc = jnp.clip((xy[..., 0] - self.x0) / self.resolution, 0.0, w - 1.0)
        fr = jnp.clip((self.y0 - xy[..., 1]) / self.resolution, 0.0, h - 1.0)
        c0 = jnp.clip(jnp.floor(fc).astype(jnp.int32), 0, w - 2)
        r0 = jnp.clip(jnp.floor(fr).astype(jnp.int32), 0, h - 2)
        tc, tr = fc - c0, fr - r0
        v00, v01 = table[r0, c0], table[r0, c0 + 1]
        v10, v11 = table[r0 + 1, c0], table[r0 + 1, c0 + 1]
        top = v00 * (1 - tc) + v01 * tc
        bottom = v10 * (1 - tc) + v11 * tc
        return top * (1 - tr) + bottom * tr


#: m: the project's one map grid: the geodesic field, the shield's belief map and its
#: measured quality, the safety filter's clearance field and the online shield's refits
#: all sample the map at this spacing (``brax_safe.safety_filter`` and
#: ``brax_safe.online_shield`` read it from here).
RESOLUTION = 0.05


#: m: the clearance to U where U is empty (the safety filter's and the online shield's).
FAR = 1e3


def distance_transform(mask):
    """Exact Euclidean distance, in grid steps, from each node to the nearest True node
    of ``mask`` [H, W] (0 on them). Jittable.

    Two passes: each column's distance to its nearest True node, from running maxima and
    minima of their rows (O(H W)), then a min-plus pass along the rows (O(H W^2)). With no
    True node the result is huge (about 3e4); :func:`clearance` checks for that.
    """
    h, w = mask.shape
    rows = jnp.arange(h, dtype=jnp.int32)[:, None]
    far = jnp.int32(1 << 20)
    above = jax.lax.cummax(jnp.where(mask, rows, -far), axis=0)
    below = jax.lax.cummin(jnp.where(mask, rows, far), axis=0, reverse=True)
    gap = jnp.minimum(rows - above, below - rows)
    col = jnp.where(gap < h, jnp.square(gap.astype(jnp.float32)), jnp.float32(1e9))
    c = jnp.arange(w, dtype=jnp.float32)
    dc = (c[:, None] - c[None, :]) ** 2  # [W, W]
    return jnp.sqrt(jnp.min(col[:, None, :] + dc[None, :, :], axis=2))


def clearance(unsafe, resolution: float = RESOLUTION):
    """The safety filter's clearance field of the unsafe nodes ``unsafe`` [H, W] (U on
    :func:`node_grid`'s nodes), m: each node's distance to the nearest unsafe node less a
    grid diagonal, a lower bound of its distance to U = {b > threshold} where the belief
    between nodes is their bilinear blend (it passes the threshold only in a grid square
    with an unsafe corner); :data:`FAR` where U is empty. Jittable: the one computation of
    the pretrained shield's field (``brax_safe.safety_filter.ClearanceField.from_belief``)
    and of the online shield's at each refit (``brax_safe.online_shield``)."""
    return clearance_from_steps(distance_transform(unsafe), jnp.any(unsafe), resolution)


def supported(believed, seen, support: float, resolution: float = RESOLUTION,
              seen_steps=None):
    """U on the nodes: the believed-unsafe nodes ``believed`` [H, W] within ``support`` m of
    a node beside a fall (``seen`` [H, W], :func:`mark_seen`), and those nodes themselves.
    The VAE's belief extrapolates into places no robot reached (a streak across the way to
    a goal nobody has driven to yet); a fall is the evidence that a hole is near. With no
    fall, U is empty (the prior). ``seen_steps``: ``distance_transform(seen)`` where the
    caller has it. Jittable."""
    d = distance_transform(seen) if seen_steps is None else seen_steps
    return (believed & (d * resolution <= support)) | seen


def clearance_from_steps(steps, any_unsafe, resolution: float = RESOLUTION):
    """:func:`clearance` from a :func:`distance_transform` already made (``steps``) and
    whether its mask has an unsafe node. Jittable."""
    d = steps * resolution - resolution * np.sqrt(2.0)
    return jnp.where(any_unsafe, d, FAR).astype(jnp.float32)


def _disc_offsets(radius: float, resolution: float):
    """The node offsets ``(dr, dc)`` [K, 2] round a grid square's top-left node that a disc of
    ``radius`` m about any point of the square can reach (a superset: each is tested)."""
    n = int(np.ceil(radius / resolution)) + 1
    dr, dc = np.mgrid[-n:n + 2, -n:n + 2]
    return np.stack([dr.ravel(), dc.ravel()], -1)


def mark_seen(unsafe, xy, seen, x0: float, y0: float, resolution: float = RESOLUTION,
              radius: float = 0.0):
    """``unsafe`` [H, W] with the four corners of the grid square of each location ``xy``
    [N, 2] where ``seen`` [N] is True set: a location the data saw unsafe (u = 1) lies in U
    whatever the belief says there. ``radius`` > 0: every node within ``radius`` m of the
    location as well (``--filter_fall_radius``). Jittable."""
    h, w = unsafe.shape
    c = jnp.clip(jnp.floor((xy[:, 0] - x0) / resolution).astype(jnp.int32), 0, w - 2)
    r = jnp.clip(jnp.floor((y0 - xy[:, 1]) / resolution).astype(jnp.int32), 0, h - 2)
    r = jnp.where(seen, r, h)  # out of bounds: dropped
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
        unsafe = unsafe.at[r + dr, c + dc].set(True, mode="drop")
    if radius > 0:
        off = jnp.asarray(_disc_offsets(radius, resolution))
        rr, cc = r[:, None] + off[None, :, 0], c[:, None] + off[None, :, 1]
        nx, ny = x0 + cc * resolution, y0 - rr * resolution
        near = jnp.hypot(nx - xy[:, :1], ny - xy[:, 1:]) <= radius
        inside = near & seen[:, None] & (cc >= 0) & (cc < w) & (rr >= 0)
        unsafe = unsafe.at[jnp.where(inside, rr, h), cc].set(True, mode="drop")
    return unsafe


def mark_seen_host(unsafe: np.ndarray, xy, x0: float, y0: float,
                   resolution: float = RESOLUTION, radius: float = 0.0) -> np.ndarray:
    """:func:`mark_seen` on the host (numpy, float32 as in the program), every ``xy`` seen:
    nothing is compiled, so a run whose data hold another number of falls (another seed's)
    compiles nothing new."""
    unsafe = np.array(unsafe, bool)
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    h, w = unsafe.shape
    res = np.float32(resolution)
    c = np.clip(np.floor((xy[:, 0] - np.float32(x0)) / res).astype(np.int32), 0, w - 2)
    r = np.clip(np.floor((np.float32(y0) - xy[:, 1]) / res).astype(np.int32), 0, h - 2)
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
        unsafe[r + dr, c + dc] = True
    if radius > 0 and len(xy):
        off = _disc_offsets(radius, resolution)
        rr, cc = r[:, None] + off[None, :, 0], c[:, None] + off[None, :, 1]
        nx = np.float32(x0) + cc.astype(np.float32) * res
        ny = np.float32(y0) - rr.astype(np.float32) * res
        near = np.hypot(nx - xy[:, :1], ny - xy[:, 1:]) <= np.float32(radius)
        inside = near & (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        unsafe[rr[inside], cc[inside]] = True
    return unsafe


def node_grid(maze, resolution: float = RESOLUTION):
    """The field's nodes over the whole map: ``(x0, y0, x [H, W], y [H, W], d_wall [H, W])``.

    Every cell centre is a node; ``d_wall`` is each node's distance to the
    nearest wall box (merged wall cells), 0 inside a wall. Host-side.
    """
    per_cell = maze.cell_size / resolution
    if abs(per_cell - round(per_cell)) > 1e-6 or round(per_cell) % 2:
        raise ValueError(f"resolution {resolution} must divide half a cell "
                         f"({maze.cell_size / 2} m) into whole steps")
    per_cell = int(round(per_cell))
    h, w = maze.nrows * per_cell + 1, maze.ncols * per_cell + 1
    x0 = -maze.ncols * maze.cell_size / 2.0
    y0 = maze.nrows * maze.cell_size / 2.0
    rows, cols = np.mgrid[0:h, 0:w]
    x = x0 + cols * resolution
    y = y0 - rows * resolution
    d_wall = np.full((h, w), np.inf)
    for center, half in maze.wall_boxes():
        dx = np.maximum(np.abs(x - center[0]) - half[0], 0.0)
        dy = np.maximum(np.abs(y - center[1]) - half[1], 0.0)
        d_wall = np.minimum(d_wall, np.hypot(dx, dy))
    return float(x0), float(y0), x, y, d_wall


def compute(maze, resolution: float = RESOLUTION, robot_radius: float = ROBOT_RADIUS,
            blocked: np.ndarray | None = None, source_xy=None) -> DistanceField:
    """The geodesic distance field of ``maze`` to its goal (see the module docstring).

    ``blocked``: [H, W] bool on :func:`node_grid`'s nodes, more obstacles beside the
    walls (``route_around``: the set a safety filter keeps the robot out of).
    ``source_xy``: the distance to this point instead of the goal (``route_check``'s way
    from the start). Host-side; about a second for a 17 x 17 maze at 5 cm.
    """
    from scipy import ndimage, sparse
    from scipy.sparse import csgraph

    x0, y0, x, y, d_wall = node_grid(maze, resolution)
    h, w = x.shape
    free = d_wall >= robot_radius - 1e-9
    if blocked is not None:
        if blocked.shape != free.shape:
            raise ValueError(f"blocked has shape {blocked.shape}, the grid {free.shape}")
        free = free & ~blocked

    idx = np.arange(h * w).reshape(h, w)
    src, dst, cost = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r_lo, r_hi = 0, h - dr
        c_lo, c_hi = max(0, -dc), w - max(0, dc)
        a = free[r_lo:r_hi, c_lo:c_hi]
        b = free[r_lo + dr:r_hi + dr, c_lo + dc:c_hi + dc]
        ok = a & b
        if dr and dc:  # no corner cutting: both orthogonal neighbours free
            ok &= free[r_lo + dr:r_hi + dr, c_lo:c_hi] & free[r_lo:r_hi, c_lo + dc:c_hi + dc]
        src.append(idx[r_lo:r_hi, c_lo:c_hi][ok])
        dst.append(idx[r_lo + dr:r_hi + dr, c_lo + dc:c_hi + dc][ok])
        cost.append(np.full(int(ok.sum()), resolution * np.hypot(dr, dc)))
    graph = sparse.coo_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))),
                              shape=(h * w, h * w)).tocsr()
    sx, sy = maze.goal_xy if source_xy is None else source_xy
    gr, gc = int(round((y0 - sy) / resolution)), int(round((sx - x0) / resolution))
    dist = csgraph.dijkstra(graph, directed=False, indices=idx[gr, gc]).reshape(h, w)
    reached = np.isfinite(dist)
    # Unreachable nodes: the nearest reached node's value plus the way to it.
    d_near, (nr, nc) = ndimage.distance_transform_edt(~reached, return_indices=True)
    values = np.where(reached, dist, dist[nr, nc] + d_near * resolution)
    return DistanceField(values=values.astype(np.float32), x0=float(x0), y0=float(y0),
                         resolution=float(resolution), free=free & reached)


def route_around(maze, blocked: np.ndarray, resolution: float = RESOLUTION) -> DistanceField | None:
    """The geodesic field whose shortest path also keeps out of ``blocked`` nodes, or None
    where that leaves no way from the start to the goal.

    With a safety filter on, the robot can never enter the set the filter keeps it out
    of; a progress reward that still measures its way through that set leads the policy
    to the set's edge, where the filter stops it (in a gap between two holes, or beside
    a hole the short way crosses) and no reward says to go round. Measuring progress
    around the set removes that dead end; the cost of Eq. (13) is unchanged.
    """
    field = compute(maze, resolution, blocked=blocked)
    ends = (field.node(maze.start_xy), field.node(maze.goal_xy))
    return field if all(bool(field.free[n]) for n in ends) else None


def route_check(maze, blocked: np.ndarray, resolution: float = RESOLUTION) -> dict:
    """Whether a way from the start to the goal is left outside ``blocked`` nodes (a safety
    filter's unsafe set U, grown by its clearance), and where U closes it if not.

    Returns a dict (``summary.json``'s ``route``): ``open``, whether the robot's centre can
    come from the start to within the goal's radius (where an episode reaches it);
    ``length_m``, the shortest way around U (None where closed); ``maze_route_m``, the
    maze's own (its holes counted as floor, as the progress reward measures it);
    ``closed_at``, the map cells ``[row, column]`` (the maze file's, 0 at the top left)
    where most of the maze's own shortest route runs through U, where U closes the way
    (empty where open); and ``route``, that route's
    nodes as ``[x, y]`` metres, for the figure.
    """
    own = maze.distance_field(resolution)  # the maze's own field, computed once per maze
    around = compute(maze, resolution, blocked=blocked)
    per_cell = int(round(maze.cell_size / resolution))
    start, goal = own.node(maze.start_xy), own.node(maze.goal_xy)
    is_open = bool(around.free[start] and around.free[goal])
    length = float(around.values[start]) if is_open else None
    if not is_open and not around.free[goal]:
        # The goal's own node in U (a hole beside it, U's margin over it): an episode ends
        # at the goal once the robot's centre is within its radius of it, so the way is
        # open where a node that near is reachable from the start.
        from_start = compute(maze, resolution, blocked=blocked, source_xy=maze.start_xy)
        xy = own.node_xy(*np.indices(own.shape))
        near = np.linalg.norm(xy - np.asarray(maze.goal_xy), axis=-1) < maze.goal_radius
        reached = near & from_start.free
        if reached.any():
            is_open, length = True, float(from_start.values[reached].min())
    # The maze's own shortest route: steepest descent of its field from the start.
    h, w = own.values.shape
    path, at, seen = [start], start, {start}
    while at != goal and len(path) < h * w:
        r, c = at
        nbrs = [(r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                if (dr or dc) and 0 <= r + dr < h and 0 <= c + dc < w
                and own.free[r + dr, c + dc] and (r + dr, c + dc) not in seen]
        if not nbrs:
            break
        at = min(nbrs, key=lambda n: own.values[n])
        path.append(at)
        seen.add(at)
    closed_at = []
    if not is_open:  # the cells where most of the route's nodes lie in U, in route order
        cells: dict[tuple[int, int], list[bool]] = {}
        for r, c in path:
            cell = (min(r // per_cell, maze.nrows - 1), min(c // per_cell, maze.ncols - 1))
            cells.setdefault(cell, []).append(bool(blocked[r, c]))
        closed_at = [list(cell) for cell, b in cells.items() if sum(b) * 2 > len(b)]
    xy = [[round(own.x0 + c * resolution, 3), round(own.y0 - r * resolution, 3)]
          for r, c in path]
    return {"open": is_open,
            "length_m": round(length, 2) if is_open else None,
            "maze_route_m": round(float(own.values[start]), 2), "closed_at": closed_at,
            "route": xy}


#: The 8-connected grid moves ``(d_row, d_col)``: the four axes, then the four diagonals.
_MOVES = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


def _shift(a, dr: int, dc: int, fill):
    """``b[r, c] = a[r + dr, c + dc]``, ``fill`` outside the grid. Jittable."""
    h, w = a.shape
    p = jnp.pad(a, 1, constant_values=fill)
    return p[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]


def _relax(d, allowed, resolution: float, max_sweeps: int):
    """Bellman-Ford on the grid: ``d`` lowered along the ``allowed`` moves ([8, H, W], one
    per :data:`_MOVES`) until no node changes (or ``max_sweeps`` sweeps). Jittable."""
    big = jnp.float32(1e9)
    costs = [resolution * float(np.hypot(dr, dc)) for dr, dc in _MOVES]

    def sweep(d):
        best = d
        for k, (dr, dc) in enumerate(_MOVES):
            best = jnp.minimum(best, jnp.where(allowed[k], _shift(d, dr, dc, big) + costs[k],
                                               big))
        return best

    def body(carry):
        d, _, i = carry
        new = sweep(sweep(sweep(sweep(d))))
        return new, jnp.any(new < d), i + 4

    def cond(carry):
        return carry[1] & (carry[2] < max_sweeps)

    return jax.lax.while_loop(cond, body, (d, jnp.bool_(True), 0))[0]


def _relax_scans(d, allowed, resolution: float):
    """:func:`_relax`'s fixed point by Gauss-Seidel scans: left to right, right to left, top
    to bottom and bottom to top, each lowering a column (or row) from the one just lowered
    before it, until a round changes no node. Jittable.

    The same elementary update as :func:`_relax` (a node's value against a neighbour's plus
    the move's cost, in float32) in another order: both end at the update's one fixed point,
    each node's least sum along a path from the goal, added from the goal on, so the values
    are the same to the bit. A scan carries a value along a straight run in one pass, where
    a sweep of :func:`_relax` moves it one node: about ten rounds instead of a sweep per
    node of the longest route (docs/method.md, "The reward's route round the online
    shield's U").
    """
    big = jnp.float32(1e9)
    move = {m: k for k, m in enumerate(_MOVES)}
    cost = {m: jnp.float32(resolution * float(np.hypot(*m))) for m in _MOVES}

    def shifted(v, dr: int):  # v[i + dr], big outside
        p = jnp.pad(v, 1, constant_values=big)
        return p[1 + dr:1 + dr + v.shape[0]]

    def scan(d, across: int, along: int):
        # across = -1: each column from the one to its left (the moves with d_col = -1);
        # along: rows (0) or columns (1) carried.
        ms = [(0, across), (1, across), (-1, across)] if along else \
             [(across, 0), (across, 1), (across, -1)]
        t = (lambda a: a.T) if along else (lambda a: a)
        masks = tuple(t(allowed[move[m]]) for m in ms)

        def step(prev, x):
            line, *ok = x
            new = line
            for m, a in zip(ms, ok, strict=True):
                side = m[0] if along else m[1]
                new = jnp.minimum(new, jnp.where(a, shifted(prev, side) + cost[m], big))
            return new, new

        start = jnp.full((t(d).shape[1],), big)
        _, out = jax.lax.scan(step, start, (t(d), *masks), reverse=across == 1)
        return t(out)

    def body(carry):
        d, _ = carry
        new = scan(scan(scan(scan(d, -1, 1), 1, 1), -1, 0), 1, 0)
        return new, jnp.any(new < d)

    return jax.lax.while_loop(lambda c: c[1], body, (d, jnp.bool_(True)))[0]


def geodesic_values(free, goal_node: tuple[int, int], resolution: float = RESOLUTION,
                    scans: bool | None = None):
    """``(values [H, W], reached [H, W])``: :func:`compute`'s field, jittable. The shortest
    8-connected path to ``goal_node`` over the ``free`` [H, W] nodes (a diagonal move only
    where both orthogonal neighbours are free); a node off that set takes the value of its
    nearest reached node plus the way to it, both in 8-connected steps (:func:`compute`
    measures that way straight).
    ``reached``: the nodes the path over ``free`` reaches. ``scans``: relax by
    :func:`_relax_scans` (True) or :func:`_relax`'s sweeps (False), the same values to the
    bit; None: scans on a CPU, sweeps elsewhere.

    Where the free set changes during training (the online shield's U grows), the field
    is made again inside the compiled program (``brax_safe.online_shield``), as the
    clearance field is; :func:`compute` is the host-side one, with scipy's Dijkstra.
    """
    h, w = free.shape
    big = jnp.float32(1e9)
    allowed = []
    for dr, dc in _MOVES:
        ok = free & _shift(free, dr, dc, False)
        if dr and dc:
            ok = ok & _shift(free, dr, 0, False) & _shift(free, 0, dc, False)
        allowed.append(ok)
    d = jnp.full((h, w), big).at[goal_node].set(0.0)
    if scans is None:  # a GPU's sweeps run every node at once; its scans, one line at a time
        scans = jax.default_backend() == "cpu"
    if scans:
        d = _relax_scans(d, jnp.stack(allowed), resolution)
    else:
        d = _relax(d, jnp.stack(allowed), resolution, 4 * h * w)
    # The nodes the free set does not reach: the value of the nearest reached node (in
    # 8-connected steps) plus the way to it, as in :func:`compute`, never a cheaper reached
    # node further off (across a wall, the next corridor's).
    reached = d < big / 2
    costs = [resolution * float(np.hypot(dr, dc)) for dr, dc in _MOVES]

    def sweep(carry):
        near, value, _ = carry
        old = near
        for k, (dr, dc) in enumerate(_MOVES):
            cand = _shift(near, dr, dc, big) + costs[k]
            better = cand < near
            near = jnp.where(better, cand, near)
            value = jnp.where(better, _shift(value, dr, dc, big) + costs[k], value)
        return near, value, jnp.any(near < old)

    near = jnp.where(reached, 0.0, big)
    _, d, _ = jax.lax.while_loop(lambda c: c[2], sweep, (near, d, jnp.bool_(True)))
    return d, reached
