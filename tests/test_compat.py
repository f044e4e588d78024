"""brax 0.14.2's PPO runs on jax >= 0.10 thanks to brax_safe._compat.

The tiny ``ppo.train`` run on the env lives in ``tests/test_multidevice.py`` (two
devices, where the patch's layout matters most); this file pins the patch.
"""

import subprocess
import sys

import jax
import numpy as np

import brax_safe  # noqa: F401  (applies the patch)
import envs  # noqa: F401


def test_patch_is_in_place_and_replicates_per_device():
    assert hasattr(jax, "device_put_replicated")
    tree = {"w": np.arange(6.0).reshape(2, 3), "b": np.float32(1.5)}
    out = jax.device_put_replicated(tree, jax.local_devices()[:1])
    assert out["w"].shape == (1, 2, 3) and out["b"].shape == (1,)
    np.testing.assert_array_equal(np.asarray(out["w"][0]), tree["w"])


def test_without_the_patch_brax_ppo_cannot_start_on_this_jax():
    """Pins why the shim exists: where jax lacks the function, brax fails."""
    if jax.__version_info__ < (0, 10):
        return  # an older jax that still has it: nothing to prove
    code = (
        "import jax, brax.training.pmap as p\n"
        "try:\n    p.bcast_local_devices(1)\nexcept AttributeError as e:\n"
        "    print('AttributeError', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "AttributeError" in out.stdout and "device_put_replicated" in out.stdout
