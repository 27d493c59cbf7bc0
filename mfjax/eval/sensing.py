"""The agent's sensors in closed loop: per-route weather, and per-route damage at a traced ratio.

`make_route_sensor_fn(sensors, world_config)` returns
fn(world, towns, conditions) -> observation dict of one env: the
observation of `mfjax.sensors.make_sensor_fn` ('pixels/camera', 'lidar/bev',
'lidar/points', 'lidar/valid', 'speed', 'target_point', 'command'), without
labels or damage (the agent applies it), with the weather x daylight preset
an argument, [] int32 in [0, 36), so every route of a batch has the
suite-given one.

`route_damage(keys, inputs, ratios, damage, config)` applies one
`mfjax.sensors.damage` mode (static: one per evaluation) in episode mode
(each route's key is fixed for the route) at each route's traced ratio, so
one compiled loop serves every mask ratio; the masks equal those of a static
ratio (tests/eval/test_agents.py). For 'token' it also returns each route's
visible-token mask, laid out as the model masks its tokens in training (one
joint sequence for a shared ViT, each modality on its own for separate
encoders; `token_segments`). `damage_patches` is the 'patch' mode of one frame.
"""

from __future__ import annotations

import jax

from mfjax.configs import Config
from mfjax.sensors.damage import (TOKEN_MODES, TOKEN_SALT, check_damage, damage_inputs, mask_patches, token_keep,
                                  token_segments)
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
  """Episode-mode 'patch' damage of one frame: `mfjax.sensors.mask_patches(..., mode='episode')`.

  rng: [2] uint32, the route's damage key (fixed for the episode); ratio: []
  fraction of patches blanked (may be traced). Returns (image, lidar_bev,
  image_mask [H / p, W / p] bool, bev_mask [S / p, S / p] bool).
  """
  return mask_patches(rng, image, lidar_bev, ratio, patch_px, mode="episode")


def route_damage(keys: jax.Array, inputs, ratios: jax.Array, damage: str, config: Config):
  """Episode-mode damage of a batch of routes.

  Args:
    keys: [B] route damage keys; inputs: undamaged `SensorInput` [B, ...];
    ratios: [B] float32 (traced); damage: a mode of `DAMAGE_MODES` (static);
    config: the model's config (patch size, LiDAR grid, token layout).

  Returns:
    (SensorInput as the encoder may see it, image_mask [B, H / p, W / p],
    bev_mask [B, S / p, S / p], token_keep [B, N] bool or None).
  """
  check_damage(damage)
  damaged, image_mask, bev_mask = damage_inputs(keys, inputs, ratios, config.model.token_px, config.lidar, damage,
                                                mode="episode")
  keep = None
  if damage in TOKEN_MODES:
    segments = token_segments(config)
    keep = jax.vmap(lambda k, r: token_keep(jax.random.fold_in(k, TOKEN_SALT), r, segments))(keys, ratios)  # [B, N]
  return damaged, image_mask, bev_mask, keep
