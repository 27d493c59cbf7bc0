"""The ego-centred BEV grid: cell centres, and metres <-> cells.

The grid is TransFuser's LiDAR BEV, in the LiDAR frame (origin at the LiDAR
mount projected on the ground, x forward, y left, metres). A grid of `size`
cells per side covers x in (0, R] and y in (-R/2, R/2], R = lidar.range_m,
whatever `size` is (a coarser grid has larger cells); cell (i, j) holds the
points with floor((R - x) / res) = i and floor((R/2 - y) / res) = j. Row 0 is the farthest
row (forward is up when the array is shown as an image); column 0 is the
leftmost (largest y).
"""

from __future__ import annotations

import numpy as np

from mfjax.configs import LidarConfig


def cell_size_m(lidar: LidarConfig, size: int) -> float:
  """Side of one cell in metres for a `size`-cell grid over the LiDAR extent."""
  return lidar.range_m / size


def cell_centers(lidar: LidarConfig, size: int) -> tuple[np.ndarray, np.ndarray]:
  """Cell centres of a `size` x `size` grid.

  Returns:
    (x, y): each [size, size] float64, metres in the LiDAR frame; x[i, j]
    falls with the row i, y[i, j] falls with the column j.
  """
  res = cell_size_m(lidar, size)
  rows = np.arange(size) + 0.5
  x_of_row = lidar.range_m - rows * res  # [size]
  y_of_col = 0.5 * lidar.range_m - rows * res  # [size]
  x, y = np.meshgrid(x_of_row, y_of_col, indexing="ij")
  return x, y


def metres_to_cells(lidar: LidarConfig, x, y, size: int, xp=np):
  """Continuous cell coordinates of points in the LiDAR frame.

  Args:
    x, y: arrays of metres, LiDAR frame.
    size: cells per grid side.
    xp: numpy or jax.numpy.

  Returns:
    (row, col): continuous; the cell holding the point is (floor(row),
    floor(col)), inside the grid when both are in [0, size).
  """
  res = cell_size_m(lidar, size)
  row = (lidar.range_m - x) / res
  col = (0.5 * lidar.range_m - y) / res
  return xp.asarray(row), xp.asarray(col)
