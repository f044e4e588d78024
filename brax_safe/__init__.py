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
_os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "True")
_os.environ.setdefault("JAX_EMBEDDED_CONSTANTS_MAX_BYTES", "0")

from brax_safe import _compat  # noqa: E402, F401, I001  (patches jax for brax's trainers)
from brax_safe import timing  # noqa: E402, F401  (listens to jax's compilations from here on)

__version__ = "0.1.0"
