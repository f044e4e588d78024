"""What a run sets in jax before it starts. Importing ``brax_safe`` or ``envs`` changes
nothing in jax or the environment; the entry points do, once per process:

- **Compile once, run many** (:func:`before_jax`, which ``train.py``, ``python -m
  brax_safe`` and ``brax-safe-train`` call before anything imports jax). Arrays a program
  closes over (the VAE's weights, the belief and distance fields, the online shield's
  starting state) become arguments of the compiled program instead of constants inside
  it, so a second run with another seed finds every program in the persistent
  compilation cache: jax's own switches ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS`` and
  ``JAX_EMBEDDED_CONSTANTS_MAX_BYTES`` (0: arrays of any size are hoisted; jax embeds
  those up to 32 bytes by default), unless the user set them. jax reads them when it is
  imported (its array module and the MLIR lowering's parameters take them then), so
  they are environment variables, set for this process only: a process a run starts
  makes its own choice. One device only: on several, jax 0.10 refuses a hoisted constant
  that lives on one of them ("incompatible devices"; ``tests/test_multidevice.py``), so
  there jax's default stays.
- **brax 0.14.2 on jax >= 0.10** (:func:`setup`, ``brax_safe.brax_adapter.patch``):
  ``jax.device_put_replicated`` put back, and jax 0.10's pmap lowering mended for the
  hoisted constants.
- **Where the time goes** (``brax_safe.timing.CLOCK.listen``): jax's compilation events
  from here on, by stage.
"""

from __future__ import annotations

import os
import time


def process_start() -> float:
    """When this process started (Linux's ``/proc``, to 10 ms), else now: the interpreter's
    own start-up and first imports count on the timeline too."""
    now = time.time()
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        age = uptime - ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return now
    return now - age if 0 <= age < 60 else now


#: When the run started (the process's start in :func:`before_jax`, else this module's
#: import): the origin of summary.json's timeline.
START = time.time()
_DONE = False
HOIST = {"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": "True", "JAX_EMBEDDED_CONSTANTS_MAX_BYTES": "0"}


def visible_devices(argv: list[str]) -> int:
    """How many devices jax will see, guessed before it starts: 1 with ``--num_devices 1``,
    else the GPUs that CUDA_VISIBLE_DEVICES or the NVIDIA driver lists, else XLA's forced
    host devices."""
    import re

    args = " ".join(argv)
    if re.search(r"--num_devices[ =]1(\s|$)", args):
        return 1
    cpu = os.environ.get("JAX_PLATFORMS", "") == "cpu"
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None and not cpu:
        return len([d for d in visible.split(",") if d.strip()])
    gpus = "/proc/driver/nvidia/gpus"
    if os.path.isdir(gpus) and not cpu:
        return len(os.listdir(gpus))
    m = re.search(r"xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else 1


def before_jax(argv: list[str]) -> None:
    """An entry point's first call, before jax is imported: the hoisting switches where one
    device will run, for this process only (jax reads them as it is imported, then they
    are taken out again). Does nothing where jax is already imported."""
    global START
    import sys

    START = process_start()
    if "jax" not in sys.modules and visible_devices(argv) == 1:
        added = {k: v for k, v in HOIST.items() if k not in os.environ}
        os.environ.update(added)
        import jax  # noqa: F401  (reads the switches now)

        for k in added:
            del os.environ[k]
    quiet_mjx_import()


#: What ``import mujoco.mjx`` prints where the optional NVIDIA Warp backend is not installed
#: (brax_safe runs MJX's JAX backend and never uses it).
WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def quiet_mjx_import() -> None:
    """Imports ``mujoco.mjx`` without its two lines about the optional Warp backend; any
    other line it prints is printed."""
    import contextlib
    import io
    import sys

    if "mujoco.mjx" in sys.modules:
        return
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        import mujoco.mjx  # noqa: F401
    for line in out.getvalue().splitlines():
        if not line.startswith(WARP_LINES):
            print(line)


def setup() -> None:
    """A run's set-up once jax is there: the compat mends and the compile clock; a second
    call does nothing."""
    global _DONE
    if _DONE:
        return
    from brax_safe import brax_adapter, timing

    brax_adapter.patch()
    timing.CLOCK.listen()
    _DONE = True


def since_start() -> float:
    """Seconds since the run started, rounded (the timeline's clock)."""
    return round(time.time() - START, 2)


#: The set-up's steps, each at its end on the timeline's clock (:func:`mark`): where the
#: seconds before the shield stage go (summary.json's ``timeline.setup_parts``).
MARKS: dict[str, float] = {}


def mark(name: str) -> None:
    """Notes that the set-up step ``name`` ended now (``imports`` starts them again)."""
    if name == "imports":
        MARKS.clear()
    MARKS[name] = since_start()


def setup_parts(setup_done: float) -> dict | None:
    """The set-up's seconds by step, the run folder's last (up to ``setup_done``), and the
    marks taken out; None where the entry point marked no ``imports`` (a library call)."""
    if "imports" not in MARKS:
        return None
    out, before = {}, 0.0
    for name, at in MARKS.items():
        out[f"{name}_s"], before = round(at - before, 2), at
    out["run_folder_s"] = round(setup_done - before, 2)
    MARKS.clear()
    return out
