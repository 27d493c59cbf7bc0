"""A rotating multi-beam LiDAR by column ray casting, and its TransFuser BEV histogram.

The scanner sits at `lidar.position` (vehicle frame; TransFuser's mount 1.3 m
ahead of the rear axle, 2.5 m up). One full revolution per frame:
`azimuth_steps` columns at azimuth a_j = 2 pi j / A (j = 0 straight ahead,
counter-clockwise, i.e. towards +y first) times `beams` rows at elevations
evenly spaced from `lower_fov_deg` to `upper_fov_deg` (CARLA's default
32-channel pattern, -30 to +10 deg; TransFuser's 85 m range). Every beam of
a column shares the column's horizontal ray, so the scene is intersected
once per column (`raycast.cast_columns`) and each beam picks the nearest
covering primitive or the ground (`raycast.resolve_rows`).

Points are in the LiDAR frame (origin at the sensor, x forward, y left,
z up, metres: the ground is at z = -lidar.position[2], which is what
`bev_histogram` assumes). A return is valid when the surface is within
`max_range_m`; it is then perturbed along its ray by zero-mean range noise
of std `range_noise_m` (triangular, see `noise.py`) and dropped with
probability `dropout`. Intensity is reflectivity * exp(-0.004 r), CARLA's
atmospheric attenuation with r the range in metres; reflectivities per
material and ground class are in `scene.py`.

Point budget: the rays are ordered beam-major (beam b, azimuth j at index
b * A + j). With more rays than `lidar.max_points` = P, ray floor(i * N / P)
fills slot i (a fixed, even subsampling); with fewer, the tail is padding
(valid = False). `default_scan` picks A = P / beams, so no ray is lost.
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import LidarConfig
from mfjax.encodings.histogram import bev_histogram
from mfjax.sensors import noise as noise_lib
from mfjax.sensors.raycast import Primitives, cast_columns, materialize, resolve_rows
from mfjax.sensors.scene import GROUND_REFLECTIVITY, MATERIAL_REFLECTIVITY, GroundMap, Scene, ground_classes

ATTENUATION_PER_M = 0.004  # CARLA's atmosphere_attenuation_rate


@dataclasses.dataclass(frozen=True)
class LidarScanConfig:
  """Scan pattern and noise of the simulated scanner (static, hashable)."""

  beams: int = 32  # rows (channels)
  azimuth_steps: int = 256  # columns per revolution
  lower_fov_deg: float = -30.0
  upper_fov_deg: float = 10.0
  max_range_m: float = 85.0
  range_noise_m: float = 0.0  # std of the range noise
  dropout: float = 0.0  # probability that a return is lost
  max_hits: int = 6  # primitives kept per column

  @property
  def num_rays(self) -> int:
    return self.beams * self.azimuth_steps


def default_scan(lidar: LidarConfig, beams: int | None = None, **changes) -> LidarScanConfig:
  """32 beams (16 below 2048 points) and max_points / beams azimuth steps: one ray per point slot."""
  beams = beams or (32 if lidar.max_points >= 2048 else 16)
  return LidarScanConfig(beams=beams, azimuth_steps=max(lidar.max_points // beams, 1), **changes)


@flax.struct.dataclass
class LidarScan:
  """One frame's point cloud."""

  points: jax.Array  # [P, 4] x, y, z (m, LiDAR frame), intensity in [0, 1]; 0 where invalid
  valid: jax.Array  # [P] bool


def scan_geometry(scan: LidarScanConfig) -> tuple[np.ndarray, np.ndarray]:
  """(direction [A, 2] unit horizontal directions, slope [B, A] tan of each beam's elevation)."""
  azimuth = 2.0 * np.pi * np.arange(scan.azimuth_steps) / scan.azimuth_steps
  direction = np.stack([np.cos(azimuth), np.sin(azimuth)], axis=-1).astype(np.float32)
  elevation = np.radians(np.linspace(scan.lower_fov_deg, scan.upper_fov_deg, scan.beams))
  slope = np.broadcast_to(np.tan(elevation)[:, None], (scan.beams, scan.azimuth_steps)).astype(np.float32)
  return direction, slope


