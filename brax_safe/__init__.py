"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX.

Importing it changes nothing in jax or the environment: ``brax_safe.runtime.setup``, which
``train.py`` calls first, sets what a run needs.
"""

__version__ = "0.1.0"
