"""Data parallelism: the same pure update under `jax.shard_map` or `jax.pmap`, and multi-host start-up.

The train state is replicated; the batch is split along its leading axis over
the 'data' mesh axis. Inside, the update reduces gradients and metrics with
`lax.pmean` over that axis (mfjax.train.step).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mfjax import compile_options

DATA_AXIS = "data"


def maybe_initialize_distributed() -> bool:
  """Calls `jax.distributed.initialize()` when launched on several hosts.

  Multi-host runs set JAX_COORDINATOR_ADDRESS (with JAX_NUM_PROCESSES and
  JAX_PROCESS_ID) or run under a cluster JAX detects (SLURM, ...). Returns
  whether it initialised. Call it before any other JAX call.
  """
  address = os.environ.get("JAX_COORDINATOR_ADDRESS")
  count = os.environ.get("JAX_NUM_PROCESSES")
  if not address and int(count or "1") <= 1:
    return False
  kwargs = {}
  if address:  # plain env vars: all three are needed (jax reads only the address itself)
    missing = [name for name in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if name not in os.environ]
    if missing:
      raise ValueError(f"JAX_COORDINATOR_ADDRESS is set but {' and '.join(missing)} is not")
    kwargs = dict(coordinator_address=address, num_processes=int(count), process_id=int(os.environ["JAX_PROCESS_ID"]))
  jax.distributed.initialize(**kwargs)  # without the address: a cluster jax detects (SLURM, ...)
  return True


def data_mesh(num_devices: Optional[int] = None) -> Mesh:
  """A 1-D mesh with axis 'data' over the first `num_devices` devices (default all)."""
  devices = jax.devices()
  num_devices = num_devices or len(devices)
  if num_devices > len(devices):
    raise ValueError(f"asked for {num_devices} devices, only {len(devices)} are visible")
  return Mesh(np.asarray(devices[:num_devices]), (DATA_AXIS,))


def check_divisible(batch_size: int, num_devices: int) -> int:
  """The per-device batch; the global batch must split evenly."""
  if batch_size % num_devices:
    raise ValueError(f"train.batch_size={batch_size} does not split over {num_devices} devices")
  return batch_size // num_devices


def shard_batch(tree: Any, mesh: Mesh) -> Any:
  """Places a host batch (leading axis = global batch) split over the 'data' axis."""
  sharding = NamedSharding(mesh, P(DATA_AXIS))
  return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """Places a pytree fully replicated on the mesh."""
  sharding = NamedSharding(mesh, P())
  return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def parallel_update(
    update: Callable, mesh: Mesh, mode: Literal["shard_map", "pmap"] = "shard_map"
) -> Callable[[Any, Any, Any], tuple[Any, dict]]:
  """Wraps `update(state, inputs, labels, sample_ids)` (written for axis 'data') for a device mesh.

  Returns `step(state, inputs, labels) -> (state, metrics)` taking global
  arrays: the state replicated (`replicate(state, mesh)`; in 'pmap' mode a
  state on one device compiles the step a second time on the next call,
  when the state comes back replicated), the batch with the global batch
  leading.
  The sample ids (global positions in the batch) are generated inside.

  'shard_map' jits `jax.shard_map` over the mesh, with mfjax's compile
  options (`mfjax.compile_options`); 'pmap' reshapes the batch to
  [devices, per_device, ...] and uses `jax.pmap` over the same devices
  (which takes no compile options: XLA's defaults).
  """
  num_devices = mesh.devices.size

  if mode == "shard_map":
    def sharded(state, inputs, labels, sample_ids):
      return update(state, inputs, labels, sample_ids)

    mapped = jax.shard_map(
        sharded, mesh=mesh, in_specs=(P(), P(DATA_AXIS), P(DATA_AXIS), P(DATA_AXIS)), out_specs=(P(), P()),
        check_vma=False,
    )

    def step(state, inputs, labels):
      batch = jax.tree.leaves(inputs)[0].shape[0]
      return mapped(state, inputs, labels, jnp.arange(batch, dtype=jnp.int32))

    return compile_options.jit(step)

  if mode == "pmap":
    pmapped = jax.pmap(update, axis_name=DATA_AXIS, devices=list(mesh.devices.flat), in_axes=(None, 0, 0, 0), out_axes=(None, None))

    def step(state, inputs, labels):
      batch = jax.tree.leaves(inputs)[0].shape[0]
      per_device = check_divisible(batch, num_devices)
      split = lambda x: x.reshape(num_devices, per_device, *x.shape[1:])
      ids = np.arange(batch, dtype=np.int32).reshape(num_devices, per_device)
      return pmapped(state, jax.tree.map(split, inputs), jax.tree.map(split, labels), ids)

    return step

  raise ValueError(f"mode must be 'shard_map' or 'pmap', got {mode!r}")
