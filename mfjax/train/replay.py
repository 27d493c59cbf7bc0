"""A device-resident replay buffer: a fixed-size ring of frames that lives inside jit.

The buffer is a pytree whose leaves have a leading [capacity] axis. Rollouts
write N frames at a time (`replay_add`), overwriting the oldest once full;
gradient steps sample uniformly among the filled rows (`replay_sample`).
Everything has static shapes, so adding and sampling compile once and run
inside the same jitted train loop as the rollouts. Under data parallelism each
device holds its own buffer (shard the leading axis over 'data').
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class ReplayBuffer:
  """Ring buffer of frames."""

  data: Any  # pytree, every leaf [capacity, ...]
  insert: jax.Array  # [] int32, row the next frame goes to
  size: jax.Array  # [] int32, rows filled so far (<= capacity)

  @property
  def capacity(self) -> int:
    return jax.tree.leaves(self.data)[0].shape[0]


def replay_init(example: Any, capacity: int) -> ReplayBuffer:
  """An empty buffer for frames shaped like `example` (one frame, no batch axis)."""
  if capacity <= 0:
    raise ValueError(f"replay capacity must be > 0, got {capacity}")
  data = jax.tree.map(lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example)
  return ReplayBuffer(data=data, insert=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(buffer: ReplayBuffer, frames: Any) -> ReplayBuffer:
  """Writes N frames (leaves [N, ...]) at the insert position, wrapping around."""
  capacity = buffer.capacity
  n = jax.tree.leaves(frames)[0].shape[0]
  if n > capacity:
    raise ValueError(f"adding {n} frames to a buffer of capacity {capacity}")
  rows = (buffer.insert + jnp.arange(n, dtype=jnp.int32)) % capacity  # [N]
  data = jax.tree.map(lambda store, new: store.at[rows].set(new.astype(store.dtype)), buffer.data, frames)
  return ReplayBuffer(data=data, insert=(buffer.insert + n) % capacity, size=jnp.minimum(buffer.size + n, capacity))


def replay_sample(buffer: ReplayBuffer, rng: jax.Array, batch_size: int) -> Any:
  """`batch_size` frames drawn uniformly (with replacement) from the filled rows."""
  rows = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buffer.size, 1))  # [batch]
  return jax.tree.map(lambda store: store[rows], buffer.data)
