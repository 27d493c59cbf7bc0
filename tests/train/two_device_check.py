"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2: 1-device vs 2-device updates, and the in-loop iteration on 2.

`python two_device_check.py STAGE STEPS STATE` prints one JSON line with
two parts. STATE is a msgpack file of the tiny preset's initial parameters
and rng (`{"params", "rng"}`, written by `tests/train/test_parallel.py` from
`tests/conftest.py::tiny_state`), so this process compiles no initialiser.

* "update": per mode (shard_map, pmap), the loss curve and the max |param
  difference| to the single-device reference after the same STEPS steps of
  STAGE on the same global batch. Plain SGD is used so that parameter
  differences are gradient differences (AdamW's first steps are nearly
  sign(g) and would magnify rounding of near-zero gradients); the optimizer
  is elementwise after the pmean anyway.
* "in_loop": three iterations of the tiny preset's in-loop training on 2
  devices, no warm-up, with the shard_map update above (its compiled
  program reused): the loop arrays' global shapes and shardings, per-device
  buffer fill, whether the two devices' envs differ, the losses, and the
  compiles of each program.
"""

import json
import os
import sys

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mfjax.configs import get_config
from mfjax.synthetic import random_batch
from mfjax.train import data_mesh, make_update_fn, parallel_update, replicate, shard_batch
from mfjax.train.driving import DrivingWorld
from mfjax.train.state import TrainState, config_initialiser


def _max_abs(pairs) -> float:
  return max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in pairs)


def update_check(model, state0, stage: str, steps: int) -> tuple[dict, dict]:
  """(the "update" part, the 2-device step functions by mode)."""
  config = model.config
  inputs, labels = random_batch(jax.random.key(0), config, config.train.batch_size)
  inputs = inputs.for_encoder(config.lidar.encoder)  # as the in-loop frames: one update program for both checks
  reference_update = jax.jit(make_update_fn(model, optax.sgd(0.05), stage))
  ids = np.arange(config.train.batch_size, dtype=np.int32)
  state, losses = state0, []
  for _ in range(steps):
    state, metrics = reference_update(state, inputs, labels, ids)
    losses.append(float(metrics["total"]))
  reference = state.params
  out, steps_2 = {"reference": losses}, {}
  # One jitted per-device update for both modes: pmap and shard_map call it with the same per-device shapes, so it
  # is traced once (jit's trace cache), not once per mode.
  update = jax.jit(make_update_fn(model, optax.sgd(0.05), stage, axis_name="data"))
  for mode, devices in (("shard_map", 2), ("pmap", 2)):
    mesh = data_mesh(devices)
    step = parallel_update(update, mesh, mode)
    steps_2[mode] = step
    state = replicate(state0, mesh)  # as the step returns it: one compile (pmap compiles again for a 1-device state)
    batch_in, batch_labels = (shard_batch(inputs, mesh), shard_batch(labels, mesh)) if mode == "shard_map" else (inputs, labels)
    curve = []
    for _ in range(steps):
      state, metrics = step(state, batch_in, batch_labels)
      curve.append(float(metrics["total"]))
    leaves = [jax.tree.leaves(t) for t in (state.params, reference, state0.params)]
    out[f"{mode}_{devices}"] = {"losses": curve, "max_param_diff": _max_abs(zip(leaves[0], leaves[1])),
                                "max_param_change": _max_abs(zip(leaves[1], leaves[2]))}
  return out, steps_2


def in_loop_check(model, state, step) -> dict:
  mesh = data_mesh(2)
  world = DrivingWorld(model.config)
  loop = world.init_loop(replicate(state, mesh), mesh, seed=0)
  programs = world.loop_programs(step, mesh, loop)
  losses = []
  for _ in range(3):
    loop, metrics = programs(loop)
    losses.append(float(metrics["total"]))
  image = loop.buffer.data[0].image
  positions = np.asarray(loop.env_state.pipeline_state.ego.position)  # [2 devices, envs per device, 2]
  return {
      "image_shape": list(image.shape),
      "image_sharding_devices": len(image.sharding.device_set),
      "image_shard_shape": list(image.addressable_shards[0].data.shape),
      "buffer_size": np.asarray(loop.buffer.size).tolist(),
      "buffer_size_metric": float(metrics["buffer_size"]),
      "envs_differ": bool(np.abs(positions[0] - positions[1]).max() > 1e-3),
      "params_replicated": all(len(x.sharding.device_set) == 2 and x.sharding.is_fully_replicated
                               for x in jax.tree.leaves(loop.train.params)),
      "steps": int(loop.train.step),
      "losses": losses,
      "cache_sizes": programs.cache_sizes(),
  }


def main(stage: str, steps: int, state_file: str) -> None:
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  from gc_setting import tune_collector

  tune_collector()  # as the suite's processes (tests/gc_setting.py)
  model = config_initialiser(get_config("tiny"))[0]  # the model run_training builds (program config)
  with open(state_file, "rb") as f:
    saved = flax.serialization.msgpack_restore(f.read())
  params, rng = jax.tree.map(jnp.asarray, saved["params"]), jnp.asarray(saved["rng"])
  sgd_state = TrainState(params=params, opt_state=optax.sgd(0.05).init(params), step=jnp.zeros((), jnp.int32), rng=rng)
  update, steps_2 = update_check(model, sgd_state, stage, steps)
  print(json.dumps({"devices": jax.device_count(), "update": update,
                    "in_loop": in_loop_check(model, sgd_state, steps_2["shard_map"])}))


if __name__ == "__main__":
  main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
