"""Compatibility between brax 0.14.2 and jax >= 0.10. Import before training.

brax 0.14.2's ``ppo.train`` (and ``brax.training.pmap.bcast_local_devices``)
replicate the training state with ``jax.device_put_replicated``, which jax
removed in 0.10. On Python 3.11 pip resolves jax 0.10.x, and the GPU image has
jax 0.11.2, so an unpatched ``ppo.train`` fails with ``AttributeError``.

This module puts back a ``jax.device_put_replicated`` with the old contract:
each leaf gets a new leading axis of size ``len(devices)`` and is laid out one
slice per device, which is what ``jax.pmap`` expects of its inputs. It does
nothing where jax still has the function. ``tests/test_compat.py`` runs a tiny
``ppo.train`` that fails without it.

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


if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = _device_put_replicated
    PATCHED = True
