"""Run folders: one folder holds everything a run made. Host-side.

    runs/<name>/
      config.json        every resolved setting, and the jax/brax/mujoco versions
      exploration.npz    the dataset D (Eq. 3), with its maze and seed
      shield/            the VAE shield (Orbax params + config.json)
      shield_metrics.json, shield_heatmap.png
      checkpoints/       Orbax policy checkpoints, one folder per env step
      events.out.tfevents.*   TensorBoard
      summary.json, trajectories_*.png, curves.png

A folder is created only after every input has been checked, and an existing
one is never written to unless the run is resumed.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys


class RunError(ValueError):
    """A run folder that cannot be used as asked."""


def versions() -> dict:
    """Versions of what shapes the numbers: Python, jax, brax, mujoco, ..."""
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "brax", "mujoco", "flax", "optax", "orbax.checkpoint"):
        try:
            mod = __import__(name, fromlist=["__version__"])
            out[name] = getattr(mod, "__version__", "?")
        except ImportError:
            out[name] = None
    try:
        from importlib.metadata import version

        out["mujoco-mjx"] = version("mujoco-mjx")
    except Exception:
        out["mujoco-mjx"] = None
    return out


def device_description() -> dict:
    import jax

    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind,
            "device_count": jax.device_count(), "host": platform.node()}


def default_name(maze: str, stage: str, shaping: str, seed: int) -> str:
    stem = os.path.splitext(os.path.basename(maze))[0]
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    tag = "shield" if stage == "shield" else shaping
    return f"{stem}-{tag}-seed{seed}-{stamp}"


def prepare(run_dir: str, resume: bool) -> str:
    """Checks that ``run_dir`` may be used, without creating it.

    Raises:
      RunError: it exists and ``resume`` is off, or ``resume`` is on and it
        holds no run to resume.
    """
    run_dir = os.path.abspath(run_dir)
    exists = os.path.exists(run_dir)
    if resume:
        if not os.path.isfile(os.path.join(run_dir, "config.json")):
            raise RunError(f"--resume: no run to resume at {run_dir} (no config.json)")
    elif exists and (not os.path.isdir(run_dir) or os.listdir(run_dir)):
        raise RunError(
            f"run folder {run_dir} already exists; pass --resume to continue it, or choose "
            "another --run_dir"
        )
    return run_dir


def write_json(path: str, data: dict) -> None:
    """Writes JSON atomically (temp file + rename): never a half-written file."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_default)
        f.write("\n")
    os.replace(tmp, path)


def read_json(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def _default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    if isinstance(o, tuple):
        return list(o)
    return str(o)


def command_line() -> str:
    import shlex

    words = [os.path.basename(sys.argv[0])] + sys.argv[1:]
    return "python " + " ".join(shlex.quote(a) for a in words)
