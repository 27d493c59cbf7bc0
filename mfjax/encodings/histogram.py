"""TransFuser's LiDAR BEV histogram: points -> [S, S, 2] counts below and above a split height.

The grid is `mfjax.geometry.bev`'s: S = lidar.bev_size cells per side over
x in [0, R) ahead of the LiDAR mount and y in [-R/2, R/2) (R = lidar.range_m,
metres, LiDAR frame, x forward, y left); row 0 is the farthest row, column 0
the leftmost, and a point lies in cell (floor(row), floor(col)) of
`metres_to_cells`. The sensors render it from a scan and the network reads
it (or computes it from the points).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfjax.configs import LidarConfig
from mfjax.geometry.bev import metres_to_cells


def point_cells(points: jax.Array, valid: jax.Array, lidar: LidarConfig, size: int) -> tuple[jax.Array, jax.Array]:
  """Flat BEV cell of each point, and whether it counts.

  Args:
    points: [..., P, >=2] x, y in metres, LiDAR frame.
    valid: [..., P] bool.
    lidar: the grid's extent.
    size: cells per grid side.

  Returns:
    (cell, keep): cell [..., P] int32 = row * size + col, meaningful only
    where keep; keep [..., P] bool = valid and inside the grid (NaN points
    are dropped).
  """
  row, col = metres_to_cells(lidar, points[..., 0], points[..., 1], size, xp=jnp)  # [..., P] continuous
  row, col = jnp.floor(row), jnp.floor(col)  # [..., P]
  inside = (row >= 0) & (row < size) & (col >= 0) & (col < size)  # [..., P], False for NaN
  keep = valid.astype(bool) & inside  # [..., P]
  cell = jnp.where(keep, row * size + col, 0).astype(jnp.int32)  # [..., P]
  return cell, keep


def bev_histogram(points: jax.Array, valid: jax.Array, lidar: LidarConfig) -> jax.Array:
  """TransFuser's 2-channel LiDAR BEV histogram.

  Channel 0 counts points whose height above the ground (z + lidar.position[2])
  is <= lidar.histogram_split_height, channel 1 those above it. Counts are
  clipped at lidar.histogram_max_count and divided by it. Invalid points and
  points outside the grid are dropped. Jittable and vmappable.

  Args:
    points: [..., P, 4] x, y, z (m, LiDAR frame), intensity.
    valid: [..., P] bool.
    lidar: grid (bev_size, pixels_per_meter), mount height and split.

  Returns:
    [..., S, S, 2] float32 in [0, 1], S = lidar.bev_size.
  """
  size = lidar.bev_size
  batch_shape = points.shape[:-2]
  num_points = points.shape[-2]
  points = points.reshape((-1, num_points, points.shape[-1]))  # [N, P, 4]
  valid = jnp.broadcast_to(valid, batch_shape + (num_points,)).reshape((-1, num_points))  # [N, P]
  cell, keep = point_cells(points, valid, lidar, size)  # [N, P]
  height = points[..., 2] + lidar.position[2]  # [N, P] m above ground
  channel = (height > lidar.histogram_split_height).astype(jnp.int32)  # [N, P]
  dummy = size * size * 2  # dropped segment for points that do not count
  index = jnp.where(keep, cell * 2 + channel, dummy)  # [N, P]
  batch = jnp.arange(points.shape[0])[:, None]  # [N, 1]
  counts = jnp.zeros((points.shape[0], dummy + 1), jnp.float32)  # [N, S*S*2 + 1]
  counts = counts.at[batch, index].add(1.0)  # [N, S*S*2 + 1]
  counts = counts[:, :dummy].reshape(batch_shape + (size, size, 2))  # [..., S, S, 2]
  max_count = float(lidar.histogram_max_count)
  return jnp.minimum(counts, max_count) / max_count
