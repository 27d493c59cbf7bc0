"""Geometry of the stitched 3-camera range view (TransFuser 2022 rig).

Three pinhole cameras share an optical centre at `camera.position` (vehicle
frame, x forward, y left, z up, metres) and look along `camera.yaws_deg`
(positive = to the left). Each has focal length f = camera.focal_px and is
`camera_width_px` wide. Their images are put side by side, left camera first,
and the centre `camera.width` columns are kept.

For a continuous image column u in [0, width] (u = 0 is the left edge of the
stitched view, column index j covers [j, j + 1)):

    s = u + crop_offset                        # column in the uncropped strip
    k = clip(floor(s / w_c), 0, n - 1)         # camera index
    azimuth(u) = yaw_k + atan((w_c / 2 - (s - k w_c)) / f)

and row v in [0, height] has, inside camera k, the ray

    d_cam = (1, (w_c / 2 - local_u) / f, (height / 2 - v) / f)  # forward, left, up

rotated by yaw_k about z. Azimuths are radians in the vehicle frame.
"""

from __future__ import annotations

import math

import numpy as np

from mfjax.configs import CameraConfig


def _yaws_rad(camera: CameraConfig) -> np.ndarray:
  return np.radians(np.asarray(camera.yaws_deg, dtype=np.float64))  # [n]


def pixel_camera_index(camera: CameraConfig, u) -> tuple[np.ndarray, np.ndarray]:
  """Which camera a continuous column u falls in, and the column inside it.

  Returns:
    (k, local_u): int camera index [...] and float column within that camera [...].
  """
  u = np.asarray(u, dtype=np.float64)
  strip = u + camera.crop_offset_px
  k = np.clip(np.floor(strip / camera.camera_width_px), 0, len(camera.yaws_deg) - 1).astype(np.int64)
  return k, strip - k * camera.camera_width_px


def column_azimuth(camera: CameraConfig, u) -> np.ndarray:
  """Azimuth (rad, vehicle frame, + left) of continuous image columns u [...]."""
  k, local_u = pixel_camera_index(camera, u)
  return _yaws_rad(camera)[k] + np.arctan((0.5 * camera.camera_width_px - local_u) / camera.focal_px)


def feature_column_azimuths(camera: CameraConfig, num_columns: int) -> np.ndarray:
  """Azimuths of the centres of `num_columns` equal-width columns of the image.

  A feature map of width W (or a polar map of W columns) divides the image into
  W strips; strip j is centred on u = (j + 0.5) * width / W.

  Returns:
    [num_columns] float64 radians, decreasing from left to right.
  """
  centres = (np.arange(num_columns) + 0.5) * camera.width / num_columns
  return column_azimuth(camera, centres)


def azimuth_to_column(camera: CameraConfig, azimuth, num_columns: int) -> tuple[np.ndarray, np.ndarray]:
  """Continuous column index of an azimuth in a `num_columns`-wide map.

  The inverse of `feature_column_azimuths`: column c (continuous) has its
  centre at azimuth feature_column_azimuths(c). Each azimuth is assigned to
  the camera whose optical axis is nearest.

  Args:
    azimuth: radians [...], vehicle frame, + left.
    num_columns: width of the map.

  Returns:
    (column, inside): float [...] with column j's centre at j, and bool [...]
    True where the azimuth is inside the stitched view (u in [0, width]).
  """
  azimuth = np.asarray(azimuth, dtype=np.float64)
  yaws = _yaws_rad(camera)  # [n]
  # Wrap the difference to (-pi, pi] before choosing the nearest camera.
  diff = np.angle(np.exp(1j * (azimuth[..., None] - yaws)))  # [..., n]
  k = np.argmin(np.abs(diff), axis=-1)  # [...]
  rel = np.take_along_axis(diff, k[..., None], axis=-1)[..., 0]  # [...]
  half_fov = math.radians(0.5 * camera.camera_fov_deg)
  in_camera = np.abs(rel) <= half_fov + 1e-9
  local_u = 0.5 * camera.camera_width_px - camera.focal_px * np.tan(np.clip(rel, -half_fov, half_fov))
  u = k * camera.camera_width_px + local_u - camera.crop_offset_px  # [...]
  inside = in_camera & (u >= 0.0) & (u <= camera.width)
  return u * num_columns / camera.width - 0.5, inside


def pixel_rays(camera: CameraConfig, u, v) -> np.ndarray:
  """Unit ray directions of continuous pixel coordinates (u, v).

  Args:
    u: columns [...] in [0, width]; v: rows [...] in [0, height] (v = 0 top).

  Returns:
    [..., 3] float64 unit vectors in the vehicle frame (x forward, y left, z up).
  """
  k, local_u = pixel_camera_index(camera, u)
  v = np.asarray(v, dtype=np.float64)
  f = camera.focal_px
  left = (0.5 * camera.camera_width_px - local_u) / f
  up = (0.5 * camera.height - v) / f
  left, up = np.broadcast_arrays(left, up)
  yaw = _yaws_rad(camera)[np.broadcast_to(k, left.shape)]
  c, s = np.cos(yaw), np.sin(yaw)
  rays = np.stack([c - s * left, s + c * left, up], axis=-1)  # camera (1, left, up) rotated by yaw
  return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def horizontal_fov_deg(camera: CameraConfig) -> float:
  """Horizontal field of view of the stitched, cropped view, degrees."""
  left, right = column_azimuth(camera, np.array([0.0, float(camera.width)]))
  return float(np.degrees(left - right))
