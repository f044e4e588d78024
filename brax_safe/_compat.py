"""Compatibility between brax 0.14.2 and jax >= 0.10. Import before training.

brax 0.14.2's ``ppo.train`` (and ``brax.training.pmap.bcast_local_devices``)
replicate the training state with ``jax.device_put_replicated``, which jax
removed in 0.10. On Python 3.11 pip resolves jax 0.10.x, and the GPU image has
jax 0.11.2, so an unpatched ``ppo.train`` fails with ``AttributeError``.

:func:`patch` (called by ``brax_safe.runtime.setup`` and by ``appo.train``, never on
import) puts back a ``jax.device_put_replicated`` with the old contract: each leaf gets a
new leading axis of size ``len(devices)`` and is laid out one slice per device, which is
what ``jax.pmap`` expects of its inputs. It does nothing where jax still has the function.
``tests/test_compat.py`` runs a tiny ``ppo.train`` that fails without it.

Remove this module once brax releases a version that no longer calls it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

PATCHED = False
PMAP_AXIS = "i"  # brax.training.agents.ppo.train._PMAP_AXIS_NAME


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
    """Applies both mends where this jax needs them (idempotent); True if
    ``jax.device_put_replicated`` was put back."""
    global PATCHED
    _patch_manual_axes()
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated
        PATCHED = True
    return PATCHED