def _slot_rays(num_rays: int, num_points: int) -> np.ndarray:
  """Ray index of each point slot (see module docstring); -1 for padding slots."""
  if num_rays >= num_points:
    return (np.arange(num_points) * num_rays // num_points).astype(np.int32)
  return np.concatenate([np.arange(num_rays), np.full(num_points - num_rays, -1)]).astype(np.int32)


def scan_lidar(scene: Scene, ground: GroundMap, rng: jax.Array, lidar: LidarConfig, scan: LidarScanConfig,
               primitives: Primitives) -> LidarScan:
  """One revolution of the scanner (jittable; vmap over scene, rng and primitives).

  Args:
    scene: the scene (ego frame); ground: the towns' rasters.
    rng: key for range noise and dropout.
    lidar: mount (position) and point budget (max_points).
    scan: the scan pattern.
    primitives: `camera.scene_primitives(scene)`.

  Returns:
    `LidarScan` with points [P, 4] in the LiDAR frame and valid [P], P = lidar.max_points.
  """
  direction_np, slope_np = scan_geometry(scan)
  direction = jnp.asarray(direction_np)  # [A, 2]
  slope = jnp.asarray(slope_np)  # [B, A]
  origin = jnp.asarray(lidar.position[:2], jnp.float32)  # [2]
  z0 = float(lidar.position[2])
  hits = cast_columns(primitives, origin, direction, scan.max_hits)  # [A, M]
  scale = float(1 << 16)
  hit_reflectivity = jnp.asarray(MATERIAL_REFLECTIVITY)[primitives.material[hits.primitive]]  # [A, M]
  hit_words = jnp.round(hit_reflectivity * scale).astype(jnp.int32)[..., None]  # [A, M, 1]
  # Ground reflectivity at every downward beam's (static) ground point.
  down = np.flatnonzero(slope_np[:, 0] < 0)  # beams that reach the ground
  t_flat = -z0 / slope_np[down]  # [Bd, A] m
  ground_xy = jnp.asarray(direction_np[None] * t_flat[..., None] + np.asarray(lidar.position[:2])[None, None])  # [Bd, A, 2]
  ground_class = materialize(ground_classes(ground, scene, ground_xy))  # [Bd, A], gathered once
  ground_refl = jnp.round(jnp.asarray(GROUND_REFLECTIVITY)[ground_class] * scale).astype(jnp.int32)  # [Bd, A]
  assert np.array_equal(down, np.arange(len(down))), "beams are ordered by increasing elevation"
  ground_words = jnp.concatenate([ground_refl, jnp.zeros((scan.beams - len(down), scan.azimuth_steps), jnp.int32)],
                                 axis=0)[..., None]  # [B, A, 1]
  rows = resolve_rows(hits, z0, slope, hit_words, ground_words)  # [B, A]

  stretch_np = np.sqrt(1.0 + slope_np * slope_np)  # [B, A] range per horizontal metre
  t = jnp.where(jnp.isfinite(rows.t), rows.t, 0.0)  # [B, A] m
  distance = t * jnp.asarray(stretch_np)  # [B, A] m
  valid = jnp.isfinite(rows.t) & (distance <= scan.max_range_m)
  reflectivity = rows.words[..., 0].astype(jnp.float32) / scale  # [B, A]

  slots = _slot_rays(scan.num_rays, lidar.max_points)  # [P] static
  take = np.maximum(slots, 0)
  if np.array_equal(slots, np.arange(lidar.max_points)):
    flat = lambda a: a.reshape(-1)  # noqa: E731  one ray per slot
  else:
    flat = lambda a: a.reshape(-1)[jnp.asarray(take)]  # noqa: E731  [B, A] -> [P]
  t, distance, reflectivity = flat(t), flat(distance), flat(reflectivity)
  valid = flat(valid) & jnp.asarray(slots >= 0)
  slope_p = jnp.asarray(slope_np.reshape(-1)[take])  # [P]
  stretch_p = jnp.asarray(stretch_np.reshape(-1)[take])
  direction_p = jnp.asarray(np.broadcast_to(direction_np[None], (scan.beams, scan.azimuth_steps, 2)).reshape(-1, 2)[take])

  seed = noise_lib.frame_seed(rng)
  if scan.range_noise_m > 0.0:
    distance = distance + scan.range_noise_m * noise_lib.hash_normalish(seed, distance.shape, stream=0)
    t = distance / stretch_p
  if scan.dropout > 0.0:
    valid = valid & (noise_lib.hash_uniform(seed, valid.shape, stream=3) >= scan.dropout)

  xy = t[:, None] * direction_p  # [P, 2] m, LiDAR frame
  z = t * slope_p  # [P] m, relative to the sensor
  intensity = reflectivity * jnp.exp(-ATTENUATION_PER_M * distance)  # [P]
  points = jnp.concatenate([xy, z[:, None], intensity[:, None]], axis=-1)  # [P, 4]
  points = jnp.where(valid[:, None], points, 0.0)
  return LidarScan(points=points, valid=valid)


def lidar_bev(scan: LidarScan, lidar: LidarConfig) -> jax.Array:
  """TransFuser's 2-channel BEV histogram of a scan: [..., S, S, 2] (`mfjax.encodings.bev_histogram`)."""
  return bev_histogram(scan.points, scan.valid, lidar)


def azimuth_resolution_deg(scan: LidarScanConfig) -> float:
  return 360.0 / scan.azimuth_steps


def beam_spacing_deg(scan: LidarScanConfig) -> float:
  return (scan.upper_fov_deg - scan.lower_fov_deg) / max(scan.beams - 1, 1)

