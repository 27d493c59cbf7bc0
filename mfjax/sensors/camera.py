"""The stitched 3-camera range view by column ray casting, with its depth and semantic labels.

Geometry is exactly `mfjax.geometry.camera` (the model's MBT polar gather
assumes it): pixel (row i, column j) has its centre at (u, v) = (j + 0.5,
i + 0.5) and the ray `pixel_rays(camera, u, v)` from `camera.position`
(vehicle frame). All rays of a column share one horizontal direction, so one
`raycast.cast_columns` pass per column finds the primitives, and each pixel
picks the nearest one covering its height (`raycast.resolve_rows`), or the
ground plane, or the sky.

Labels come from the same pass:
  * depth: metric depth along the optical axis of the camera the pixel
    belongs to (z-buffer depth, CARLA's depth camera convention): for a
    surface at horizontal distance t along column j, depth = t cos(a_j -
    yaw_k). For flat ground at row v this is h f / (v - cy), h the camera
    height, cy = height / 2. Sky (and anything beyond FAR_DEPTH_M) reads
    FAR_DEPTH_M;
  * semantics: the paper's 7 classes (scene.SEMANTIC_NAMES): vehicles,
    pedestrians, red light (the lit lamp face of a head in the red state,
    i.e. a red light facing the viewer's lane direction; green / yellow
    lamps, head housings, poles, buildings and walls are unlabeled), and the
    ground raster's road / lane marking / sidewalk (other ground and the sky
    are unlabeled).

`downsample_labels` takes them to image / perception_stride by picking the
pixel at offset stride // 2 in each stride x stride block (nearest-neighbour
subsampling, so depth and class stay those of one real pixel).

Shading: albedo per class (vehicles get their own colour) times ambient +
sun (Lambert, with the side face's normal or the ground's up vector; clouds
dim the sun), plus the ego's headlights at night (a +-35 deg cone with
1 / (1 + (d / 15 m)^2) falloff), then exponential haze towards the fog
colour with distance, then rain speckle noise. A light head's lamp face
(the side whose outward normal is within 45 deg of the head's yaw) is
emissive in its state's colour; its other faces are dark housing.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import CameraConfig
from mfjax.geometry.camera import pixel_camera_index, pixel_rays
from mfjax.sensors import noise as noise_lib
from mfjax.sensors.conditions import Conditions
from mfjax.sensors.raycast import Primitives, cast_columns, make_primitives, materialize, resolve_rows
from mfjax.sensors.scene import (GROUND_SEMANTIC, MATERIAL_EMISSIVE, MATERIAL_SEMANTIC, UNLABELED, GroundMap, Scene,
                                 ground_classes, light_head_boxes)

FAR_DEPTH_M = 1000.0  # depth of sky pixels, and the cap of every depth
GROUND_ALBEDO = np.array([[0.30, 0.38, 0.22], [0.27, 0.27, 0.29], [0.58, 0.56, 0.53], [0.92, 0.92, 0.86]], np.float32)
HOUSING_ALBEDO = np.array([0.12, 0.12, 0.12], np.float32)  # traffic-light heads, except their lamp face
HEADLIGHT_HALF_ANGLE_DEG = 35.0
HEADLIGHT_FALLOFF_M = 15.0
LIGHT_RANGE = 3.0  # illumination is stored with 11 bits over [0, LIGHT_RANGE]


@flax.struct.dataclass
class CameraFrame:
  """One rendered range view and its labels (full resolution)."""

  image: jax.Array  # [H, W, 3] float32 RGB in [0, 1]
  depth: jax.Array  # [H, W] float32 m, optical-axis depth, FAR_DEPTH_M for sky
  semantics: jax.Array  # [H, W] int32 in [0, 7)


def _quantise(x: jax.Array, bits: int = 16) -> jax.Array:
  """[0, 1] floats -> int32 in [0, 2^bits - 1]."""
  top = (1 << bits) - 1
  return jnp.round(jnp.clip(x, 0.0, 1.0) * top).astype(jnp.int32)


def _pack_surface(albedo: jax.Array, semantic: jax.Array, lamp: jax.Array) -> jax.Array:
  """One int32 per surface: RGB albedo (8 bits each), semantic class (3 bits at 24), lamp flag (bit 27)."""
  rgb = [_quantise(albedo[..., c], 8) << (8 * c) for c in range(3)]
  return rgb[0] | rgb[1] | rgb[2] | ((semantic.astype(jnp.int32) & 7) << 24) | (lamp.astype(jnp.int32) << 27)


def camera_rays(camera: CameraConfig) -> dict[str, np.ndarray]:
  """Static per-column and per-pixel ray geometry (numpy, float32).

  Returns:
    direction [W, 2]: unit horizontal direction of each column, vehicle frame;
    slope [H, W]: rise per horizontal metre of each pixel's ray;
    axial [W]: cos of the angle between the column and its camera's axis
      (optical-axis depth = axial * horizontal distance).
  """
  u = np.arange(camera.width) + 0.5
  v = np.arange(camera.height) + 0.5
  rays = pixel_rays(camera, u[None, :], v[:, None])  # [H, W, 3]
  horizontal = np.linalg.norm(rays[..., :2], axis=-1)  # [H, W]
  direction = rays[0, :, :2] / horizontal[0, :, None]  # [W, 2]
  slope = rays[..., 2] / horizontal  # [H, W]
  k, _ = pixel_camera_index(camera, u)
  yaw = np.radians(np.asarray(camera.yaws_deg))[k]  # [W]
  axial = direction[:, 0] * np.cos(yaw) + direction[:, 1] * np.sin(yaw)  # [W]
  return {"direction": direction.astype(np.float32), "slope": slope.astype(np.float32), "axial": axial.astype(np.float32)}


def scene_primitives(scene: Scene) -> Primitives:
  """Every primitive the sensors can hit: vehicles, obstacles, light heads (boxes), then cylinders."""
  heads = light_head_boxes(scene.lights)
  boxes = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), scene.vehicles, scene.obstacles, heads)
  return make_primitives(boxes, scene.cylinders)


def _sun_direction(conditions: Conditions, scene: Scene) -> jax.Array:
  """[3] unit vector towards the sun, ego frame."""
  azimuth = conditions.sun_azimuth - scene.ego_yaw
  c = jnp.cos(conditions.sun_altitude)
  return jnp.stack([c * jnp.cos(azimuth), c * jnp.sin(azimuth), jnp.sin(conditions.sun_altitude)])


def render_camera(scene: Scene, ground: GroundMap, conditions: Conditions, rng: jax.Array, camera: CameraConfig,
                  max_hits: int = 7, primitives: Primitives | None = None) -> CameraFrame:
  """Renders the stitched range view of one scene (jittable; vmap over scene, conditions, rng).

  Args:
    scene: primitives in the ego (vehicle) frame; ground: the towns' rasters.
    conditions: weather and light; rng: key for the rain noise.
    camera: the rig (size, focal length, mount at camera.position).
    max_hits: primitives kept per column (static).
    primitives: `scene_primitives(scene)`, if already built.

  Returns:
    `CameraFrame` with image [H, W, 3], depth [H, W] m, semantics [H, W].
  """
  geo = camera_rays(camera)
  direction = jnp.asarray(geo["direction"])  # [W, 2]
  slope = jnp.asarray(geo["slope"])  # [H, W]
  axial = jnp.asarray(geo["axial"])  # [W]
  height, width = camera.height, camera.width
  z0 = float(camera.position[2])
  origin = jnp.asarray(camera.position[:2], jnp.float32)  # [2]
  prims = primitives if primitives is not None else scene_primitives(scene)

  hits = cast_columns(prims, origin, direction, max_hits)  # [W, M]

  # Per column-hit attributes [W, M] (side faces are lit uniformly along a column).
  material = prims.material[hits.primitive]  # [W, M]
  direct = conditions.sun_intensity * (1.0 - 0.75 * conditions.cloudiness) * (conditions.sun_altitude > 0)
  sun = materialize(_sun_direction(conditions, scene))  # [3], trig once per frame
  side_sun = jnp.maximum(hits.normal[..., 0] * sun[0] + hits.normal[..., 1] * sun[1], 0.0)  # [W, M]
  side_facing = jnp.maximum(-(hits.normal[..., 0] * direction[:, :1] + hits.normal[..., 1] * direction[:, 1:]), 0.0)
  # Light heads show their lamp colour only on the face towards their lane (the rest is dark housing).
  is_light = jnp.asarray(MATERIAL_EMISSIVE)[material]  # [W, M]
  head_yaw = prims.boxes.yaw[jnp.minimum(hits.primitive, prims.boxes.yaw.shape[0] - 1)]  # [W, M]
  lamp = is_light & (hits.normal[..., 0] * jnp.cos(head_yaw) + hits.normal[..., 1] * jnp.sin(head_yaw) > 0.7)
  albedo_hit = jnp.where((is_light & ~lamp)[..., None], jnp.asarray(HOUSING_ALBEDO)[None, None, :],
                         prims.colour[hits.primitive])  # [W, M, 3]
  semantic_hit = jnp.where(is_light & ~lamp, UNLABELED, jnp.asarray(MATERIAL_SEMANTIC)[material])  # [W, M]
  hit_words = jnp.stack([_pack_surface(albedo_hit, semantic_hit, lamp),
                         _quantise(side_sun) | (_quantise(side_facing) << 16)], axis=-1)  # [W, M, 2]

  # Ground classes, only for the rows below the horizon (rows above never see the ground).
  first_ground_row = int(math.floor(0.5 * height))  # rows with v + 0.5 > height / 2 look down
  t_flat = jnp.asarray(np.where(geo["slope"] < 0, -z0 / np.minimum(geo["slope"], -1e-9), 0.0)[first_ground_row:])  # [Hg, W]
  ground_xy = origin[None, None, :] + t_flat[..., None] * direction[None, :, :]  # [Hg, W, 2]
  ground_class = materialize(ground_classes(ground, scene, ground_xy))  # [Hg, W], gathered once
  ground_albedo = jnp.asarray(GROUND_ALBEDO)[ground_class]  # [Hg, W, 3]
  ground_word = _pack_surface(ground_albedo, jnp.asarray(GROUND_SEMANTIC)[ground_class], jnp.zeros_like(ground_class, bool))
  ground_word = jnp.concatenate([jnp.zeros((first_ground_row, width), jnp.int32), ground_word], axis=0)  # [H, W]
  ground_words = jnp.stack([ground_word, jnp.zeros_like(ground_word)], axis=-1)  # [H, W, 2]

  rows = resolve_rows(hits, z0, slope, hit_words, ground_words)  # [H, W]
  is_obj = rows.primitive  # [H, W]
  is_sky = ~is_obj & ~rows.ground
  word = rows.words[..., 0]  # [H, W]
  albedo_px = jnp.stack([((word >> (8 * c)) & 255).astype(jnp.float32) / 255.0 for c in range(3)], axis=-1)  # [H, W, 3]
  semantic_px = (word >> 24) & 7  # [H, W]
  lamp_px = ((word >> 27) & 1) == 1
  flat_face = rows.top_face | rows.ground
  seen_lamp = is_obj & lamp_px & ~rows.top_face  # [H, W] an emissive lamp face
  housing_from_below = is_obj & lamp_px & rows.top_face  # the head's underside
  albedo_obj = jnp.where(housing_from_below[..., None], jnp.asarray(HOUSING_ALBEDO)[None, None, :], albedo_px)
  sun_term = jnp.where(flat_face, jnp.maximum(sun[2], 0.0), (rows.words[..., 1] & 0xFFFF).astype(jnp.float32) / 65535.0)
  facing = jnp.where(flat_face, 0.5, ((rows.words[..., 1] >> 16) & 0xFFFF).astype(jnp.float32) / 65535.0)  # [H, W]
  emissive_px = seen_lamp

  # Labels.
  depth = jnp.where(is_sky, FAR_DEPTH_M, jnp.minimum(rows.t * axial[None, :], FAR_DEPTH_M))  # [H, W] m
  semantics = jnp.where(is_sky | housing_from_below, UNLABELED, semantic_px)  # [H, W]

  # Lighting, haze and rain: per-pixel scalars shared by the 3 channels.
  distance = jnp.where(is_sky, FAR_DEPTH_M, rows.t * jnp.asarray(np.sqrt(1.0 + geo["slope"] ** 2)))  # [H, W] m, ray
  cos_half = math.cos(math.radians(HEADLIGHT_HALF_ANGLE_DEG))
  cone = jnp.asarray(np.clip((geo["direction"][:, 0] - cos_half) / (1.0 - cos_half), 0.0, 1.0)[None, :])  # [1, W]
  headlight = conditions.headlights * 1.3 * cone * facing / (1.0 + (distance / HEADLIGHT_FALLOFF_M) ** 2)  # [H, W]
  wet = 1.0 - 0.35 * conditions.wetness
  light = (conditions.ambient + direct * sun_term + headlight) * jnp.where(rows.ground, wet, 1.0)  # [H, W]
  light = jnp.where(emissive_px, 1.0, light)
  haze = 1.0 - jnp.exp(-conditions.fog_density * jnp.minimum(distance, 300.0))  # [H, W]
  seed = noise_lib.frame_seed(rng)
  bits = noise_lib.hash_bits(seed, (height + 1, width))  # [H + 1, W] uint32, one hash per pixel
  grain = (bits[1:] & 0xFFFF).astype(jnp.float32) / 65536.0 - 0.5  # [H, W] uniform
  drop = ((bits >> 16).astype(jnp.float32) / 65536.0 < 0.012 * conditions.rain).astype(jnp.float32)  # [H + 1, W]
  streak = jnp.maximum(drop[1:], drop[:-1])  # [H, W] drops two rows long
  rain = conditions.rain * (0.12 * grain + 0.3 * streak)  # [H, W] in [-0.06, 0.36]
  elevation = jnp.asarray(np.clip(geo["slope"] / 0.6, 0.0, 1.0))  # [H, W]
  # Store the 3 per-pixel scalars once, packed in one int32 (11 + 10 + 10 bits), so that the RGB
  # fusion does not recompute them per channel.
  packed = materialize(_quantise(light / LIGHT_RANGE, 11) | (_quantise(haze, 10) << 11)
                       | (_quantise((rain + 0.1) / 0.5, 10) << 21))  # [H, W]
  light = ((packed & 2047).astype(jnp.float32) * (LIGHT_RANGE / 2047.0))[..., None]  # [H, W, 1]
  haze = (((packed >> 11) & 1023).astype(jnp.float32) / 1023.0)[..., None]
  rain = (((packed >> 21) & 1023).astype(jnp.float32) * (0.5 / 1023.0) - 0.1)[..., None]

  surface = albedo_obj * light  # [H, W, 3]
  grey = (0.35 + 0.4 * conditions.ambient) * jnp.ones(3)  # [3]
  horizon = conditions.sky_horizon * (1.0 - 0.7 * conditions.cloudiness) + grey * (0.7 * conditions.cloudiness)  # [3]
  zenith = conditions.sky_zenith * (1.0 - 0.7 * conditions.cloudiness) + grey * (0.7 * conditions.cloudiness)
  sky = horizon[None, None, :] + (zenith - horizon)[None, None, :] * elevation[..., None]  # [H, W, 3]
  fog_colour = conditions.sky_horizon * (1.0 - conditions.cloudiness) + grey * conditions.cloudiness  # [3]
  colour = jnp.where(is_sky[..., None], sky, surface)  # [H, W, 3]
  colour = colour * (1.0 - haze) + fog_colour[None, None, :] * haze
  colour = colour * (1.0 - 0.25 * conditions.rain) + rain
  image = jnp.clip(colour, 0.0, 1.0)
  return CameraFrame(image=image, depth=depth, semantics=semantics.astype(jnp.int32))


def downsample_labels(depth: jax.Array, semantics: jax.Array, stride: int) -> tuple[jax.Array, jax.Array]:
  """Labels at image / stride: the pixel at offset stride // 2 of each block.

  Args:
    depth: [..., H, W]; semantics: [..., H, W].

  Returns:
    (depth [..., H / stride, W / stride], semantics [..., H / stride, W / stride]).
  """
  if stride == 1:
    return depth, semantics
  o = stride // 2
  return depth[..., o::stride, o::stride], semantics[..., o::stride, o::stride]
