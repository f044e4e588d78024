"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX."""

import os as _os
import time as _time

#: When this process imported brax-safe: the origin of summary.json's timeline.
START = _time.time()

# Compile once, run many: arrays a program closes over (the VAE's weights, the belief and
# distance fields) become arguments of the compiled program instead of constants inside
# it, so a second run with another seed finds every program in the persistent compilation
# cache. jax's own switch for this (docs.jax.dev, internals/constants); it is read when jax
# is imported, so it is set here, before, unless the user set it. Arrays of any size are
# hoisted (jax embeds those up to 32 bytes: the shield's two-float normalisation).
# brax_safe._compat mends what the switch breaks in jax 0.10's pmap.
# One device only: on several, jax 0.10 refuses a hoisted constant that lives on one of
# them ("incompatible devices"; tests/test_multidevice.py), so there jax's default stays.


def _visible_devices() -> int:
    """How many devices jax will see, guessed before it starts: the GPUs that
    CUDA_VISIBLE_DEVICES or the NVIDIA driver lists, else XLA's forced host devices."""
    import re
    import sys

    argv = " ".join(sys.argv[1:])
    if re.search(r"--num_devices[ =]1(\s|$)", argv):
        return 1
    visible = _os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None and _os.environ.get("JAX_PLATFORMS", "") != "cpu":
        return len([d for d in visible.split(",") if d.strip()])
    gpus = "/proc/driver/nvidia/gpus"
    if _os.path.isdir(gpus) and _os.environ.get("JAX_PLATFORMS", "") != "cpu":
        return len(_os.listdir(gpus))
    m = re.search(r"xla_force_host_platform_device_count=(\d+)", _os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else 1


_HOIST = {"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": "True", "JAX_EMBEDDED_CONSTANTS_MAX_BYTES": "0"}
_set = [k for k in _HOIST if k not in _os.environ] if _visible_devices() <= 1 else []
_os.environ.update({k: _HOIST[k] for k in _set})
import jax as _jax  # noqa: E402, F401  (reads the switches now)

for _k in _set:  # a process this one starts makes its own choice
    del _os.environ[_k]

from brax_safe import _compat  # noqa: E402, F401, I001  (patches jax for brax's trainers)
from brax_safe import timing  # noqa: E402, F401  (listens to jax's compilations from here on)

__version__ = "0.1.0"
