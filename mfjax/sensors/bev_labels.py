"""BEV labels: the 3-class ground map and the vehicles' CenterNet targets on the ego-centred grid.

The grid is the model's (`mfjax.geometry.bev`): `size` = model.bev_label_size
cells per side over the LiDAR BEV extent, LiDAR frame (origin under the
LiDAR mount, x forward, y left), row 0 farthest, column 0 leftmost.

Map: each cell is sampled at n x n evenly spaced points of the town's 2 x 2
pooled ground raster (`scene.pool_ground`: a pooled cell is marking if any
of its 4 cells is; nearest pooled cell; n = ceil(cell / pooled cell), at
most `max_samples`). A cell is lane marking if any sample is marking
(markings are thinner than a cell and would otherwise vanish), else road if
at least half of the samples are road or marking, else other (sidewalk and
everything else). At the cpu preset (1 m cells, 0.5 m pooled cells) that is
2 x 2 samples; at paper (0.5 m cells) one.

Detection: the scene's vehicles (never the ego) as (x, y, length, width,
yaw) in the LiDAR frame, rendered by `mfjax.encodings.draw_centernet_targets`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import LidarConfig
from mfjax.encodings.centernet import CenterNetTargets, draw_centernet_targets
from mfjax.geometry.bev import cell_centers, cell_size_m
from mfjax.sensors.scene import (BEV_LANE_MARKING, BEV_OTHER, BEV_ROAD, GROUND_MARKING, GROUND_ROAD, MATERIAL_VEHICLE,
                                 GroundMap, Scene, ground_classes)


def bev_sample_points(lidar: LidarConfig, size: int, samples: int) -> np.ndarray:
  """[s, s, n*n, 2] sample points of every cell, m, vehicle frame (numpy, float32)."""
  x, y = cell_centers(lidar, size)  # [s, s] LiDAR frame
  res = cell_size_m(lidar, size)
  offsets = ((np.arange(samples) + 0.5) / samples - 0.5) * res  # [n]
  ox, oy = np.meshgrid(offsets, offsets, indexing="ij")
  px = x[..., None] + ox.reshape(-1)[None, None, :] + lidar.position[0]  # [s, s, n*n]
  py = y[..., None] + oy.reshape(-1)[None, None, :] + lidar.position[1]
  return np.stack([px, py], axis=-1).astype(np.float32)


def samples_per_cell(lidar: LidarConfig, size: int, resolution: float, max_samples: int = 4) -> int:
  return int(min(max(math.ceil(cell_size_m(lidar, size) / resolution - 1e-6), 1), max_samples))


def bev_semantic_map(scene: Scene, ground: GroundMap, lidar: LidarConfig, size: int, max_samples: int = 4) -> jax.Array:
  """The 3-class BEV map (other 0, road 1, lane marking 2) of one scene.

  Args:
    scene: gives the town and the ego's world pose; ground: the towns' rasters.
    lidar: grid extent; size: cells per side (model.bev_label_size).

  Returns:
    [size, size] int32.
  """
  n = samples_per_cell(lidar, size, 2.0 * ground.resolution, max_samples)
  points = jnp.asarray(bev_sample_points(lidar, size, n))  # [s, s, n*n, 2]
  classes = ground_classes(ground, scene, points, coarse=True)  # [s, s, n*n]
  marking = jnp.any(classes == GROUND_MARKING, axis=-1)  # [s, s]
  road = jnp.mean(((classes == GROUND_ROAD) | (classes == GROUND_MARKING)).astype(jnp.float32), axis=-1) >= 0.5
  return jnp.where(marking, BEV_LANE_MARKING, jnp.where(road, BEV_ROAD, BEV_OTHER)).astype(jnp.int32)


def vehicle_boxes(scene: Scene, lidar: LidarConfig) -> tuple[jax.Array, jax.Array]:
  """The scene's vehicles as CenterNet boxes: [V, 5] (x, y, length, width, yaw), LiDAR frame, and valid [V]."""
  v = scene.vehicles
  x = v.center[:, 0] - lidar.position[0]
  y = v.center[:, 1] - lidar.position[1]
  boxes = jnp.stack([x, y, 2.0 * v.half_extent[:, 0], 2.0 * v.half_extent[:, 1], v.yaw], axis=-1)  # [V, 5]
  return boxes, v.valid & (v.material == MATERIAL_VEHICLE)


def vehicle_targets(scene: Scene, lidar: LidarConfig, size: int, num_yaw_bins: int = 12) -> CenterNetTargets:
  """CenterNet targets of the scene's vehicles on the size x size grid (see module docstring)."""
  boxes, valid = vehicle_boxes(scene, lidar)
  return draw_centernet_targets(boxes, valid, lidar, size, num_yaw_bins)

