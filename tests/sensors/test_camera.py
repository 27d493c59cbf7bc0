"""Camera geometry and labels: boxes land in the right columns at the right depth; flat-ground depth; labels match pixels."""

import jax
import numpy as np
import pytest

from mfjax.geometry.camera import column_azimuth, pixel_camera_index
from mfjax.sensors import downsample_labels, make_conditions
from mfjax.sensors.camera import FAR_DEPTH_M
from mfjax.sensors.scene import (GROUND_MARKING, GROUND_ROAD, GROUND_SIDEWALK, LANE_MARKING, LIGHT_RED,
                                 PEDESTRIAN, RED_LIGHT, ROAD, SIDEWALK, UNLABELED, VEHICLE, make_ground_map, make_scene)

CLEAR = make_conditions("clear", "noon")
NO_HAZE = CLEAR.replace(fog_density=CLEAR.fog_density * 0.0)


def _face_on_box(camera, range_m, bearing_deg, width=2.0, length=4.0, height=4.0):
  """A vehicle box whose near face is perpendicular to the bearing ray, `range_m` from the camera."""
  b = np.radians(bearing_deg)
  cx, cy = camera.position[0] + (range_m + 0.5 * length) * np.cos(b), camera.position[1] + (range_m + 0.5 * length) * np.sin(b)
  return (cx, cy, length, width, b, height)


@pytest.mark.parametrize("range_m, bearing_deg", [(12.0, 0.0), (9.0, 25.0), (15.0, -50.0)])
def test_box_appears_in_expected_columns_with_depth_and_class(tiny, camera_fn, road_ground, range_m, bearing_deg):
  camera = tiny.camera
  width = 2.0
  scene = make_scene(vehicles=[_face_on_box(camera, range_m, bearing_deg, width=width)])
  frame = jax.tree.map(np.asarray, camera_fn(scene, road_ground, CLEAR, jax.random.PRNGKey(0)))
  row = camera.height // 2 - 1  # just above the horizon: the ray stays between 0 and 4 m over 20 m
  azimuth = column_azimuth(camera, np.arange(camera.width) + 0.5)  # [W] rad
  rel = azimuth - np.radians(bearing_deg)
  half_angle = np.arctan(0.5 * width / range_m)
  inside = np.abs(rel) < half_angle - 0.02
  outside = np.abs(rel) > half_angle + 0.02
  assert inside.sum() >= 3
  assert np.all(frame.semantics[row, inside] == VEHICLE)
  assert np.all(frame.semantics[row, outside] != VEHICLE)
  # Optical-axis depth of the near face: horizontal distance range / cos(rel), times cos(azimuth - camera yaw).
  k, _ = pixel_camera_index(camera, np.arange(camera.width) + 0.5)
  yaw = np.radians(np.asarray(camera.yaws_deg))[k]
  expected = range_m / np.cos(rel) * np.cos(azimuth - yaw)
  np.testing.assert_allclose(frame.depth[row, inside], expected[inside], rtol=1e-4)


def test_flat_ground_depth_is_h_f_over_v_minus_cy(tiny, camera_fn, road_ground):
  camera = tiny.camera
  frame = jax.tree.map(np.asarray, camera_fn(make_scene(), road_ground, CLEAR, jax.random.PRNGKey(0)))
  v = np.arange(camera.height) + 0.5  # pixel-centre rows
  cy = 0.5 * camera.height
  below = v > cy
  expected = camera.position[2] * camera.focal_px / (v[below] - cy)  # [rows below]
  np.testing.assert_allclose(frame.depth[below], np.broadcast_to(np.minimum(expected, FAR_DEPTH_M)[:, None],
                                                                  frame.depth[below].shape), rtol=1e-4)
  assert np.all(frame.semantics[below] == ROAD)
  assert np.all(frame.depth[~below] == FAR_DEPTH_M)
  assert np.all(frame.semantics[~below] == UNLABELED)


def _striped_ground():
  """World ground: sidewalk for y > 3, road for |y| <= 3 with a marking strip at y in [-0.25, 0.25], other below -3."""
  res, size = 0.25, 160.0
  cells = int(size / res)
  y = -0.5 * size + (np.arange(cells) + 0.5) * res  # raster rows go with y
  column = np.where(y > 3.0, GROUND_SIDEWALK, np.where(y >= -3.0, GROUND_ROAD, 0))
  column = np.where(np.abs(y) <= 0.25, GROUND_MARKING, column).astype(np.uint8)
  classes = np.broadcast_to(column[:, None], (cells, cells))[None]
  return make_ground_map(classes, np.full((1, 2), -0.5 * size, np.float32), res)


