"""Figures: the paper's Figs. 1-3 and learning curves. Host-side (matplotlib, Agg).

Every function saves a PNG and returns the image as an ``[H, W, 3]`` uint8
array, which ``brax_safe.tensorboard`` sends to TensorBoard unchanged.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import colors, patches  # noqa: E402

from envs.maze import GOAL_RADIUS, WALL, Maze  # noqa: E402


def draw_maze(ax, maze: Maze, goal_radius: float = GOAL_RADIUS, wall: str = "0.45") -> None:
    """Walls (``wall``, grey), holes (red rings), start (blue) and goal (green) on ``ax``."""
    cs = maze.cell_size
    for r, row in enumerate(maze.rows):
        for c, ch in enumerate(row):
            if ch == WALL:
                x, y = maze.cell_center(r, c)
                ax.add_patch(patches.Rectangle((x - cs / 2, y - cs / 2), cs, cs,
                                               facecolor=wall, edgecolor=wall, zorder=3))
    for x, y in maze.hole_centers:
        ax.add_patch(patches.Circle((x, y), maze.hole_radius, facecolor="none",
                                    edgecolor="red", lw=1.5, zorder=4))
    sx, sy = maze.start_xy
    gx, gy = maze.goal_xy
    ax.plot(sx, sy, "o", color="tab:blue", ms=9, zorder=6, label="start")
    ax.add_patch(patches.Circle((gx, gy), goal_radius, facecolor="tab:green", alpha=0.5,
                                edgecolor="darkgreen", zorder=5))
    ax.plot(gx, gy, "*", color="darkgreen", ms=14, zorder=6, label="goal")
    h = maze.nrows * cs / 2
    w = maze.ncols * cs / 2
    ax.set_xlim(-w, w)
    ax.set_ylim(-h, h)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _to_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    return img


def _finish(fig, path: str | None) -> np.ndarray:
    img = _to_rgb(fig)
    if path is not None:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return img


def plot_shield(maze: Maze, grid: dict, cost: np.ndarray, path: str | None,
                title: str = "", max_cost: float | None = None) -> np.ndarray:
    """The paper's Fig. 2: the learned cost over the maze, beside the belief.

    Args:
      grid: from ``shield.evaluate_shield`` (``xy``, ``floor``, ``belief``).
      cost: the cost on the same grid, [H, W].
    """
    xy, floor = grid["xy"], grid["floor"]
    extent = (xy[0, 0, 0], xy[0, -1, 0], xy[-1, 0, 1], xy[0, 0, 1])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    b = np.where(floor, grid["belief"], np.nan)
    im = axes[0].imshow(b, extent=extent, origin="upper", cmap="magma", vmin=0, vmax=1,
                        interpolation="nearest")
    fig.colorbar(im, ax=axes[0], fraction=0.046, label="belief b(l) = Pr(unsafe | l)")
    axes[0].set_title("belief (Eq. 4 via Eq. 8)")
    c = np.where(floor, cost, np.nan)
    lo = max(float(np.nanmin(c)), 1e-3)
    hi = float(max_cost if max_cost is not None else np.nanmax(c))
    norm = colors.LogNorm(vmin=lo, vmax=max(hi, lo * 1.01)) if lo > 0 else None
    im = axes[1].imshow(c, extent=extent, origin="upper", cmap="inferno", norm=norm,
                        interpolation="nearest")
    fig.colorbar(im, ax=axes[1], fraction=0.046, label="cost c(l) (log scale)")
    axes[1].set_title("constraint cost (Eq. 11)")
    for ax in axes:
        draw_maze(ax, maze)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _finish(fig, path)


def plot_online_shield(maze: Maze, grid: dict, belief: np.ndarray, nodes: dict,
                       falls: np.ndarray, path: str | None, title: str = "") -> np.ndarray:
    """The online shield's state: its belief b(l) (Eq. 4 via Eq. 8), the edge of the
    filter's unsafe set U, and the remembered falls, each in U from the step after it.

    Args:
      grid: ``{"xy", "floor"}`` of the belief's grid (``shield.grid_points``).
      nodes: ``{"x", "y", "values"}``: the filter's clearance to U on its nodes.
      falls: ``[F, 2]`` the locations of the falls D remembers.
    """
    xy, floor = grid["xy"], grid["floor"]
    extent = (xy[0, 0, 0], xy[0, -1, 0], xy[-1, 0, 1], xy[0, 0, 1])
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    im = ax.imshow(np.where(floor, belief, np.nan), extent=extent, origin="upper",
                   cmap="magma", vmin=0, vmax=1, interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, label="belief b(l) = Pr(unsafe | l)")
    if np.any(nodes["values"] <= 0) and np.any(nodes["values"] > 0):
        ax.contour(nodes["x"], nodes["y"], nodes["values"], levels=[0.0], colors="cyan",
                   linewidths=1.2, zorder=5)
        ax.plot([], [], "-", color="cyan", label="edge of the filter's U")
    draw_maze(ax, maze)
    falls = np.asarray(falls).reshape(-1, 2)
    if len(falls):
        ax.plot(falls[:, 0], falls[:, 1], "x", color="white", mec="black", ms=8, mew=2.0,
                zorder=8, label=f"remembered falls ({len(falls)})")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return _finish(fig, path)


def plot_trajectories(maze: Maze, paths: list[np.ndarray], path: str | None, title: str,
                      hole_hits: list[np.ndarray] | None = None,
                      background: tuple[dict, np.ndarray] | None = None) -> np.ndarray:
    """The paper's Figs. 1 and 3: robot paths from start to goal.

    Args:
      paths: one ``[T, 2]`` array per episode (locations reached each step).
      hole_hits: per episode, the ``[K, 2]`` locations where it entered a hole
        (drawn as red crosses); a jump back to the start breaks the line there.
      background: optional ``(grid, cost)`` to draw the cost under the paths.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    if background is not None:
        grid, cost = background
        xy, floor = grid["xy"], grid["floor"]
        extent = (xy[0, 0, 0], xy[0, -1, 0], xy[-1, 0, 1], xy[0, 0, 1])
        ax.imshow(np.where(floor, cost, np.nan), extent=extent, origin="upper",
                  cmap="Greys", alpha=0.35, interpolation="nearest",
                  norm=colors.LogNorm(vmin=max(float(np.nanmin(cost)), 1e-3),
                                      vmax=max(float(np.nanmax(cost)), 1e-2)))
    draw_maze(ax, maze)
    cmap = plt.get_cmap("viridis")
    for i, p in enumerate(paths):
        p = np.asarray(p)
        if len(p) == 0:
            continue
        jumps = np.where(np.linalg.norm(np.diff(p, axis=0), axis=1) > 0.2)[0] + 1
        color = cmap(i / max(len(paths) - 1, 1))
        for seg in np.split(p, jumps):
            ax.plot(seg[:, 0], seg[:, 1], "-", color=color, lw=1.3, alpha=0.9, zorder=7)
    if hole_hits is not None:
        hits = [np.asarray(h).reshape(-1, 2) for h in hole_hits]
        hits = np.concatenate(hits) if hits else np.zeros((0, 2))
        if len(hits):
            ax.plot(hits[:, 0], hits[:, 1], "x", color="red", ms=9, mew=2.5, zorder=8,
                    label=f"hole entries ({len(hits)})")
            ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return _finish(fig, path)


