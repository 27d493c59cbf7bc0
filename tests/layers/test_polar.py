"""Polar-ray gathers: agreement with a plain loop, and camera geometry."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.geometry import camera as camera_geometry
from mfjax.layers import PolarGrid, bev_to_polar, polar_to_bev


def reference_column(camera, azimuth, num_columns):
  """Independent scalar version of azimuth -> continuous column (None outside the view)."""
  f = camera.camera_width_px / 2 / math.tan(math.radians(camera.camera_fov_deg / 2))
  offset = (len(camera.yaws_deg) * camera.camera_width_px - camera.width) / 2
  best = None
  for k, yaw in enumerate(camera.yaws_deg):
    rel = (azimuth - math.radians(yaw) + math.pi) % (2 * math.pi) - math.pi
    if best is None or abs(rel) < abs(best[1]):
      best = (k, rel)
  k, rel = best
  if abs(rel) > math.radians(camera.camera_fov_deg / 2) + 1e-9:
    return None
  u = k * camera.camera_width_px + camera.camera_width_px / 2 - f * math.tan(rel) - offset
  if not 0 <= u <= camera.width:
    return None
  return u * num_columns / camera.width - 0.5


def bilinear(source, row, col):
  """Clamped bilinear read of source [R, W, C] at continuous (row, col), cell centres at integers."""
  rows, cols = source.shape[:2]
  row, col = min(max(row, 0.0), rows - 1), min(max(col, 0.0), cols - 1)
  r0, c0 = int(math.floor(row)), int(math.floor(col))
  r1, c1 = min(r0 + 1, rows - 1), min(c0 + 1, cols - 1)
  wr, wc = row - r0, col - c0
  return (
      (1 - wr) * (1 - wc) * source[r0, c0]
      + (1 - wr) * wc * source[r0, c1]
      + wr * (1 - wc) * source[r1, c0]
      + wr * wc * source[r1, c1]
  )


def reference_polar_to_bev(polar, camera, lidar, grid, size):
  out = np.zeros((size, size, polar.shape[-1]))
  res = lidar.range_m / size
  for i in range(size):
    for j in range(size):
      x = lidar.range_m - (i + 0.5) * res + lidar.position[0] - camera.position[0]
      y = lidar.range_m / 2 - (j + 0.5) * res + lidar.position[1] - camera.position[1]
      rng, az = math.hypot(x, y), math.atan2(y, x)
      col = reference_column(camera, az, grid.num_columns)
      if col is None or not grid.min_range <= rng < grid.max_range:
        continue
      row = (rng - grid.min_range) / ((grid.max_range - grid.min_range) / grid.num_bins) - 0.5
      out[i, j] = bilinear(polar, row, col)
  return out


def reference_bev_to_polar(bev, camera, lidar, grid):
  size = bev.shape[0]
  res = lidar.range_m / size
  out = np.zeros((grid.num_bins, grid.num_columns, bev.shape[-1]))
  dr = (grid.max_range - grid.min_range) / grid.num_bins
  for r in range(grid.num_bins):
    for c in range(grid.num_columns):
      u = (c + 0.5) * camera.width / grid.num_columns
      az = float(camera_geometry.column_azimuth(camera, u))
      rng = grid.min_range + (r + 0.5) * dr
      x = camera.position[0] - lidar.position[0] + rng * math.cos(az)
      y = camera.position[1] - lidar.position[1] + rng * math.sin(az)
      row, col = (lidar.range_m - x) / res - 0.5, (lidar.range_m / 2 - y) / res - 0.5
      if -0.5 <= row <= size - 0.5 and -0.5 <= col <= size - 0.5:
        out[r, c] = bilinear(bev, row, col)
  return out


@pytest.mark.parametrize("preset, size, grid", [("tiny", 16, PolarGrid(5, 32, 0.0, 20.0)), ("paper", 32, PolarGrid(13, 176, 20.0, 30.4))])
def test_polar_to_bev_matches_a_plain_loop(preset, size, grid):
  config = get_config(preset)
  polar = np.random.default_rng(0).normal(size=(grid.num_bins, grid.num_columns, 3))
  got = np.asarray(polar_to_bev(jnp.asarray(polar[None], jnp.float32), config.camera, config.lidar, grid, size))[0]
  want = reference_polar_to_bev(polar, config.camera, config.lidar, grid, size)
  np.testing.assert_allclose(got, want, atol=1e-5)
  assert np.abs(want).sum(axis=-1).astype(bool).mean() > 0.1  # the test covers real content


def test_bev_to_polar_matches_a_plain_loop(tiny_config):
  grid = PolarGrid(5, 32, 0.0, 20.0)
  bev = np.random.default_rng(1).normal(size=(16, 16, 2))
  got = np.asarray(bev_to_polar(jnp.asarray(bev[None], jnp.float32), tiny_config.camera, tiny_config.lidar, grid))[0]
  np.testing.assert_allclose(got, reference_bev_to_polar(bev, tiny_config.camera, tiny_config.lidar, grid), atol=1e-5)


@pytest.mark.parametrize("bin_index, column", [(3, 88), (10, 20), (20, 150), (24, 40), (12, 2)])
def test_a_feature_lands_at_its_azimuth_and_range(paper_config, bin_index, column):
  """A feature at (depth bin, column) shows up in the BEV cell at that range and azimuth, and only near it.

  Near the camera one polar column is much narrower than a BEV cell, so the
  feature is spread over enough neighbouring columns to cover about one cell.
  """
  camera, lidar = paper_config.camera, paper_config.lidar
  grid, size = PolarGrid(25, 176, 0.0, 20.0), 64
  res = lidar.range_m / size
  rng = (bin_index + 0.5) * grid.bin_size
  az_all = camera_geometry.feature_column_azimuths(camera, 176)
  spread = int(math.ceil(res / (rng * abs(az_all[1] - az_all[0]))))
  lo, hi = max(column - spread, 0), min(column + spread, 175)
  polar = np.zeros((1, 25, 176, 1), np.float32)
  polar[0, bin_index, lo : hi + 1] = 1.0
  bev = np.asarray(polar_to_bev(jnp.asarray(polar), camera, lidar, grid, size))[0, ..., 0]
  az = az_all[column]
  x, y = rng * math.cos(az), rng * math.sin(az)  # camera and LiDAR share x, y in TransFuser's rig
  cell = (int((lidar.range_m - x) // res), int((lidar.range_m / 2 - y) // res))
  assert 0 <= min(cell) and max(cell) < size, "the test point must be inside the grid"
  assert bev[cell] > 0.4
  # Every cell the feature reaches lies in the feature's range band and azimuth sector.
  rows, cols = np.nonzero(bev)
  cx, cy = lidar.range_m - (rows + 0.5) * res, lidar.range_m / 2 - (cols + 0.5) * res
  assert np.all(np.abs(np.hypot(cx, cy) - rng) < grid.bin_size)
  margin = math.atan2(res, rng)
  cell_az = np.arctan2(cy, cx)
  assert np.all((cell_az <= az_all[lo] + margin) & (cell_az >= az_all[hi] - margin))


def test_cells_outside_the_view_or_depth_range_are_zero(paper_config):
  camera, lidar = paper_config.camera, paper_config.lidar
  grid, size = PolarGrid(13, 176, 20.0, 30.4), 32
  bev = np.asarray(polar_to_bev(jnp.ones((1, 13, 176, 1)), camera, lidar, grid, size))[0, ..., 0]
  res = lidar.range_m / size
  x = lidar.range_m - (np.arange(size)[:, None] + 0.5) * res
  y = lidar.range_m / 2 - (np.arange(size)[None, :] + 0.5) * res
  rng, az = np.hypot(x, y), np.degrees(np.abs(np.arctan2(y, x)))
  half_fov = camera_geometry.horizontal_fov_deg(camera) / 2
  outside = (rng < 20.0) | (rng >= 30.4) | (az > half_fov)
  assert outside.any() and (~outside).any()
  np.testing.assert_array_equal(bev[outside], 0.0)
  inside = (rng > 20.5) & (rng < 29.9) & (az < half_fov - 2)
  np.testing.assert_allclose(bev[inside], 1.0, atol=1e-5)  # bilinear weights sum to one


def test_camera_geometry_round_trip_and_rays(paper_config):
  camera = paper_config.camera
  az = camera_geometry.feature_column_azimuths(camera, 176)
  assert np.all(np.diff(az) < 0)  # azimuth falls from left to right
  assert 130 < camera_geometry.horizontal_fov_deg(camera) < 136  # TransFuser: about 132 deg
  column, inside = camera_geometry.azimuth_to_column(camera, az, 176)
  np.testing.assert_allclose(column, np.arange(176), atol=1e-9)
  assert inside.all()
  # The image centre looks straight ahead; the horizon row is level; rays are unit vectors.
  rays = camera_geometry.pixel_rays(camera, np.array([352.0, 0.0]), np.array([80.0, 80.0]))
  np.testing.assert_allclose(rays[0], [1.0, 0.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0)
  assert math.isclose(math.degrees(math.atan2(rays[1, 1], rays[1, 0])), camera_geometry.horizontal_fov_deg(camera) / 2, rel_tol=1e-9)


def test_gathers_are_differentiable_and_jittable(tiny_config):
  grid = PolarGrid(5, 32, 0.0, 20.0)
  f = jax.jit(lambda p: polar_to_bev(p, tiny_config.camera, tiny_config.lidar, grid, 16).sum())
  grad = jax.grad(f)(jnp.ones((1, 5, 32, 2)))
  assert grad.shape == (1, 5, 32, 2) and float(grad.sum()) > 0


def test_shape_mismatch_is_reported(tiny_config):
  with pytest.raises(ValueError, match="does not match"):
    polar_to_bev(jnp.ones((1, 4, 32, 2)), tiny_config.camera, tiny_config.lidar, PolarGrid(5, 32, 0.0, 20.0), 16)