def test_labels_agree_with_rendered_pixels(tiny, camera_fn):
  ground = _striped_ground()
  scene = make_scene(vehicles=[(14.0, 1.0, 4.5, 2.0, 0.0)], cylinders=[(8.0, -2.0, 0.3, 1.8)],
                     lights=[(11.0, -4.0, np.pi, 3.2, LIGHT_RED)])
  frame = jax.tree.map(np.asarray, camera_fn(scene, ground, NO_HAZE, jax.random.PRNGKey(0)))
  sem, image = frame.semantics, frame.image
  for cls in (VEHICLE, PEDESTRIAN, RED_LIGHT, ROAD, LANE_MARKING, SIDEWALK):
    assert np.any(sem == cls), f"class {cls} missing from the view"
  chroma = image / np.maximum(image.sum(-1, keepdims=True), 1e-6)  # [H, W, 3]
  albedo = {VEHICLE: np.asarray(scene.vehicles.colour[0]), PEDESTRIAN: np.asarray(scene.cylinders.colour[0])}
  for cls, colour in albedo.items():  # lit albedo: same chroma as the primitive's colour (stored with 8 bits)
    colour = np.round(colour * 255.0) / 255.0
    np.testing.assert_allclose(chroma[sem == cls], np.broadcast_to(colour / colour.sum(), chroma[sem == cls].shape),
                               atol=1e-3)
  red = image[sem == RED_LIGHT]  # emissive red lamp
  assert np.all(red[:, 0] > 0.9) and np.all(red[:, 1] < 0.2)
  grey = chroma[(sem == ROAD) | (sem == SIDEWALK) | (sem == LANE_MARKING)]
  assert np.all(np.abs(grey - 1.0 / 3.0) < 0.02)
  # Ground classes have flat-ground depth; the vehicle is at its face distance or beyond.
  camera = tiny.camera
  v = np.arange(camera.height)[:, None] + 0.5
  ground_depth = camera.position[2] * camera.focal_px / np.maximum(v - 0.5 * camera.height, 1e-6)
  is_ground = np.isin(sem, [ROAD, LANE_MARKING, SIDEWALK])
  np.testing.assert_allclose(frame.depth[is_ground], np.broadcast_to(ground_depth, sem.shape)[is_ground], rtol=1e-4)
  assert np.all(frame.depth[sem == VEHICLE] >= 14.0 - 2.25 - camera.position[0] - 1e-3)
  # Marking pixels look brighter than road pixels.
  assert image[sem == LANE_MARKING].mean() > image[sem == ROAD].mean() + 0.2


def test_downsample_picks_block_centre_pixels():
  depth = np.arange(8 * 12, dtype=np.float32).reshape(8, 12)
  sem = (np.arange(8 * 12).reshape(8, 12) % 7).astype(np.int32)
  d, s = downsample_labels(depth, sem, 2)
  assert d.shape == (4, 6) and s.shape == (4, 6)
  np.testing.assert_array_equal(d, depth[1::2, 1::2])
  np.testing.assert_array_equal(s, sem[1::2, 1::2])


def test_weathers_change_pixels_not_labels(tiny, camera_fn, road_ground):
  scene = make_scene(vehicles=[(12.0, 0.0, 4.5, 2.0, 0.0)])
  frames = [jax.tree.map(np.asarray, camera_fn(scene, road_ground, make_conditions(w, d), jax.random.PRNGKey(0)))
            for w, d in [("clear", "noon"), ("hard_rain", "noon"), ("fog", "noon"), ("clear", "night")]]
  for other in frames[1:]:
    np.testing.assert_array_equal(other.semantics, frames[0].semantics)
    np.testing.assert_array_equal(other.depth, frames[0].depth)
    assert np.abs(other.image - frames[0].image).mean() > 0.02
    assert np.all(np.isfinite(other.image)) and other.image.min() >= 0.0 and other.image.max() <= 1.0
  assert frames[3].image.mean() < 0.5 * frames[0].image.mean()  # night is darker


def test_red_light_is_labelled_only_when_facing_the_camera(camera_fn, road_ground):
  facing = make_scene(lights=[(11.0, -3.0, np.pi, 3.2, LIGHT_RED)])
  away = make_scene(lights=[(11.0, -3.0, 0.0, 3.2, LIGHT_RED)])
  sem_facing = np.asarray(camera_fn(facing, road_ground, CLEAR, jax.random.PRNGKey(0)).semantics)
  sem_away = np.asarray(camera_fn(away, road_ground, CLEAR, jax.random.PRNGKey(0)).semantics)
  assert np.sum(sem_facing == RED_LIGHT) > 0
  assert np.sum(sem_away == RED_LIGHT) == 0