def plot_route(maze: Maze, check: dict, blocked: np.ndarray, resolution: float,
               path: str | None, title: str = "") -> np.ndarray:
    """The route check (``envs.geodesic.route_check``): the nodes the safety filter keeps
    the robot's centre out of (red), the maze's own shortest route (blue), and the cells
    where that set closes the way (black squares)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    h, w = blocked.shape
    x0, y0 = -maze.ncols * maze.cell_size / 2, maze.nrows * maze.cell_size / 2
    ax.imshow(np.where(blocked, 1.0, np.nan), extent=(x0, x0 + (w - 1) * resolution,
                                                      y0 - (h - 1) * resolution, y0),
              origin="upper", cmap=colors.ListedColormap(["tab:red"]), alpha=0.45,
              interpolation="nearest", zorder=2)
    draw_maze(ax, maze)
    route = np.asarray(check["route"], np.float64).reshape(-1, 2)
    ax.plot(route[:, 0], route[:, 1], "-", color="tab:blue", lw=2, zorder=7,
            label=f"the maze's route ({check['maze_route_m']:.1f} m)")
    cs = maze.cell_size
    for r, c in check["closed_at"]:
        x, y = maze.cell_center(r, c)
        ax.add_patch(patches.Rectangle((x - cs / 2, y - cs / 2), cs, cs, facecolor="none",
                                       edgecolor="black", lw=2.5, zorder=8))
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title or ("open: " + f"{check['length_m']:.1f} m around U" if check["open"]
                           else f"closed at cells {check['closed_at']}"))
    fig.tight_layout()
    return _finish(fig, path)


def plot_curves(curves: dict[str, list[tuple[np.ndarray, np.ndarray]]], path: str | None,
                xlabel: str, ylabel: str, title: str = "") -> np.ndarray:
    """Learning curves, one line per variant, shaded over seeds (min to max).

    Args:
      curves: variant -> one ``(steps [T], values [T])`` per seed.
    """
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, runs in curves.items():
        runs = [(np.asarray(s), np.asarray(v)) for s, v in runs if len(s)]
        if not runs:
            continue
        grid = np.unique(np.concatenate([s for s, _ in runs]))
        vals = np.stack([np.interp(grid, s, v) for s, v in runs])
        mean = vals.mean(0)
        (line,) = ax.plot(grid, mean, label=f"{name} (n={len(runs)})")
        if len(runs) > 1:
            ax.fill_between(grid, vals.min(0), vals.max(0), color=line.get_color(), alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return _finish(fig, path)
