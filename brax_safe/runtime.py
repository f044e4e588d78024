"""What a run sets in jax before it starts: ``runtime.setup(num_devices)``, called by
``brax_safe.cli.main`` (and the tools that train). Importing ``brax_safe`` or ``envs``
changes nothing in jax or the environment; this does, once per process:

- **Compile once, run many.** Arrays a program closes over (the VAE's weights, the belief
  and distance fields, the online shield's starting state) become arguments of the
  compiled program instead of constants inside it, so a second run with another seed
  finds every program in the persistent compilation cache: jax's own switches
  ``jax_use_simplified_jaxpr_constants`` and ``jax_embedded_constants_max_bytes`` (0:
  arrays of any size are hoisted; jax embeds those up to 32 bytes by default), unless
  the user set them. One device only: on several, jax 0.10 refuses a hoisted constant
  that lives on one of them ("incompatible devices"; ``tests/test_multidevice.py``), so
  there jax's default stays.
- **brax 0.14.2 on jax >= 0.10** (``brax_safe._compat.patch``): ``jax.device_put_replicated``
  put back, and jax 0.10's pmap lowering mended for the hoisted constants.
- **Where the time goes** (``brax_safe.timing.CLOCK.listen``): jax's compilation events
  from here on, by stage.
"""

from __future__ import annotations

import os
import time

#: When the run started (``setup``'s first call, else this module's import): the origin
#: of summary.json's timeline.
START = time.time()
_DONE = False
HOIST = {"jax_use_simplified_jaxpr_constants": ("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", True),
         "jax_embedded_constants_max_bytes": ("JAX_EMBEDDED_CONSTANTS_MAX_BYTES", 0)}


def setup(num_devices: int | None = None) -> None:
    """Sets the run's jax switches (see the module docstring); a second call does nothing.

    Args:
      num_devices: the devices the run may use (``--num_devices``; None: all local ones).
    """
    global _DONE, START
    if _DONE:
        return
    import jax

    from brax_safe import _compat, timing

    START = time.time()
    _compat.patch()
    timing.CLOCK.listen()
    devices = jax.local_device_count() if num_devices is None else num_devices
    if devices <= 1:
        for name, (env_var, value) in HOIST.items():
            if env_var not in os.environ:  # the user's own choice wins
                jax.config.update(name, value)
    _DONE = True


def since_start() -> float:
    """Seconds since the run started, rounded (the timeline's clock)."""
    return round(time.time() - START, 2)
