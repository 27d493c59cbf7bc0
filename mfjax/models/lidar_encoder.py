"""LiDAR point cloud -> BEV input of the LiDAR branch.

Two encoders over the same BEV grid (`mfjax.geometry.bev`: LiDAR frame, x
forward, y left, metres; row 0 farthest, column 0 leftmost; a point lies in
cell (floor(row), floor(col)) of `metres_to_cells`):

  * `mfjax.encodings.bev_histogram`: TransFuser's fixed 2-channel
    height-split histogram (the sensors render it too);
  * `PointPillars`: a learned pillar net (Lang et al. 2019) whose pillars are
    the grid's cells, plus one occupancy channel.

`LidarEncoder` picks one by `config.lidar.encoder`. Points are [..., P, 4]:
x, y, z in metres in the LiDAR frame (the sensor is lidar.position[2] m above
the ground) and intensity; `valid` [..., P] is False for padding points.
"""

from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.configs import Config, LidarConfig
from mfjax.encodings.histogram import bev_histogram, point_cells
from mfjax.geometry.bev import cell_size_m

Dtype = Any


class PointPillars(nn.Module):
  """Learned pillar features on the BEV grid (PointPillars, without batch norm).

  Each grid cell is a pillar. Every point gets 9 features: x, y, z, intensity,
  its offset to the mean x, y, z of its pillar's points (3) and its offset to
  the pillar centre in x, y (2); all metres, LiDAR frame. A point MLP (Dense ->
  LayerNorm -> ReLU) maps them to `features` channels, a max over each
  pillar's points pools them (empty pillars are exactly 0), and one occupancy
  channel min(count, max_count) / max_count is appended. Invalid and
  out-of-grid points go to a dummy segment that is dropped, so the output is
  invariant to point order and to padding points.

  Input: points [B, P, 4], valid [B, P] bool.
  Output: [B, S, S, features + 1] in `dtype`, S = bev_size or lidar.bev_size.
  """

  lidar: LidarConfig = LidarConfig()  # grid extent, max count
  features: Optional[int] = None  # learned channels; None = lidar.pillar_features
  bev_size: Optional[int] = None  # cells per side; None = lidar.bev_size
  dtype: Dtype = jnp.float32  # compute dtype; params stay float32

  @nn.compact
  def __call__(self, points: jax.Array, valid: jax.Array) -> jax.Array:
    features = self.features or self.lidar.pillar_features
    size = self.bev_size or self.lidar.bev_size
    batch = points.shape[0]
    num_pillars = batch * size * size
    cell, keep = point_cells(points, valid, self.lidar, size)  # [B, P]
    points = jnp.where(keep[..., None], points, 0.0).astype(jnp.float32)  # [B, P, 4], no NaN from padding
    pillar = jnp.where(keep, jnp.arange(batch)[:, None] * size * size + cell, num_pillars)  # [B, P]
    pillar = pillar.reshape(-1)  # [B*P]; num_pillars is the dummy segment
    flat = points.reshape(-1, 4)  # [B*P, 4]
    count = jax.ops.segment_sum(keep.reshape(-1).astype(jnp.float32), pillar, num_pillars + 1)  # [B*S*S + 1]
    xyz_sum = jax.ops.segment_sum(flat[:, :3], pillar, num_pillars + 1)  # [B*S*S + 1, 3]
    xyz_mean = xyz_sum / jnp.maximum(count, 1.0)[:, None]  # [B*S*S + 1, 3]
    res = cell_size_m(self.lidar, size)
    row, col = cell.reshape(-1) // size, cell.reshape(-1) % size  # [B*P]
    center_x = self.lidar.range_m - (row + 0.5) * res  # [B*P] m
    center_y = 0.5 * self.lidar.range_m - (col + 0.5) * res  # [B*P] m
    center = jnp.stack([center_x, center_y], axis=-1)  # [B*P, 2]
    point_features = jnp.concatenate([flat, flat[:, :3] - xyz_mean[pillar], flat[:, :2] - center], axis=-1)  # [B*P, 9]
    point_features = jnp.where(keep.reshape(-1, 1), point_features, 0.0)  # [B*P, 9]
    h = nn.Dense(features, dtype=self.dtype, param_dtype=jnp.float32, name="dense")(point_features)  # [B*P, F]
    h = nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32, name="norm")(h)  # [B*P, F]
    h = nn.relu(h)  # [B*P, F]
    pooled = jax.ops.segment_max(h, pillar, num_pillars + 1)  # [B*S*S + 1, F], -inf where empty
    occupied = count[:num_pillars, None] > 0  # [B*S*S, 1]
    pooled = jnp.where(occupied, pooled[:num_pillars], 0.0)  # [B*S*S, F]
    max_count = float(self.lidar.histogram_max_count)
    occupancy = jnp.minimum(count[:num_pillars, None], max_count) / max_count  # [B*S*S, 1]
    grid = jnp.concatenate([pooled, occupancy.astype(pooled.dtype)], axis=-1)  # [B*S*S, F + 1]
    return grid.reshape(batch, size, size, features + 1).astype(self.dtype)  # [B, S, S, F + 1]


class LidarEncoder(nn.Module):
  """The LiDAR branch's input, by `config.lidar.encoder`.

  'histogram': returns `lidar_bev` [B, S, S, 2] as it is (computed from the
  points with `bev_histogram` when it is None); 'pillars': runs `PointPillars`
  on `points` [B, P, 4] and `valid` [B, P].

  Returns:
    [B, S, S, config.lidar.input_channels], S = config.lidar.bev_size.
  """

  config: Config

  @nn.compact
  def __call__(
      self,
      lidar_bev: Optional[jax.Array] = None,
      points: Optional[jax.Array] = None,
      valid: Optional[jax.Array] = None,
  ) -> jax.Array:
    lidar = self.config.lidar
    dtype = jnp.dtype(self.config.model.dtype)
    if points is not None and valid is None:
      valid = jnp.ones(points.shape[:-1], bool)  # [B, P]
    if lidar.encoder == "histogram":
      if lidar_bev is None:
        if points is None:
          raise ValueError("LidarEncoder('histogram') needs lidar_bev or points")
        lidar_bev = bev_histogram(points, valid, lidar)  # [B, S, S, 2]
      expected = (lidar.bev_size, lidar.bev_size, lidar.input_channels)
      if lidar_bev.shape[-3:] != expected:
        raise ValueError(f"lidar_bev has shape {lidar_bev.shape}, expected [B, {', '.join(map(str, expected))}]")
      return lidar_bev.astype(dtype)  # [B, S, S, 2]
    if points is None:
      raise ValueError("LidarEncoder('pillars') needs points")
    return PointPillars(lidar=lidar, dtype=dtype, name="pillars")(points, valid)  # [B, S, S, F + 1]
