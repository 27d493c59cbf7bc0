"""One process of a 2-process jax.distributed run on localhost (CPU), or the 1-process reference.

    python distributed_check.py reference             # prints the reference params after 2 steps
    JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=i python distributed_check.py worker

The update is AdamW on a least-squares model written for the 'data' axis like
mfjax.train.step (gradients and loss averaged with pmean), run through
mfjax.train.parallel (maybe_initialize_distributed, data_mesh, replicate,
shard_batch, parallel_update) so that every multi-host code path of the
training loop is exercised without compiling MaskFuser. Prints one JSON line.
"""

import json
import os
import sys

import numpy as np


def _update(axis_name):
  import jax
  import jax.numpy as jnp
  import optax

  optimizer = optax.adamw(0.1)

  def update(state, inputs, labels, sample_ids):
    def loss_fn(w):
      return jnp.mean((inputs @ w - labels) ** 2)  # this shard's mean; shards are equal-sized

    loss, grads = jax.value_and_grad(loss_fn)(state["w"])
    if axis_name is not None:  # as mfjax.train.step: gradients and metrics averaged over the axis
      loss, grads = jax.lax.pmean((loss, grads), axis_name)
    updates, opt = optimizer.update(grads, state["opt"], state["w"])
    return {"w": optax.apply_updates(state["w"], updates), "opt": opt}, {"total": loss, "ids": jnp.sum(sample_ids)}

  return optimizer, update


def _data():
  rng = np.random.default_rng(0)
  return rng.normal(size=(8, 3)).astype(np.float32), rng.normal(size=(8,)).astype(np.float32)


def main(role: str) -> None:
  if role == "worker":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
  import jax

  from mfjax.train.parallel import data_mesh, maybe_initialize_distributed, parallel_update, replicate, shard_batch

  started = maybe_initialize_distributed()
  inputs, labels = _data()
  optimizer, update = _update("data")
  w = np.zeros(3, np.float32)
  state = {"w": w, "opt": optimizer.init(w)}
  mesh = data_mesh()
  step = parallel_update(update, mesh)
  state = replicate(state, mesh)
  losses = []
  for _ in range(2):
    state, metrics = step(state, shard_batch(inputs, mesh), shard_batch(labels, mesh))
    losses.append(float(metrics["total"]))
  out = {"role": role, "distributed": started, "processes": jax.process_count(), "devices": jax.device_count(),
         "local_devices": jax.local_device_count(), "losses": losses,
         "w": np.asarray(jax.device_get(state["w"].addressable_data(0))).tolist()}
  print(json.dumps(out), flush=True)


if __name__ == "__main__":
  main(sys.argv[1])
