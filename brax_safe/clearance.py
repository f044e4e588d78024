"""The clearance grid that the safety filter and the online shield share: the nodes, the
free mask and the wall gap, the filter's four-corner cell layout, and U's clearance field.

The filter reads a lower bound of the distance to the unsafe set U on the project's one
grid (``envs.geodesic.RESOLUTION``, 5 cm) by a bilinear blend of each cell's four corners;
the online shield makes the same field from its state at each refit and after each fall
(``brax_safe.online_shield``), and the pretrained shield once (:class:`ClearanceField`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from brax_safe.config import DEFAULTS
from envs import geodesic
from envs.geodesic import ROBOT_RADIUS, DistanceField, node_grid

#: The grid's spacing, m: the project's one grid.
RESOLUTION = geodesic.RESOLUTION
#: The entry of ``State.info`` that holds ``--shield online``'s state, whose field the
#: filter reads (``brax_safe.online_shield``).
KEY = "online_shield"


def node_layout(maze, resolution: float = RESOLUTION):
    """``(x0, y0, x [H, W], y [H, W], free [H, W], wall_gap [H, W])``: the grid's nodes
    (float64), where the robot's centre can be, and the gap between its sphere and the
    nearest wall, m (negative where the centre cannot be). Host-side."""
    x0, y0, x, y, d_wall = node_grid(maze, resolution)
    free = d_wall >= ROBOT_RADIUS - 1e-9
    gap = (np.minimum(d_wall, 1e3) - ROBOT_RADIUS).astype(np.float32)
    return x0, y0, x, y, free, gap


def cell_corners(values, gap, memory):
    """[(H-1)(W-1), 4, 3]: each grid cell's four corners ((r, c), (r, c+1), (r+1, c),
    (r+1, c+1)) of the clearance to U, the wall gap and the clearance to the remembered
    falls, as :meth:`ClearanceField.clearances` reads them. numpy or jax arrays."""
    xp = jnp if isinstance(values, jax.Array) else np
    both = xp.stack([xp.asarray(values), xp.asarray(gap), xp.asarray(memory)], -1)
    cells = xp.stack([both[:-1, :-1], both[:-1, 1:], both[1:, :-1], both[1:, 1:]], 2)
    return cells.reshape(-1, 4, 3).astype(xp.float32)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _field_of(believed, seen, resolution: float, support: float):
    """``envs.geodesic.clearance`` of the ``believed`` nodes within ``support`` of the
    ``seen`` ones, and of those (``geodesic.supported``). Both are [H, W] masks, so that
    the program is the same whatever the number of seen locations (another seed's)."""
    return geodesic.clearance(geodesic.supported(believed, seen, support, resolution),
                              resolution)


@dataclasses.dataclass(frozen=True, eq=False)
class ClearanceField:
    """A lower bound of the distance to the unsafe set U, metres, on a grid (jittable lookup),
    and the gap between the robot's sphere and the nearest wall (negative where the
    robot's centre cannot be)."""

    grid: DistanceField  # the same grid and bilinear lookup as the geodesic field
    floor: DistanceField  # the gap between the robot's sphere and the nearest wall, m
    #: The clearance to the remembered falls alone (the locations D saw unsafe), m, on the
    #: same grid: what the accounting of the refusals at a remembered fall reads.
    memory: np.ndarray | None = None

    def __call__(self, xy):
        return self.grid.lookup(xy)

    @functools.cached_property
    def _corners(self) -> np.ndarray:
        """:func:`cell_corners` of the three fields (built once, not at every trace of the
        filter)."""
        memory = (np.full(self.grid.values.shape, geodesic.FAR) if self.memory is None
                  else self.memory)
        return cell_corners(self.grid.values, self.floor.values, memory)

    def clearance_and_gap(self, xy, corners=None):
        """``(self(xy), the wall gap at xy)`` (:meth:`clearances`' first two)."""
        return self.clearances(xy, corners)[:2]

    def clearances(self, xy, corners=None):
        """``(self(xy), the wall gap at xy, the clearance to the remembered falls at xy)``
        from one gather of the three grids' cell corners (the filter's inner loop: the same
        bilinear blend as ``DistanceField.lookup``). ``corners``: the same grid's corners
        from elsewhere (``--shield online``'s state), else this field's own."""
        g = self.grid
        h, w = g.values.shape
        corners = jnp.asarray(self._corners) if corners is None else corners
        fc = jnp.clip((xy[..., 0] - g.x0) / g.resolution, 0.0, w - 1.0)
        fr = jnp.clip((g.y0 - xy[..., 1]) / g.resolution, 0.0, h - 1.0)
        c0 = jnp.clip(jnp.floor(fc).astype(jnp.int32), 0, w - 2)
        r0 = jnp.clip(jnp.floor(fr).astype(jnp.int32), 0, h - 2)
        tc, tr = (fc - c0)[..., None], (fr - r0)[..., None]
        v = corners[r0 * (w - 1) + c0]  # [..., 4, 3]: (r, c), (r, c+1), (r+1, c), (r+1, c+1)
        top = v[..., 0, :] * (1 - tc) + v[..., 1, :] * tc
        bottom = v[..., 2, :] * (1 - tc) + v[..., 3, :] * tc
        both = top * (1 - tr) + bottom * tr
        return both[..., 0], both[..., 1], both[..., 2]

    @property
    def lookup_error(self) -> float:
        """How far a bilinear lookup of a 1-Lipschitz field can overstate it: half a
        grid diagonal."""
        return self.grid.resolution / math.sqrt(2.0)

    @classmethod
    def _build(cls, maze, unsafe_distance, resolution: float, memory=None) -> ClearanceField:
        x0, y0, x, y, free, wall_gap = node_layout(maze, resolution)
        values = unsafe_distance(x, y, free)
        memory = None if memory is None else np.asarray(memory(x, y), np.float32)
        grid = DistanceField(values=values.astype(np.float32), x0=x0, y0=y0,
                             resolution=float(resolution), free=free)
        floor = DistanceField(values=wall_gap, x0=x0, y0=y0,
                              resolution=float(resolution), free=free)
        return cls(grid, floor, memory)

    @classmethod
    def oracle(cls, maze, resolution: float = RESOLUTION) -> ClearanceField:
        """The ground truth: the exact distance to the nearest hole disc (negative inside)."""

        def dist(x, y, free):
            if len(maze.hole_centers) == 0:
                return np.full(x.shape, 1e3)
            c = np.asarray(maze.hole_centers)
            d = np.hypot(x[..., None] - c[:, 0], y[..., None] - c[:, 1]) - maze.hole_radius
            return d.min(-1)

        return cls._build(maze, dist, resolution)

    @classmethod
    def from_belief(cls, maze, belief_fn, threshold: float,
                    resolution: float = RESOLUTION, unsafe_seen=(),
                    support: float = DEFAULTS.filter.filter_support) -> ClearanceField:
        """U = {b > threshold} from ``belief_fn(xy [N, 2]) -> [N]``, evaluated on the nodes,
        and every location in ``unsafe_seen`` [F, 2] (where the data saw u = 1).

        The belief between nodes is their bilinear blend, which passes the
        threshold only in a grid square with an unsafe corner; every such
        point is within a square's diagonal of an unsafe node, so the node's
        value is its distance to the nearest unsafe node minus that
        diagonal. Only where the robot's centre can be counts: a belief
        inside a wall is never entered. A seen-unsafe location makes the
        four corners of its grid square unsafe, so it lies in U whatever the
        belief says there: a smooth belief can fall under the threshold over
        part of a hole the data has seen, and the filter must not let the
        robot back in there. The belief counts only within ``support`` m of
        a seen-unsafe location (``envs.geodesic.supported``): where no robot
        fell, the VAE's extrapolation does not close the way. The field is
        ``envs.geodesic.clearance``, as the online shield's refits make it.
        """
        def marked(x, y):
            return jnp.asarray(geodesic.mark_seen_host(np.zeros(x.shape, bool), unsafe_seen,
                                                       float(x[0, 0]), float(y[0, 0]),
                                                       resolution))

        def dist(x, y, free):
            xy = np.stack([x, y], -1).reshape(-1, 2)
            b = np.asarray(jax.jit(belief_fn)(jnp.asarray(xy, jnp.float32))).reshape(x.shape)
            return np.asarray(_field_of(jnp.asarray((b > threshold) & free), marked(x, y),
                                        resolution, float(support)))

        return cls._build(maze, dist, resolution,
                          memory=lambda x, y: geodesic.clearance(marked(x, y), resolution))

    @classmethod
    def from_shield(cls, shield, threshold: float, resolution: float = RESOLUTION,
                    support: float = DEFAULTS.filter.filter_support) -> ClearanceField:
        """U from the shield's posterior-mean belief, Eqs. (4) and (8), and the locations
        its data saw unsafe (``Shield.unsafe_seen``)."""
        from brax_safe import shield as sh

        fn = sh.belief_fn(shield, num_samples=1)
        return cls.from_belief(shield.maze, lambda xy: fn(shield.params, xy, None), threshold,
                               resolution, unsafe_seen=shield.unsafe_seen, support=support)
