"""Run with XLA_FLAGS=--xla_force_host_platform_device_count=2: the in-loop iteration on 2 devices.

Prints one JSON line: the loop arrays' global shapes and shardings, per-device
buffer fill, whether the two devices' envs differ, and the losses.
"""

import json

import jax
import numpy as np

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, data_mesh, make_optimizer, make_update_fn, replicate
from mfjax.train.driving import DrivingWorld


def main() -> None:
  config = get_config("tiny", overrides=["rollout.num_envs=4", "rollout.replay_capacity=16"])
  mesh = data_mesh(2)
  model = MaskFuser(config)
  optimizer = make_optimizer(config.optimizer, config.train.steps)
  state = create_train_state(model, optimizer, random_batch(jax.random.key(0), config, 1)[0], 0)
  world = DrivingWorld(config)
  loop = world.init_loop(replicate(state, mesh), mesh, seed=0)
  iteration = world.parallel_iteration(make_update_fn(model, optimizer, "imitation", axis_name="data"), mesh, loop)
  losses = []
  for _ in range(3):
    loop, metrics = iteration(loop)
    losses.append(float(metrics["total"]))
  image = loop.buffer.data[0].image
  positions = np.asarray(loop.env_state.pipeline_state.ego.position)  # [2 devices, 2 envs, 2]
  out = {
      "devices": jax.device_count(),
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
  }
  print(json.dumps(out))


if __name__ == "__main__":
  main()
