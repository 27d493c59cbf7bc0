"""TransFuser's LiDAR rotation augmentation: a known scene, rotated, against plain numpy rotations.

One frame of a fixed scene is rendered with and without `lidar_rotation`; the
rotated frame's LiDAR points, BEV map and CenterNet targets must be the numpy
rotation (about the LiDAR mount, counter-clockwise) of the plain frame's, and
its camera and camera labels must be unchanged.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.encodings import bev_histogram, draw_centernet_targets
from mfjax.geometry.bev import cell_centers, cell_size_m
from mfjax.sensors import augment, render_frame
from mfjax.sensors.conditions import make_conditions
from mfjax.sensors.scene import BEV_OTHER, BEV_ROAD, GROUND_OTHER, GROUND_ROAD, ego_to_world, make_ground_map, make_scene

ANGLE = np.deg2rad(17.0)
EGO_POSITION, EGO_YAW = (3.0, -2.0), 0.4
VEHICLE = (12.0, 4.0, 4.5, 2.0, 0.3)  # x, y (m, vehicle frame), length, width (m), yaw (rad)
ROAD_HALF_WIDTH = 6.0  # m: the ground is road where |world y| < this


def _rotation(angle):
  c, s = np.cos(angle), np.sin(angle)
  return np.array([[c, -s], [s, c]])


@pytest.fixture(scope="module")
def scene():
  return make_scene(vehicles=[VEHICLE], obstacles=[(22.0, -9.0, 6.0, 4.0, 0.2, 5.0)], sizes=(2, 2, 2, 1),
                    ego_position=EGO_POSITION, ego_yaw=EGO_YAW)


@pytest.fixture(scope="module")
def ground():
  resolution, size_m = 0.5, 200.0
  cells = int(size_m / resolution)
  y = -0.5 * size_m + (np.arange(cells) + 0.5) * resolution  # row centres, world y
  classes = np.where(np.abs(y)[:, None] < ROAD_HALF_WIDTH, GROUND_ROAD, GROUND_OTHER) * np.ones((1, cells))
  return make_ground_map(classes[None].astype(np.uint8), np.full((1, 2), -0.5 * size_m), resolution)


@pytest.fixture(scope="module")
def frames(sensors, scene, ground):
  """(plain frame, frame rotated by ANGLE), each rendered by its own compiled function."""
  render = jax.jit(lambda angle: render_frame(scene, ground, make_conditions(), jax.random.key(0), sensors, angle))
  plain = jax.jit(lambda: render_frame(scene, ground, make_conditions(), jax.random.key(0), sensors))()
  return jax.device_get(plain), jax.device_get(render(jnp.float32(ANGLE)))


def test_rotate_about_is_counter_clockwise_about_the_centre():
  xy = np.array([[2.3, 0.0], [1.3, 1.0], [5.0, -3.0]], np.float32)
  centre = np.array([1.3, 0.0])
  out = np.asarray(augment.rotate_about(jnp.asarray(xy), jnp.float32(np.pi / 2), centre))
  np.testing.assert_allclose(out[:2], [[1.3, 1.0], [0.3, 0.0]], atol=1e-6)  # ahead turns to the left
  np.testing.assert_allclose(out, (xy - centre) @ _rotation(np.pi / 2).T + centre, atol=1e-5)
  back = augment.rotate_about(jnp.asarray(out), jnp.float32(-np.pi / 2), centre)
  np.testing.assert_allclose(back, xy, atol=1e-5)


def test_draw_rotation_range_and_probability():
  keys = jax.random.split(jax.random.key(1), 4000)
  angles = np.rad2deg(np.asarray(jax.jit(jax.vmap(lambda k: augment.draw_rotation(k, 20.0, 0.9)))(keys)))
  assert np.all(np.abs(angles) <= 20.0 + 1e-4)
  applied = angles != 0.0
  assert abs(applied.mean() - 0.9) < 0.03  # 6.3 standard errors of 4000 draws
  assert abs(np.mean(np.abs(angles[applied])) - 10.0) < 0.6  # uniform on +-20 deg: mean |angle| 10 deg


def test_rotated_scene_is_the_view_of_a_vehicle_yawed_about_the_lidar(scene, tiny):
  centre = np.asarray(tiny.lidar.position[:2])
  rotated = augment.rotate_scene(scene, jnp.float32(ANGLE), centre)
  q = np.random.default_rng(0).uniform(-30.0, 30.0, (64, 2)).astype(np.float32)
  q_rotated = (q - centre) @ _rotation(ANGLE).T + centre
  # The ground under a rotated ego-frame point is the ground under the original point.
  np.testing.assert_allclose(ego_to_world(rotated, jnp.asarray(q_rotated)), ego_to_world(scene, jnp.asarray(q)), atol=1e-4)
  np.testing.assert_allclose(ego_to_world(rotated, jnp.asarray(centre)), ego_to_world(scene, jnp.asarray(centre)), atol=1e-5)
  np.testing.assert_allclose(rotated.vehicles.center[0], (np.array(VEHICLE[:2]) - centre) @ _rotation(ANGLE).T + centre,
                             atol=1e-5)
  np.testing.assert_allclose(rotated.vehicles.yaw[0], VEHICLE[4] + ANGLE, atol=1e-6)


def test_camera_and_its_labels_are_unchanged(frames):
  plain, rotated = frames
  # Two compiled programs render them, so float fields may differ by rounding only.
  np.testing.assert_allclose(rotated.image, plain.image, atol=1e-6)
  np.testing.assert_allclose(rotated.depth, plain.depth, rtol=1e-6)
  np.testing.assert_array_equal(rotated.semantics, plain.semantics)


def test_lidar_points_and_histogram_are_the_rotated_cloud(frames, tiny):
  plain, rotated = frames
  valid = plain.points_valid
  assert valid.sum() > 100 and np.array_equal(rotated.points_valid, valid)
  expected = plain.points.copy()
  expected[:, :2] = plain.points[:, :2] @ _rotation(ANGLE).T  # about the sensor, i.e. the LiDAR frame origin
  np.testing.assert_allclose(rotated.points, expected, atol=1e-4)
  np.testing.assert_array_equal(rotated.lidar_bev, np.asarray(bev_histogram(jnp.asarray(rotated.points), valid, tiny.lidar)))
  assert not np.array_equal(rotated.lidar_bev, plain.lidar_bev)


def test_boxes_and_bev_map_turn_with_the_lidar(frames, tiny):
  plain, rotated = frames
  lidar, size = tiny.lidar, tiny.model.bev_label_size
  centre = np.asarray(lidar.position[:2])
  # The box: its vehicle-frame centre turned about the mount (as the waypoints and target point are), yaw + angle.
  box_centre = (np.array(VEHICLE[:2]) - centre) @ _rotation(ANGLE).T  # LiDAR frame
  box = np.array([[*box_centre, VEHICLE[2], VEHICLE[3], VEHICLE[4] + ANGLE]], np.float32)
  expected = draw_centernet_targets(jnp.asarray(box), jnp.ones(1, bool), lidar, size, tiny.model.num_yaw_bins)
  for name in ("heatmap", "yaw_class", "box_regression", "center_mask"):
    np.testing.assert_allclose(getattr(rotated, name), np.asarray(getattr(expected, name)), atol=1e-5, err_msg=name)
  assert rotated.center_mask.sum() == 1 and not np.array_equal(rotated.heatmap, plain.heatmap)
  # The map: a cell centre of the rotated view lies over the world point of the inverse-rotated cell.
  x, y = cell_centers(lidar, size)
  cells = np.stack([x, y], axis=-1).reshape(-1, 2)  # LiDAR frame
  original = cells @ _rotation(-ANGLE).T + centre  # vehicle frame of the real pose
  world_y = EGO_POSITION[1] + np.sin(EGO_YAW) * original[:, 0] + np.cos(EGO_YAW) * original[:, 1]
  margin = cell_size_m(lidar, size)  # the label samples up to half a cell (diagonal < 1 cell) from the centre
  sure = np.abs(np.abs(world_y) - ROAD_HALF_WIDTH) > margin
  expected_map = np.where(np.abs(world_y) < ROAD_HALF_WIDTH, BEV_ROAD, BEV_OTHER).reshape(size, size)
  got = rotated.bev.reshape(-1)
  assert sure.sum() > 150 and np.array_equal(got[sure], expected_map.reshape(-1)[sure])
  assert not np.array_equal(rotated.bev, plain.bev)
