"""Every tie to Brax's and jax's internals, in one place, checked on entry.

brax-safe trains with Brax's own ``ppo.train``, unforked, and reaches into it at five
seams; each is here and nowhere else:

- **The shim**: brax 0.14.2's ``ppo.train`` replicates its state with
  ``jax.device_put_replicated``, which jax removed in 0.10; :func:`patch` puts back one
  with the old contract (a leading device axis, one slice per device).
- **The jax fix**: jax 0.10's ``mlir.add_manual_axes`` reads ``sharding.mesh`` before it
  checks there is one, which fails on the hoisted constants ``brax_safe.runtime`` asks for
  (:func:`patch` mends it).
- **The loss swap**: Brax looks its PPO loss up as the module attribute
  ``losses.compute_ppo_loss`` each time it builds a training step;
  :func:`swapped_ppo_loss` replaces it for one ``ppo.train`` call
  (``brax_safe.episode_sums`` adds its sums there).
- **The carried env state**: :func:`carried_env_state` reads ``env_state`` from
  ``ppo.train``'s own frame inside one of its callbacks (between two epochs).
- **The axis name**: :data:`PMAP_AXIS` is Brax's ``_PMAP_AXIS_NAME``, read, not copied.

:func:`check` (run by :func:`patch`, so before any training) refuses, in one line, a
Brax other than :data:`BRAX_VERSION` or one in which a name these seams use has moved.
``tests/test_compat.py`` holds the contract tests. Remove a seam once Brax offers it.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import train as ppo_train
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from brax_safe.config import ConfigError

#: The brax release every seam was written for and checked on.
BRAX_VERSION = "0.14.2"
#: Brax PPO's pmap axis name (``brax.training.agents.ppo.train._PMAP_AXIS_NAME``).
PMAP_AXIS = getattr(ppo_train, "_PMAP_AXIS_NAME", None)
PATCHED = False


def check(installed: str | None = None) -> None:
    """Refuses (ConfigError, one line) a brax other than :data:`BRAX_VERSION`, or one that
    lacks a name a seam relies on."""
    installed = installed or metadata.version("brax")
    if installed != BRAX_VERSION:
        raise ConfigError(f"brax {installed} is installed, but brax_safe's seams into Brax's "
                          f"PPO (brax_safe.brax_adapter) were written for brax {BRAX_VERSION}: "
                          f"pip install brax=={BRAX_VERSION}")
    for owner, name in ((ppo_train, "_PMAP_AXIS_NAME"), (ppo_train, "train"),
                        (ppo_losses, "compute_ppo_loss")):
        if not hasattr(owner, name):
            raise ConfigError(f"brax {installed}: {owner.__name__}.{name} is gone, which "
                              "brax_safe.brax_adapter relies on")
    if "env_state" not in ppo_train.train.__code__.co_varnames:
        raise ConfigError(f"brax {installed}: ppo.train no longer names its carried state "
                          "env_state, which brax_safe.brax_adapter.carried_env_state reads")




def _device_put_replicated(x, devices):
    """Stacks ``len(devices)`` copies of every leaf of ``x``, one per device.

    The copies are laid out as Brax's ``jax.pmap(..., axis_name="i")`` lays out its
    outputs (a mesh axis named ``"i"``), and Python scalars become arrays of a fixed dtype
    (not weakly typed), as they come out of a training step. Otherwise the step-0 state and
    a trained state differ in type, and every program that takes both (Brax's evaluation,
    the training epoch) compiles twice: on a CPU that was about 25 s per run.
    """
    devices = list(devices)
    if not devices:
        raise ValueError("device_put_replicated needs at least one device")
    sharding = NamedSharding(Mesh(np.array(devices), (PMAP_AXIS,)), PartitionSpec(PMAP_AXIS))

    def put(leaf):
        leaf = jnp.asarray(leaf)
        leaf = jnp.asarray(leaf, dtype=leaf.dtype)  # a weakly typed scalar gets its dtype
        stacked = jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape)
        return jax.device_put(stacked, sharding)

    return jax.tree_util.tree_map(put, x)


def _patch_manual_axes() -> bool:
    """jax 0.10's ``mlir.add_manual_axes`` reads ``sharding.mesh`` before it checks that
    the sharding has one. With hoisted constants (``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS``,
    set by brax_safe.runtime.setup) a jitted call inside Brax's pmapped epoch gets a constant
    on one device (``SingleDeviceSharding``, no mesh) and lowering fails with
    AttributeError. The wrapper sends such a sharding down the function's own general
    branch (the op sharding read against the pmap's mesh)."""
    try:
        from jax._src import sharding_impls
        from jax._src.interpreters import mlir
        from jax._src.mesh import AxisType
    except ImportError:
        return False
    original = getattr(mlir, "add_manual_axes", None)
    if original is None or getattr(original, "_brax_safe", False):
        return False

    def add_manual_axes(axis_ctx, sharding, ndim):
        if hasattr(sharding, "mesh"):
            return original(axis_ctx, sharding, ndim)
        mesh = axis_ctx.mesh.abstract_mesh
        spec = sharding_impls.parse_flatten_op_sharding(
            sharding._to_xla_hlo_sharding(ndim), mesh)[0]
        out_mesh = mesh.update_axis_types({a: AxisType.Manual for a in axis_ctx.manual_axes})
        return sharding_impls.NamedSharding(out_mesh, spec, memory_kind=sharding.memory_kind)

    add_manual_axes._brax_safe = True
    mlir.add_manual_axes = add_manual_axes
    return True


def patch() -> bool:
    """Checks the seams (:func:`check`) and applies both mends where this jax needs them
    (idempotent); True if ``jax.device_put_replicated`` was put back."""
    global PATCHED
    check()
    _patch_manual_axes()
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated
        PATCHED = True
    return PATCHED


@contextmanager
def swapped_ppo_loss(wrap):
    """Brax's PPO loss replaced by ``wrap(base)`` for the ``with`` block (one ``ppo.train``
    call): Brax reads ``losses.compute_ppo_loss`` each time it builds a training step."""
    check()
    base = ppo_losses.compute_ppo_loss
    ppo_losses.compute_ppo_loss = wrap(base)
    try:
        yield
    finally:
        ppo_losses.compute_ppo_loss = base


def carried_env_state():
    """The env state Brax's ``ppo.train`` carries from epoch to epoch, read from its frame
    (inside one of its callbacks: between two epochs, before the next one takes it)."""
    frame = sys._getframe(1)
    while frame is not None and frame.f_code is not ppo_train.train.__code__:
        frame = frame.f_back
    if frame is None or "env_state" not in frame.f_locals:
        raise RuntimeError("carried_env_state is called from inside brax's ppo.train only")
    return frame.f_locals["env_state"]
