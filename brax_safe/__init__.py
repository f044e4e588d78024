"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX."""

import time as _time

#: When this process imported brax-safe: the origin of summary.json's timeline.
START = _time.time()

from brax_safe import _compat  # noqa: E402, F401, I001  (patches jax for brax's trainers)
from brax_safe import timing  # noqa: E402, F401  (listens to jax's compilations from here on)

__version__ = "0.1.0"
