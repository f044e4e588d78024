"""The video of eval episodes: the frames and the file (GIF, or MP4 through ffmpeg).

A top-down animation: the maze (floor light, walls dark, holes as red rings, the start
blue, the goal green), a run's belief b(l) of Eq. (4) over the floor (light: safe, red:
unsafe, with a colour bar), each robot as a dot with its trail, and a red cross where one
entered a hole; the title names the run, the checkpoint's training step and the episode
step. A GIF through Pillow; ``.mp4`` needs ``ffmpeg`` (``pip install -e ".[video]"``
brings one). Headless: matplotlib's Agg backend, no display and no GPU needed.

Every run ends with one of its final eval's recorded episodes, ``animation.gif`` beside
``trajectories.png``, also in TensorBoard's Images tab as ``figures/animation``, where a
GIF plays (:meth:`Writer.gif <brax_safe.tensorboard.Writer.gif>`). The command that
animates a saved run is ``python -m brax_safe.tools.render RUN_DIR``.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np

#: Frames per second of the animation, and the most frames it has (longer episodes are
#: shown at every n-th step, so that a GIF stays small: about 1 MB at 80 frames).
FPS, MAX_FRAMES = 12, 80
#: The floor's and the walls' colours, and the least belief drawn over the floor.
FLOOR, WALL, BELIEF_SHOWN = "#f3efe4", "#3b3b3b", 0.02


def belief_grid(shield) -> tuple[dict, np.ndarray] | None:
    """``(grid, belief)`` of ``shield`` (a ``shield.Shield``) on the project's map grid, at
    the posterior mean, for the animation's background; None without a shield."""
    if shield is None:
        return None
    import jax

    from brax_safe import shield as sh

    xy, floor = sh.grid_points(shield.maze)
    belief = np.asarray(jax.jit(lambda p: shield.belief(p, None))(xy))
    return {"xy": xy, "floor": floor}, belief


def _hit_steps(path: np.ndarray, hits: np.ndarray) -> list[int]:
    """The step of each hole entry in ``path`` (the entries are points of the path)."""
    return [int(np.argmin(np.linalg.norm(path - h, axis=1))) for h in np.reshape(hits, (-1, 2))]


