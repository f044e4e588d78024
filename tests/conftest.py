"""Test setup: one persistent JAX compilation cache for the whole run.

JIT compilation dominates on CPU (an MJX train step takes about a minute to
compile). The cache lets the CLI tests, which start ``train.py`` in
subprocesses, reuse what an earlier test compiled; ``BRAX_SAFE_TEST_CACHE``
points them at the same folder.
"""

import os
import pathlib

import jax
import pytest

_CACHE = pathlib.Path(
    os.environ.get("BRAX_SAFE_TEST_CACHE")
    or pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-cache"
)
_CACHE.mkdir(parents=True, exist_ok=True)
os.environ["BRAX_SAFE_TEST_CACHE"] = str(_CACHE)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def jax_cache_dir() -> pathlib.Path:
    return _CACHE


def pytest_collection_modifyitems(config, items):
    """Slow tests (measured training outcomes) run only with BRAX_SAFE_SLOW=1."""
    if os.environ.get("BRAX_SAFE_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: set BRAX_SAFE_SLOW=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
