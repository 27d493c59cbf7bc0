"""Explicit polar-ray gathers between a camera polar map and the LiDAR BEV grid.

A polar map [B, R, W, C] has one row per depth bin along the camera rays and
one column per image column strip (see `mfjax.geometry.camera`). Depth bin r
covers ground range [min_range + r * dr, min_range + (r + 1) * dr), dr =
(max_range - min_range) / R, measured horizontally from the camera centre.

`polar_to_bev` resamples it into the BEV grid [B, S, S, C]: each BEV cell
centre has an azimuth and range as seen from the camera; these pick a
continuous (depth bin, column) location that is read with bilinear weights
from its 4 neighbours. Cells outside the stitched field of view or outside
[min_range, max_range) are exactly zero. `bev_to_polar` is the reverse
resampling (each polar cell reads the BEV grid at its ray point).

Both are written as explicit gathers: the geometry is resolved once, in numpy,
into a table of 4 flat indices and 4 weights per output cell
(`GatherTable`), and the JAX side is a `take` and a weighted sum, which is
differentiable with respect to the features and cheap on any backend.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import CameraConfig, LidarConfig
from mfjax.geometry import bev as bev_geometry
from mfjax.geometry import camera as camera_geometry


@dataclasses.dataclass(frozen=True)
class PolarGrid:
  """Static layout of one polar map."""

  num_bins: int  # R, depth bins along each ray
  num_columns: int  # W, image column strips
  min_range: float  # m, near edge of bin 0
  max_range: float  # m, far edge of bin R - 1

  @property
  def bin_size(self) -> float:
    """Metres of ground range per depth bin."""
    return (self.max_range - self.min_range) / self.num_bins

  def bin_centres(self) -> np.ndarray:
    """[R] ground range of each bin centre, m."""
    return self.min_range + (np.arange(self.num_bins) + 0.5) * self.bin_size


@dataclasses.dataclass(frozen=True)
class GatherTable:
  """4-neighbour bilinear gather: out[n] = sum_k weights[n, k] * source[indices[n, k]]."""

  indices: np.ndarray  # [N_out, 4] int32, flat row-major indices into the source grid
  weights: np.ndarray  # [N_out, 4] float32, 0 for every neighbour of an invalid cell


def _bilinear_table(rows: np.ndarray, cols: np.ndarray, valid: np.ndarray, num_rows: int, num_cols: int) -> GatherTable:
  """Table for sampling a [num_rows, num_cols] grid at continuous (rows, cols).

  Coordinates are in cell-centre units (cell i has its centre at i). They are
  clamped to the grid before interpolation, so a point between the last
  centre and the grid edge reads the edge cell; `valid` zeroes the rest.
  """
  rows = np.clip(rows.reshape(-1), 0.0, num_rows - 1)
  cols = np.clip(cols.reshape(-1), 0.0, num_cols - 1)
  valid = valid.reshape(-1).astype(np.float64)
  r0 = np.floor(rows).astype(np.int64)
  c0 = np.floor(cols).astype(np.int64)
  r1 = np.minimum(r0 + 1, num_rows - 1)
  c1 = np.minimum(c0 + 1, num_cols - 1)
  wr, wc = rows - r0, cols - c0
  indices = np.stack([r0 * num_cols + c0, r0 * num_cols + c1, r1 * num_cols + c0, r1 * num_cols + c1], axis=-1)
  weights = np.stack([(1 - wr) * (1 - wc), (1 - wr) * wc, wr * (1 - wc), wr * wc], axis=-1) * valid[:, None]
  indices = np.where(weights > 0, indices, 0)
  return GatherTable(indices.astype(np.int32), weights.astype(np.float32))


def _camera_offset(camera: CameraConfig, lidar: LidarConfig) -> tuple[float, float]:
  """Camera centre in the LiDAR frame (x, y), metres."""
  return camera.position[0] - lidar.position[0], camera.position[1] - lidar.position[1]


def bev_cell_polar_coordinates(
    camera: CameraConfig, lidar: LidarConfig, bev_size: int
) -> tuple[np.ndarray, np.ndarray]:
  """Azimuth (rad, + left) and ground range (m) from the camera of every BEV cell centre.

  Returns:
    (azimuth, range): each [bev_size, bev_size] float64.
  """
  x, y = bev_geometry.cell_centers(lidar, bev_size)  # [S, S] m, LiDAR frame
  cx, cy = _camera_offset(camera, lidar)
  dx, dy = x - cx, y - cy
  return np.arctan2(dy, dx), np.hypot(dx, dy)


@functools.lru_cache(maxsize=64)
def polar_to_bev_table(camera: CameraConfig, lidar: LidarConfig, grid: PolarGrid, bev_size: int) -> GatherTable:
  """Gather table from a [R, W] polar map to a [bev_size, bev_size] BEV grid."""
  azimuth, ground_range = bev_cell_polar_coordinates(camera, lidar, bev_size)
  column, inside = camera_geometry.azimuth_to_column(camera, azimuth, grid.num_columns)
  depth_bin = (ground_range - grid.min_range) / grid.bin_size - 0.5
  valid = inside & (ground_range >= grid.min_range) & (ground_range < grid.max_range)
  return _bilinear_table(depth_bin, column, valid, grid.num_bins, grid.num_columns)


@functools.lru_cache(maxsize=64)
def bev_to_polar_table(camera: CameraConfig, lidar: LidarConfig, grid: PolarGrid, bev_size: int) -> GatherTable:
  """Gather table from a [bev_size, bev_size] BEV grid to a [R, W] polar map."""
  azimuth = camera_geometry.feature_column_azimuths(camera, grid.num_columns)  # [W]
  ground_range = grid.bin_centres()  # [R]
  cx, cy = _camera_offset(camera, lidar)
  x = cx + ground_range[:, None] * np.cos(azimuth)[None, :]  # [R, W] m, LiDAR frame
  y = cy + ground_range[:, None] * np.sin(azimuth)[None, :]  # [R, W]
  row, col = bev_geometry.metres_to_cells(lidar, x, y, bev_size)
  row, col = row - 0.5, col - 0.5  # cell-centre units
  valid = (row >= -0.5) & (row <= bev_size - 0.5) & (col >= -0.5) & (col <= bev_size - 0.5)
  return _bilinear_table(row, col, valid, bev_size, bev_size)


def apply_gather(source: jax.Array, table: GatherTable, out_hw: tuple[int, int]) -> jax.Array:
  """Applies a gather table to the two spatial axes of `source`.

  Args:
    source: [B, H_in, W_in, C].
    table: built for a source grid of H_in x W_in cells and out_hw[0] * out_hw[1] outputs.
    out_hw: output spatial shape.

  Returns:
    [B, out_hw[0], out_hw[1], C], in the dtype of `source`.
  """
  batch, h_in, w_in, channels = source.shape
  n_out = out_hw[0] * out_hw[1]
  if table.indices.shape != (n_out, 4):
    raise ValueError(f"gather table has {table.indices.shape[0]} outputs, expected {n_out} for {out_hw}")
  if table.indices.max(initial=0) >= h_in * w_in:
    raise ValueError(f"gather table indexes beyond a {h_in}x{w_in} source grid")
  flat = source.reshape(batch, h_in * w_in, channels)  # [B, N_in, C]
  picked = jnp.take(flat, jnp.asarray(table.indices.reshape(-1)), axis=1)  # [B, N_out * 4, C]
  picked = picked.reshape(batch, n_out, 4, channels)  # [B, N_out, 4, C]
  out = jnp.einsum("bnkc,nk->bnc", picked, jnp.asarray(table.weights, dtype=source.dtype))  # [B, N_out, C]
  return out.reshape(batch, *out_hw, channels)


def polar_to_bev(polar: jax.Array, camera: CameraConfig, lidar: LidarConfig, grid: PolarGrid, bev_size: int) -> jax.Array:
  """Resamples a polar map [B, R, W, C] into the BEV grid [B, S, S, C] (zeros outside the view)."""
  if polar.shape[1:3] != (grid.num_bins, grid.num_columns):
    raise ValueError(f"polar map spatial shape {polar.shape[1:3]} does not match {grid}")
  return apply_gather(polar, polar_to_bev_table(camera, lidar, grid, bev_size), (bev_size, bev_size))


def bev_to_polar(bev: jax.Array, camera: CameraConfig, lidar: LidarConfig, grid: PolarGrid) -> jax.Array:
  """Resamples a BEV map [B, S, S, C] onto the polar grid [B, R, W, C]."""
  if bev.shape[1] != bev.shape[2]:
    raise ValueError(f"BEV map must be square, got {bev.shape[1:3]}")
  table = bev_to_polar_table(camera, lidar, grid, bev.shape[1])
  return apply_gather(bev, table, (grid.num_bins, grid.num_columns))


def stage_polar_grid(model_max_depth: float, fractions: tuple[float, float], num_bins: int, num_columns: int) -> PolarGrid:
  """The polar grid of one MBT stage: bins over [lo, hi] x max_depth."""
  lo, hi = fractions
  return PolarGrid(num_bins=num_bins, num_columns=num_columns, min_range=lo * model_max_depth, max_range=hi * model_max_depth)
