"""The agent's sensors in closed loop: per-route weather and per-route sensor damage at a traced ratio.

`make_route_sensor_fn(sensors, world_config)` returns
fn(world, towns, conditions) -> observation dict of one env: the
observation of `mfjax.sensors.make_sensor_fn` ('pixels/camera', 'lidar/bev',
'lidar/points', 'lidar/valid', 'speed', 'target_point', 'command'), without
labels or damage (the agent applies it), with the weather x daylight preset
an argument, [] int32 in [0, 36), so every route of a batch has the
suite-given one.

`damage_patches(rng, image, lidar_bev, ratio, patch_px)` is
`mfjax.sensors.damage.mask_patches(..., mode='episode')`, called with a
traced ratio so that one compiled loop serves every mask ratio (the masks
equal those of a static ratio: tests/eval/test_agents.py).
"""

from __future__ import annotations

import jax

from mfjax.sensors.damage import mask_patches
from mfjax.sensors.observe import SensorConfig, make_sensor_fn


def make_route_sensor_fn(sensors: SensorConfig, world_config):
  """(world, towns, conditions [] int32) -> observation dict of one env (keys in the module docstring)."""
  if sensors.damage_ratio > 0.0:
    raise ValueError("closed-loop sensors render undamaged frames; the agent applies the damage (damage_ratio must be 0)")
  sensor_fn = make_sensor_fn(sensors, world_config)

  def route_sensor_fn(world, towns, conditions: jax.Array) -> dict:
    obs, _ = sensor_fn(world, towns, conditions)  # the labels are never used, so XLA drops their work
    return obs

  return route_sensor_fn


def damage_patches(rng: jax.Array, image: jax.Array, lidar_bev: jax.Array, ratio: jax.Array, patch_px: int):
  """Episode-mode sensor damage of one frame: `mfjax.sensors.mask_patches(..., mode='episode')`.

  rng: [2] uint32, the route's damage key (fixed for the episode); ratio: []
  fraction of patches blanked (may be traced). Returns (image, lidar_bev,
  image_mask [H / p, W / p] bool, bev_mask [S / p, S / p] bool).
  """
  return mask_patches(rng, image, lidar_bev, ratio, patch_px, mode="episode")
