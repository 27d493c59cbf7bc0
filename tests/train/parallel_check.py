"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2: compares 1-device and 2-device updates.

Prints one JSON line: per mode, the loss curve and the max |param difference|
to the single-device reference after the same steps on the same global batch.
Plain SGD is used so that parameter differences are gradient differences
(AdamW's first steps are nearly sign(g) and would magnify rounding of
near-zero gradients); the optimizer is elementwise after the pmean anyway.
"""

import json
import sys

import jax
import numpy as np
import optax

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, data_mesh, make_update_fn, parallel_update, replicate, shard_batch


def main(stage: str, steps: int) -> None:
  config = get_config("tiny")
  model = MaskFuser(config)
  optimizer = optax.sgd(0.05)
  inputs, labels = random_batch(jax.random.key(0), config, config.train.batch_size)
  state0 = create_train_state(model, optimizer, inputs, seed=0)

  reference_update = jax.jit(make_update_fn(model, optimizer, stage))
  ids = np.arange(config.train.batch_size, dtype=np.int32)
  state, losses = state0, []
  for _ in range(steps):
    state, metrics = reference_update(state, inputs, labels, ids)
    losses.append(float(metrics["total"]))
  reference = state.params
  out = {"reference": losses, "devices": jax.device_count()}

  for mode, devices in (("shard_map", 2), ("pmap", 2)):
    mesh = data_mesh(devices)
    step = parallel_update(make_update_fn(model, optimizer, stage, axis_name="data"), mesh, mode)
    state = replicate(state0, mesh) if mode == "shard_map" else state0
    batch_in, batch_labels = (shard_batch(inputs, mesh), shard_batch(labels, mesh)) if mode == "shard_map" else (inputs, labels)
    curve = []
    for _ in range(steps):
      state, metrics = step(state, batch_in, batch_labels)
      curve.append(float(metrics["total"]))
    pairs = list(zip(jax.tree.leaves(state.params), jax.tree.leaves(reference), jax.tree.leaves(state0.params)))
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b, _ in pairs)
    moved = max(float(np.max(np.abs(np.asarray(b) - np.asarray(c)))) for _, b, c in pairs)
    out[f"{mode}_{devices}"] = {"losses": curve, "max_param_diff": diff, "max_param_change": moved}
  print(json.dumps(out))


if __name__ == "__main__":
  main(sys.argv[1], int(sys.argv[2]))