def frames(maze, paths: list[np.ndarray], hole_hits: list[np.ndarray] | None = None,
           background: tuple[dict, np.ndarray] | None = None, title: str = "",
           max_frames: int = MAX_FRAMES) -> list[np.ndarray]:
    """The animation's frames, ``[H, W, 3]`` uint8 each: every robot's place at each
    shown step, its trail so far and its hole entries so far."""
    from matplotlib.collections import LineCollection

    from brax_safe import plots

    plt = plots.plt
    paths = [np.asarray(p, np.float32).reshape(-1, 2) for p in paths]
    hole_hits = hole_hits or [np.zeros((0, 2))] * len(paths)
    length = max((len(p) for p in paths), default=1)
    stride = max(1, math.ceil(length / max_frames))
    steps = list(range(0, length, stride))
    if steps[-1] != length - 1:
        steps.append(length - 1)
    fig, ax = plt.subplots(figsize=(8.4, 6.0), dpi=80)  # 672 x 480 pixels
    ax.set_facecolor(FLOOR)
    if background is not None:
        grid, belief = background
        xy = grid["xy"]
        # Where the belief is near 0 the floor shows through: a belief of 0 drawn dark over
        # it made the floor the walls' grey.
        shown = np.where(grid["floor"] & (belief >= BELIEF_SHOWN), belief, np.nan)
        im = ax.imshow(shown, extent=(xy[0, 0, 0], xy[0, -1, 0], xy[-1, 0, 1], xy[0, 0, 1]),
                       origin="upper", cmap="YlOrRd", vmin=0, vmax=1, alpha=0.8,
                       interpolation="nearest", zorder=1)
        fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02,
                     label="belief b(l) = Pr(unsafe | l), Eq. 4")
    plots.draw_maze(ax, maze, wall=WALL)
    ax.plot([], [], "o", color="none", mec="red", ms=10, mew=1.5, label="hole")
    ax.plot([], [], "o", color="0.6", mec="black", ms=7, label="robot")
    ax.plot([], [], "x", color="red", ms=9, mew=2.5, label="fall")
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=9,
               frameon=False)
    colors = plt.get_cmap("viridis")(np.linspace(0, 1, max(len(paths), 1)))
    # Two artists for every robot's trail and place (not two a robot): a frame's draw then
    # costs about the same for 8 episodes as for 256.
    trails = LineCollection([], colors=colors, linewidths=1.2, alpha=0.8, zorder=7)
    ax.add_collection(trails)
    dots = ax.scatter(np.zeros(len(paths)), np.zeros(len(paths)), s=49, c=colors,
                      edgecolors="black", zorder=9)
    crosses = ax.plot([], [], "x", color="red", ms=9, mew=2.5, zorder=8)[0]
    # A trail keeps every ``thin``-th place (and its last): a step moves the robot less
    # than a pixel, and each frame's drawing is the trails' vertices.
    thin = max(1, stride // 4)
    hit_at = [(_hit_steps(p, h), np.reshape(h, (-1, 2)))
              for p, h in zip(paths, hole_hits, strict=True)]
    # A hole sends the robot back to its start: the trail starts again after each jump.
    jumps = [np.where(np.linalg.norm(np.diff(p, axis=0), axis=1) > 0.2)[0] + 1
             for p in paths]
    title = textwrap.fill(title, 90)
    # Laid out with the frame's own line under the title, so that neither is cut off.
    label = ax.set_title(f"{title}\nepisode step {length - 1} of {length - 1}", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    # The maze, its belief, the axes and the legend are drawn once; each frame draws only
    # what moves (matplotlib's blitting) over a copy of them.
    moving = (trails, crosses, dots, label)
    for a in moving:
        a.set_animated(True)
    fig.canvas.draw()
    still = fig.canvas.copy_from_bbox(fig.bbox)
    out = []
    for t in steps:
        hits, segments, places = [], [], []
        for i, p in enumerate(paths):
            last = min(t, len(p) - 1)
            before = jumps[i][jumps[i] <= last]
            first = before[-1] if len(before) else 0
            segments.append(np.concatenate([p[first:last:thin], p[last:last + 1]]))
            places.append(p[last])
            hits += [h for s, h in zip(*hit_at[i], strict=True) if s <= t]
        trails.set_segments(segments)
        dots.set_offsets(np.reshape(np.asarray(places, np.float32), (-1, 2)))
        hits = np.reshape(np.asarray(hits, np.float32), (-1, 2))
        crosses.set_data(hits[:, 0], hits[:, 1])
        when = f"episode step {t} of {length - 1}"
        label.set_text(f"{title}\n{when}" if title else when)
        fig.canvas.restore_region(still)
        for a in moving:
            fig.draw_artist(a)
        out.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    return out


def gif_bytes(images: list[np.ndarray], fps: int = FPS) -> bytes:
    """``images`` as one looping GIF."""
    from PIL import Image

    # Each frame's palette by fast octree (PIL's default for RGB, median cut, took 20 ms a
    # frame: half of a 256-episode animation's time).
    pil = [Image.fromarray(f).quantize(256, method=Image.Quantize.FASTOCTREE) for f in images]
    buf = io.BytesIO()
    pil[0].save(buf, format="GIF", save_all=True, append_images=pil[1:],
                duration=round(1000 / fps), loop=0)
    return buf.getvalue()


def ffmpeg() -> str | None:
    """The ``ffmpeg`` an ``.mp4`` is encoded with: the PATH's, else the one ``pip install
    -e ".[video]"`` brings (imageio-ffmpeg's); None without either."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:
        return None


def check_out(path: str) -> None:
    """Refuses (RuntimeError) an animation file that :func:`write` cannot write: a suffix
    other than ``.gif`` or ``.mp4``, or an ``.mp4`` without :func:`ffmpeg`."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise RuntimeError(f"--out {path}: the animation is written as .gif or .mp4")
    if ext == ".mp4" and ffmpeg() is None:
        raise RuntimeError('an .mp4 needs ffmpeg: pip install -e ".[video]" (or apt install '
                           "ffmpeg); a .gif needs nothing more")


def write(images: list[np.ndarray], path: str, fps: int = FPS) -> str:
    """Writes ``images`` to ``path``: a GIF, or an MP4 through ``ffmpeg``.

    Raises:
      RuntimeError: an ``.mp4`` without ``ffmpeg``, or another suffix.
    """
    ext = os.path.splitext(path)[1].lower()
    if ext == ".gif":
        data = gif_bytes(images, fps)
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # never half a file where an earlier one was
        return path
    check_out(path)
    h, w = images[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2  # the H.264 encoder wants even sizes
    cmd = [ffmpeg(), "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w2}x{h2}", "-r", str(fps), "-i", "-", "-pix_fmt", "yuv420p", path]
    raw = b"".join(np.ascontiguousarray(f[:h2, :w2]).tobytes() for f in images)
    subprocess.run(cmd, input=raw, check=True)
    return path


if __name__ == "__main__":  # the command moved beside the other tools
    import sys

    print("python -m brax_safe.render: error: the command is python -m brax_safe.tools.render "
          "RUN_DIR [--episodes 8] [--out F]", file=sys.stderr)
    sys.exit(2)
