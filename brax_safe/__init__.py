"""brax-safe: the paper's APPO (Augmented PPO with a VAE safety shield) on Brax + MJX.

Importing it changes nothing in jax or the environment: ``brax_safe.runtime.setup``, which
``train.py`` calls first, sets what a run needs. ``brax_safe.load_policy(run_dir)`` gives a
trained policy and its env (``brax_safe.policy``).
"""

__version__ = "0.1.0"


def __getattr__(name):  # the library's heavy modules load on first use, not on import
    if name == "load_policy":
        from brax_safe.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'brax_safe' has no attribute {name!r}")
