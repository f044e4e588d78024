"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX.

Importing it changes nothing in jax or the environment: ``brax_safe.runtime.setup``, which
``train.py`` calls first, sets what a run needs. ``brax_safe.load_policy(run_dir)`` gives a
trained policy and its env (``brax_safe.policy``); ``brax_safe.gym.make(...)`` the maze in
Safety-Gymnasium's API (``brax_safe.gym``).
"""

__version__ = "0.1.0"


def __getattr__(name):  # the library's heavy modules load on first use, not on import
    if name == "load_policy":
        from brax_safe.policy import load_policy

        return load_policy
    if name in ("gym", "render"):
        import importlib

        return importlib.import_module(f"brax_safe.{name}")
    raise AttributeError(f"module 'brax_safe' has no attribute {name!r}")
