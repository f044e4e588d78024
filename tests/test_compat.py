"""The seams into Brax and jax (brax_safe.brax_adapter): brax 0.14.2's PPO runs on jax >=
0.10 with its shim, and contract tests that fail if a name the seams use moves upstream.

The tiny ``ppo.train`` run on the env lives in ``tests/test_multidevice.py`` (two
devices, where the patch's layout matters most); this file pins the patch.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import envs  # noqa: F401
from brax_safe import runtime

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_importing_brax_safe_and_envs_changes_nothing():
    """``import brax_safe, envs`` (and the library's modules) sets no environment variable,
    patches nothing in jax, changes none of its switches and listens to none of its events:
    only ``runtime.setup`` does, and then a run's switches are on."""
    code = r"""
import json, os, sys
import jax, jax._src.interpreters.mlir as mlir, jax._src.monitoring as mon
env0 = dict(os.environ)
def flags():
    return (jax.config.jax_use_simplified_jaxpr_constants,
            jax.config.jax_embedded_constants_max_bytes)
def listeners():
    return (len(mon._event_listeners), len(mon._event_duration_secs_listeners))
flags0, listeners0 = flags(), listeners()
had, manual0 = hasattr(jax, "device_put_replicated"), mlir.add_manual_axes
import brax_safe, envs
from brax_safe import appo, cli, pipeline, runs, layers, online_shield, evaluate
out = {"env": dict(os.environ) == env0, "flags": flags() == flags0,
       "listeners": listeners() == listeners0,
       "patched": hasattr(jax, "device_put_replicated") != had or
                  mlir.add_manual_axes is not manual0}
from brax_safe import runtime
runtime.setup()
out["after_setup"] = hasattr(jax, "device_put_replicated")
print(json.dumps(out))
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env=dict(env, JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["env"] and res["flags"] and res["listeners"] and not res["patched"], res
    assert res["after_setup"]
    # train.py's entry sets the hoisting switches before jax is imported, for its own
    # process only: jax hoists a closed-over array into an argument, and nothing is left
    # in the environment a child process would inherit.
    code = r"""
import json, os, sys
from brax_safe import runtime
runtime.before_jax([])
import jax, jax.numpy as jnp, numpy as np
c = np.array([1.5, 2.5], np.float32)
text = jax.jit(lambda x: x * jnp.asarray(c)).lower(jnp.ones(2)).as_text()
print(json.dumps({"hoisted": "jax.const = true" in text,
                  "env": [k for k in runtime.HOIST if k in os.environ]}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env=dict(env, JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res == {"hoisted": True, "env": []}, res


def test_patch_is_in_place_and_replicates_per_device():
    runtime.setup()
    assert hasattr(jax, "device_put_replicated")
    tree = {"w": np.arange(6.0).reshape(2, 3), "b": np.float32(1.5)}
    out = jax.device_put_replicated(tree, jax.local_devices()[:1])
    assert out["w"].shape == (1, 2, 3) and out["b"].shape == (1,)
    np.testing.assert_array_equal(np.asarray(out["w"][0]), tree["w"])


def test_without_the_patch_brax_ppo_cannot_start_on_this_jax():
    """Pins why the shim exists: where jax lacks the function, brax fails."""
    if jax.__version_info__ < (0, 10):
        pytest.skip("an older jax that still has device_put_replicated: nothing to prove")
    code = (
        "import jax, brax.training.pmap as p\n"
        "try:\n    p.bcast_local_devices(1)\nexcept AttributeError as e:\n"
        "    print('AttributeError', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "AttributeError" in out.stdout and "device_put_replicated" in out.stdout


def test_the_seams_contract_brax_still_has_every_name_they_use(monkeypatch):
    """brax_adapter.check passes on the installed Brax and refuses, in one line naming it,
    another release or one where a seam's name moved: the axis name, ppo.train and its
    carried env_state, the loss the sums wrap."""
    from brax.training.agents.ppo import losses as ppo_losses
    from brax.training.agents.ppo import train as ppo_train

    from brax_safe import brax_adapter
    from brax_safe.config import ConfigError

    brax_adapter.check()
    assert brax_adapter.PMAP_AXIS == ppo_train._PMAP_AXIS_NAME
    assert "env_state" in ppo_train.train.__code__.co_varnames
    with pytest.raises(ConfigError, match="written for brax 0.14.2"):
        brax_adapter.check("0.15.0")
    for owner, name in ((ppo_losses, "compute_ppo_loss"), (ppo_train, "_PMAP_AXIS_NAME")):
        with monkeypatch.context() as m:
            m.delattr(owner, name)
            with pytest.raises(ConfigError, match=f"{owner.__name__}.{name} is gone"):
                brax_adapter.check()


def test_only_the_adapter_reaches_into_frames_and_jax_internals():
    """``grep -rn "f_locals|_getframe|jax._src" brax_safe`` finds the adapter alone."""
    import re

    hits = []
    for folder, _, files in os.walk(os.path.join(ROOT, "brax_safe")):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                if re.search(r"f_locals|_getframe|jax\._src", open(path).read()):
                    hits.append(os.path.relpath(path, ROOT))
    assert hits == [os.path.join("brax_safe", "brax_adapter.py")]
