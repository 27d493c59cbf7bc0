"""All sensors of one frame, the env's observation hook, and the model batch.

    sensors = SensorConfig(get_config("cpu"))
    frame = render_frame(scene, ground, conditions, rng, sensors)      # SensorFrame, one env
    env = DrivingEnv("cpu", observation_fn=make_observation_fn(sensors, world_config))
    env = LabelsToInfo(create_env(...))                                 # outermost: labels -> info
    inputs, labels = to_model_batch(state.obs, state.info, config)      # SensorInput, Labels
    inputs = model_inputs(obs)                                          # SensorInput of observations alone

Observation keys (brax convention, 'pixels/...' for images; one env):
  'pixels/camera' [H, W, 3] float32 in [0, 1], 'lidar/bev' [S, S, 2],
  'lidar/points' [P, 4] (LiDAR frame), 'lidar/valid' [P] bool, 'speed' [1] m/s,
  'target_point' [2] m (vehicle frame), 'command' [] int32.
Label keys (moved to info by `LabelsToInfo`): 'labels/depth' [h, w] metric m
(optical-axis depth, not yet scaled), 'labels/semantics' [h, w] int32,
'labels/bev' [s, s] int32, 'labels/heatmap', 'labels/yaw_class',
'labels/box_regression', 'labels/center_mask' (CenterNet, [s, s, ...]),
'labels/conditions' [] int32 (weather * 6 + daylight). The expert's
waypoints are the sim's info['expert_waypoints'].

Weather and light per episode: the sim's `WorldState` has no weather field,
so the episode's preset (one of 36) is drawn from an episode key derived from
the episode's random draws (town, route and the light clock offset, fixed
from reset to the end). Per-frame noise keys fold in world.step. With
`SensorConfig.conditions` set, every episode uses that preset.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from mfjax.configs import Config
from mfjax.sensors import augment
from mfjax.sensors import conditions as conditions_lib
from mfjax.sensors.bev_labels import bev_semantic_map, vehicle_targets
from mfjax.sensors.camera import downsample_labels, render_camera, scene_primitives
from mfjax.sensors.damage import mask_patches
from mfjax.sensors.from_world import SceneBudget, ground_map, scene_from_world
from mfjax.sensors.lidar import LidarScanConfig, default_scan, lidar_bev, scan_lidar
from mfjax.sensors.scene import GroundMap, Scene
from mfjax.types import Labels, SensorInput

LABEL_PREFIX = "labels/"


@dataclasses.dataclass(frozen=True)
class SensorConfig:
  """Everything the sensors need (static, hashable)."""

  config: Config  # camera rig, LiDAR grid and point budget, label sizes
  scan: Optional[LidarScanConfig] = None  # None: default_scan(config.lidar)
  budget: SceneBudget = SceneBudget()
  camera_max_hits: int = 7  # primitives kept per image column (at most 7)
  bev_max_samples: int = 4  # ground samples per BEV-label cell side
  conditions: Optional[int] = None  # fixed preset index in [0, 36), None = per episode
  damage_ratio: float = 0.0  # sensor damage: fraction of patches blanked (0 = off)
  damage_mode: str = "episode"  # 'frame' or 'episode'

  @property
  def lidar_scan(self) -> LidarScanConfig:
    return self.scan or default_scan(self.config.lidar)


@flax.struct.dataclass
class SensorFrame:
  """One frame of every sensor and label (add a batch axis with vmap)."""

  image: jax.Array  # [H, W, 3] float32 in [0, 1]
  lidar_bev: jax.Array  # [S, S, 2] float32 in [0, 1]
  points: jax.Array  # [P, 4] x, y, z m (LiDAR frame), intensity
  points_valid: jax.Array  # [P] bool
  depth: jax.Array  # [h, w] m, optical-axis depth
  semantics: jax.Array  # [h, w] int32 in [0, 7)
  bev: jax.Array  # [s, s] int32 in [0, 3)
  heatmap: jax.Array  # [s, s] float32
  yaw_class: jax.Array  # [s, s] int32
  box_regression: jax.Array  # [s, s, 5]
  center_mask: jax.Array  # [s, s] float32


def render_frame(scene: Scene, ground: GroundMap, conditions: conditions_lib.Conditions, rng: jax.Array,
                 sensors: SensorConfig, lidar_rotation: Optional[jax.Array] = None) -> SensorFrame:
  """Camera + labels + LiDAR + BEV labels of one scene (jittable; vmap over scene, conditions, rng).

  `lidar_rotation` ([] rad, may be traced): TransFuser's rotation
  augmentation (`mfjax.sensors.augment`). The LiDAR points (and so the
  histogram), the BEV map and the CenterNet targets are those of the scene
  turned by that angle about the LiDAR mount; the camera and its labels are
  not changed. None renders exactly as without augmentation.
  """
  config = sensors.config
  rng_camera, rng_lidar = jax.random.split(rng)
  primitives = scene_primitives(scene)
  camera = render_camera(scene, ground, conditions, rng_camera, config.camera, sensors.camera_max_hits, primitives)
  depth, semantics = downsample_labels(camera.depth, camera.semantics, config.model.perception_stride)
  scan = scan_lidar(scene, ground, rng_lidar, config.lidar, sensors.lidar_scan, primitives)
  label_scene = scene
  if lidar_rotation is not None:
    scan = scan.replace(points=augment.rotate_points(scan.points, lidar_rotation))
    label_scene = augment.rotate_scene(scene, lidar_rotation, config.lidar.position[:2])
  size = config.model.bev_label_size
  targets = vehicle_targets(label_scene, config.lidar, size, config.model.num_yaw_bins)
  return SensorFrame(
      image=camera.image, lidar_bev=lidar_bev(scan, config.lidar), points=scan.points, points_valid=scan.valid,
      depth=depth, semantics=semantics,
      bev=bev_semantic_map(label_scene, ground, config.lidar, size, sensors.bev_max_samples),
      heatmap=targets.heatmap, yaw_class=targets.yaw_class, box_regression=targets.box_regression,
      center_mask=targets.center_mask)


def episode_key(world) -> jax.Array:
  """A key that is constant within an episode: from its town, route and random light-clock offset."""
  bits = jax.lax.bitcast_convert_type(jnp.asarray(world.clock_offset, jnp.float32), jnp.uint32)
  key = jax.random.fold_in(jax.random.PRNGKey(20221), bits)
  return jax.random.fold_in(jax.random.fold_in(key, world.town), world.route)


def make_sensor_fn(sensors: SensorConfig, world_config):
  """(world, towns, conditions=None) -> (observation dict, label dict) of one env; keys in the module docstring.

  `conditions` ([] int32 in [0, 36), may be traced) overrides the weather x
  daylight preset of the frame (closed-loop suites give each route its own);
  None uses `sensors.conditions`, or the episode's draw when that is None.
  `lidar_rotation` ([] rad, may be traced) renders the LiDAR side of the
  frame rotated (`render_frame`) and turns the target point with it.
  """
  from mfjax.sim.env import target_point_ego  # the sim's ego-frame target point

  config = sensors.config
  patch_px = config.model.token_px

  def sensor_fn(world, towns, conditions=None, lidar_rotation=None) -> tuple[dict, dict]:
    scene = scene_from_world(world, towns, world_config, sensors.budget)
    ground = ground_map(towns, world_config)
    key = episode_key(world)
    key_conditions, key_damage, key_noise = jax.random.split(key, 3)
    if conditions is not None:
      index = jnp.asarray(conditions, jnp.int32)
    elif sensors.conditions is None:
      index = jax.random.randint(key_conditions, (), 0, conditions_lib.NUM_CONDITIONS)
    else:
      index = jnp.asarray(sensors.conditions, jnp.int32)
    frame = render_frame(scene, ground, conditions_lib.select_conditions(index),
                         jax.random.fold_in(key_noise, world.step), sensors, lidar_rotation)
    target_point = target_point_ego(world)
    if lidar_rotation is not None:
      target_point = augment.rotate_about(target_point, lidar_rotation, config.lidar.position[:2])
    image, bev = frame.image, frame.lidar_bev
    if sensors.damage_ratio > 0.0:
      image, bev, _, _ = mask_patches(key_damage, image, bev, sensors.damage_ratio, patch_px, sensors.damage_mode,
                                      world.step)
    obs = {"pixels/camera": image, "lidar/bev": bev, "lidar/points": frame.points, "lidar/valid": frame.points_valid,
           "speed": world.ego.speed[None], "target_point": target_point, "command": world.progress.command}
    labels = {"depth": frame.depth, "semantics": frame.semantics, "bev": frame.bev, "heatmap": frame.heatmap,
              "yaw_class": frame.yaw_class, "box_regression": frame.box_regression,
              "center_mask": frame.center_mask, "conditions": index}
    return obs, labels

  return sensor_fn


def make_observation_fn(sensors: SensorConfig, world_config, with_labels: bool = True):
  """The env's observation hook: (world, towns) -> dict.

  With `with_labels`, the labels ride along as 'labels/...' keys; wrap the
  env (outermost) in `LabelsToInfo` to move them into info.
  """
  sensor_fn = make_sensor_fn(sensors, world_config)

  def observation_fn(world, towns) -> dict:
    obs, labels = sensor_fn(world, towns)
    if with_labels:
      obs.update({LABEL_PREFIX + name: value for name, value in labels.items()})
    return obs

  return observation_fn


class LabelsToInfo(Wrapper):
  """Moves the 'labels/...' observation keys into info (apply outermost, after auto-reset)."""

  @staticmethod
  def _move(state: State) -> State:
    obs, info = dict(state.obs), dict(state.info)
    for key in [k for k in obs if k.startswith(LABEL_PREFIX)]:
      info[key] = obs.pop(key)
    return state.replace(obs=obs, info=info)

  def reset(self, rng: jax.Array) -> State:
    return self._move(self.env.reset(rng))

  def step(self, state: State, action: jax.Array) -> State:
    return self._move(self.env.step(state, action))


def model_inputs(obs: dict) -> SensorInput:
  """Observations (keys in the module docstring, leaves [...] or [B, ...]) -> the network's `SensorInput`."""
  return SensorInput(image=obs["pixels/camera"], lidar_bev=obs["lidar/bev"], target_point=obs["target_point"],
                     lidar_points=obs["lidar/points"], lidar_valid=obs["lidar/valid"])


def to_model_batch(obs: dict, info: dict, config: Config) -> tuple[SensorInput, Labels]:
  """A batch of observations and infos ([B, ...] leaves) -> the model's `SensorInput` and `Labels`.

  The inputs are `model_inputs(obs)`; depth labels are scaled to [0, 1] by
  loss.depth_max (clipped); waypoints are the expert's (info['expert_waypoints']).
  """
  p = LABEL_PREFIX
  inputs = model_inputs(obs)
  depth = jnp.clip(info[p + "depth"] / config.loss.depth_max, 0.0, 1.0)
  labels = Labels(waypoints=info["expert_waypoints"], depth=depth, semantics=info[p + "semantics"],
                  bev=info[p + "bev"], heatmap=info[p + "heatmap"], yaw_class=info[p + "yaw_class"],
                  box_regression=info[p + "box_regression"], center_mask=info[p + "center_mask"])
  return inputs, labels

