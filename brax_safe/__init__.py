"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX."""

from brax_safe import _compat  # noqa: F401  (first: patches jax for brax's trainers)

__version__ = "0.1.0"
