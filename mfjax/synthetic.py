"""Synthetic batches with the right shapes, ranges and label structure.

For tests, benchmarks and the model demo before the driving world and sensors
feed real frames. Labels are self-consistent (CenterNet targets are rendered
from the same random boxes, waypoints run towards the target point), but the
images are noise: nothing here claims to be a driving scene.

The three generators are jitted (the config and batch size static): one
compile per (config, batch size) in a process, where eager dispatch would
compile each of their ~100 ops on its own.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mfjax.configs import Config
from mfjax.encodings import draw_centernet_targets
from mfjax.types import Labels, SensorInput

MAX_BOXES = 8


def smooth_field(rng: jax.Array, shape: tuple[int, ...], channels: int, cells: int = 4) -> jax.Array:
  """[*shape, channels] low-frequency noise: a cells x cells random grid, bilinearly upsampled."""
  lead, (h, w) = shape[:-2], shape[-2:]
  coarse = jax.random.normal(rng, (*lead, cells, cells, channels))
  return jax.image.resize(coarse, (*lead, h, w, channels), method="bilinear")


@functools.partial(jax.jit, static_argnums=(1, 2))
def random_sensor_input(rng: jax.Array, config: Config, batch_size: int) -> SensorInput:
  """A [batch_size] SensorInput: uniform image, sparse BEV histogram, points, target point."""
  k_image, k_bev, k_points, k_target = jax.random.split(rng, 4)
  cam, lid = config.camera, config.lidar
  image = jax.random.uniform(k_image, (batch_size, cam.height, cam.width, 3))  # [B, H, W, 3]
  counts = jax.random.poisson(k_bev, 0.3, (batch_size, lid.bev_size, lid.bev_size, 2))
  lidar_bev = jnp.minimum(counts, lid.histogram_max_count) / lid.histogram_max_count  # [B, S, S, 2]
  r = lid.range_m
  low = jnp.array([0.0, -r / 2, -lid.position[2], 0.0])
  high = jnp.array([r, r / 2, 1.0, 1.0])
  points = jax.random.uniform(k_points, (batch_size, lid.max_points, 4), minval=low, maxval=high)  # [B, P, 4]
  target = jax.random.uniform(k_target, (batch_size, 2), minval=jnp.array([7.5, -10.0]), maxval=jnp.array([30.0, 10.0]))
  return SensorInput(
      image=image.astype(jnp.float32),
      lidar_bev=lidar_bev.astype(jnp.float32),
      target_point=target,
      lidar_points=points,
      lidar_valid=jnp.ones((batch_size, lid.max_points), bool),
  )


@functools.partial(jax.jit, static_argnums=1)
def random_labels(rng: jax.Array, config: Config, inputs: SensorInput) -> Labels:
  """Labels for `inputs`: waypoints towards the target point, smooth random maps, CenterNet targets of random boxes."""
  b = inputs.batch_size
  m, lid = config.model, config.lidar
  h, w = config.camera.height // m.perception_stride, config.camera.width // m.perception_stride
  s = m.bev_label_size
  k_depth, k_sem, k_bev, k_boxes, k_valid, k_speed = jax.random.split(rng, 6)
  steps = jnp.arange(1, m.num_waypoints + 1, dtype=jnp.float32)[None, :, None] / m.num_waypoints  # [1, T, 1]
  speed = jax.random.uniform(k_speed, (b, 1, 1), minval=0.2, maxval=0.6)
  waypoints = speed * steps * inputs.target_point[:, None, :]  # [B, T, 2]
  r = lid.range_m
  boxes = jax.random.uniform(
      k_boxes,
      (b, MAX_BOXES, 5),
      minval=jnp.array([2.0, -r / 2 + 2, 3.5, 1.6, -jnp.pi]),
      maxval=jnp.array([r - 2, r / 2 - 2, 5.0, 2.2, jnp.pi]),
  )  # [B, K, 5] x, y, length, width, yaw
  valid = jax.random.bernoulli(k_valid, 0.5, (b, MAX_BOXES))  # [B, K]
  targets = jax.vmap(lambda bx, v: draw_centernet_targets(bx, v, lid, s, m.num_yaw_bins))(boxes, valid)
  return Labels(
      waypoints=waypoints,
      depth=jax.nn.sigmoid(smooth_field(k_depth, (b, h, w), 1)[..., 0]),
      semantics=jnp.argmax(smooth_field(k_sem, (b, h, w), m.num_semantic_classes), axis=-1).astype(jnp.int32),
      bev=jnp.argmax(smooth_field(k_bev, (b, s, s), m.num_bev_classes), axis=-1).astype(jnp.int32),
      heatmap=targets.heatmap,
      yaw_class=targets.yaw_class,
      box_regression=targets.box_regression,
      center_mask=targets.center_mask,
  )


@functools.partial(jax.jit, static_argnums=(1, 2))
def random_batch(rng: jax.Array, config: Config, batch_size: int) -> tuple[SensorInput, Labels]:
  """(inputs, labels) for `batch_size` synthetic frames."""
  k_inputs, k_labels = jax.random.split(rng)
  inputs = random_sensor_input(k_inputs, config, batch_size)
  return inputs, random_labels(k_labels, config, inputs)
