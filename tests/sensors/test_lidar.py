"""LiDAR geometry: points lie on the box faces and on the ground; the histogram puts a car 10 m ahead 80 px up."""

import dataclasses

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.sensors import default_scan, lidar_bev, scan_lidar, scene_primitives
from mfjax.sensors.lidar import _slot_rays
from mfjax.sensors.scene import make_scene

BOX = (8.0, 2.0, 4.6, 2.0, 0.4)  # x, y (ego frame), length, width, yaw
HEIGHT = 1.5


def _scan_fn(lidar, scan):
  return jax.jit(lambda scene, ground, rng: scan_lidar(scene, ground, rng, lidar, scan, scene_primitives(scene)))


@pytest.fixture(scope="module")
def tiny_scan(tiny):
  return default_scan(tiny.lidar, range_noise_m=0.02)


@pytest.fixture(scope="module")
def tiny_scan_fn(tiny, tiny_scan):
  return _scan_fn(tiny.lidar, tiny_scan)


def _surface_distance(points_vehicle, box, height):
  """Distance of ego-frame points [P, 3] (z above ground) to the surface of an extruded box [P]."""
  x, y, length, width, yaw = box
  c, s = np.cos(yaw), np.sin(yaw)
  d = points_vehicle[:, :2] - np.array([x, y])
  half = np.array([0.5 * length, 0.5 * width, 0.5 * height])
  local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], points_vehicle[:, 2] - 0.5 * height], -1)
  excess = np.abs(local) - half  # [P, 3]
  outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
  return np.where(outside > 0, outside, -np.max(excess, axis=-1))


def test_points_lie_on_box_faces_and_ground(tiny, tiny_scan, tiny_scan_fn, road_ground):
  lidar = tiny.lidar
  scene = make_scene(vehicles=[BOX + (HEIGHT,)])
  out = jax.tree.map(np.asarray, tiny_scan_fn(scene, road_ground, jax.random.PRNGKey(0)))
  pts = out.points[out.valid]
  assert out.points.shape == (lidar.max_points, 4) and len(pts) > 100
  height = pts[:, 2] + lidar.position[2]  # m above ground
  on_ground = np.abs(height) < 0.15
  noise = 4 * tiny_scan.range_noise_m + 1e-3
  # Everything that is not ground is the box: within noise of its boundary and of its height range.
  box_points = pts[~on_ground]
  assert len(box_points) >= 4
  vehicle = box_points[:, :3] + np.array(lidar.position)  # ego frame, z above ground
  assert np.all(_surface_distance(vehicle, BOX, HEIGHT) < noise)
  assert np.all((box_points[:, 2] + lidar.position[2] > -noise) & (box_points[:, 2] + lidar.position[2] < HEIGHT + noise))
  # Ground points: z = -mount height (within noise times the beam's slope), intensity in (0, 1).
  assert np.all(np.abs(height[on_ground]) < noise)
  assert np.all((pts[:, 3] > 0) & (pts[:, 3] <= 1))
  assert np.all(out.points[~out.valid] == 0)


def test_noise_free_points_are_exact(tiny, road_ground):
  scan = default_scan(tiny.lidar)
  out = jax.tree.map(np.asarray, _scan_fn(tiny.lidar, scan)(make_scene(vehicles=[BOX + (HEIGHT,)]), road_ground,
                                                              jax.random.PRNGKey(0)))
  pts = out.points[out.valid]
  height = pts[:, 2] + tiny.lidar.position[2]
  ground = np.abs(height) < 1e-3
  assert np.all(_surface_distance(pts[~ground, :3] + np.array(tiny.lidar.position), BOX, HEIGHT) < 1e-3)


def test_dropout_removes_about_that_fraction(tiny, road_ground):
  base = default_scan(tiny.lidar)
  dropped = dataclasses.replace(base, dropout=0.5)
  scene = make_scene()
  full = np.asarray(_scan_fn(tiny.lidar, base)(scene, road_ground, jax.random.PRNGKey(0)).valid).sum()
  half = np.asarray(_scan_fn(tiny.lidar, dropped)(scene, road_ground, jax.random.PRNGKey(0)).valid).sum()
  assert 0.4 * full < half < 0.6 * full


def test_slot_subsampling_is_even():
  np.testing.assert_array_equal(_slot_rays(8, 4), [0, 2, 4, 6])
  np.testing.assert_array_equal(_slot_rays(3, 5), [0, 1, 2, -1, -1])


def test_car_10m_ahead_is_80px_ahead_in_paper_histogram(road_ground):
  paper = get_config("paper")
  lidar = paper.lidar
  assert lidar.pixels_per_meter == 8.0 and lidar.bev_size == 256
  length = 4.5
  rear = 10.06  # m ahead of the LiDAR; the cell (32 - x) * 8 = 175.5 -> row 175, 80 cells above the bottom row
  scene = make_scene(vehicles=[(lidar.position[0] + rear + 0.5 * length, 0.0, length, 2.0, 0.0, HEIGHT)])
  scan = default_scan(lidar)
  out = _scan_fn(lidar, scan)(scene, road_ground, jax.random.PRNGKey(0))
  bev = np.asarray(lidar_bev(out, lidar))  # [256, 256, 2]
  size = lidar.bev_size
  centre = bev[:, size // 2 - 4: size // 2 + 4, 1]  # above-split channel, |y| < 0.5 m
  rows = np.flatnonzero(centre.sum(axis=1) > 0)
  nearest = rows.max()  # the occupied row closest to the car's own position (bottom)
  assert size - 1 - nearest == 80
  # Below-split channel: ground rings, but nothing under the car's rear face's row ahead... the car blocks ground beyond.
  assert bev[:, :, 0].sum() > 0
