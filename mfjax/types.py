"""Pytrees that cross function boundaries: the model's inputs, labels and predictions.

Shapes use these letters: B batch, H x W the stitched camera image, S the LiDAR
BEV grid side, P LiDAR points, T waypoints, h x w the perception-head output
(image / model.perception_stride), s the BEV label grid side
(model.bev_label_size), N tokens, D token width.
"""

from __future__ import annotations

from typing import Optional

import flax.struct
import jax


@flax.struct.dataclass
class SensorInput:
  """What the network sees at one time step."""

  image: jax.Array  # [B, H, W, 3] float32 in [0, 1], stitched range view
  lidar_bev: jax.Array  # [B, S, S, 2] float32 in [0, 1], TransFuser histogram (below, above split)
  target_point: jax.Array  # [B, 2] m, vehicle frame (x forward, y left)
  lidar_points: Optional[jax.Array] = None  # [B, P, 4] x, y, z (m, LiDAR frame), intensity
  lidar_valid: Optional[jax.Array] = None  # [B, P] bool, False for padding points

  @property
  def batch_size(self) -> int:
    return self.image.shape[0]

  def for_encoder(self, lidar_encoder: str) -> "SensorInput":
    """The inputs `lidar.encoder` reads: without the raw points unless it is 'pillars' (the rest read `lidar_bev`).

    In-loop frames and synthetic training batches go through it, so an
    offline and an in-loop update of one config are the same program.
    """
    return self if lidar_encoder == "pillars" else self.replace(lidar_points=None, lidar_valid=None)


@flax.struct.dataclass
class Labels:
  """Supervision for one time step (expert waypoints and perception labels)."""

  waypoints: jax.Array  # [B, T, 2] m, vehicle frame, 0.5 s apart
  depth: jax.Array  # [B, h, w] float32 in [0, 1]: metric depth / loss.depth_max, clipped
  semantics: jax.Array  # [B, h, w] int32 in [0, 7)
  bev: jax.Array  # [B, s, s] int32 in [0, 3): other, road, lane marking
  heatmap: jax.Array  # [B, s, s] float32 in [0, 1], CenterNet Gaussian target
  yaw_class: jax.Array  # [B, s, s] int32 in [0, num_yaw_bins), valid at centres
  box_regression: jax.Array  # [B, s, s, 5] size (2, m), offset (2, cells), yaw residual (1, rad)
  center_mask: jax.Array  # [B, s, s] float32, 1 at object-centre cells


@flax.struct.dataclass
class Predictions:
  """Everything MaskFuser predicts. Fields a configuration does not produce are None."""

  waypoints: jax.Array  # [B, T, 2] m, vehicle frame
  depth: jax.Array  # [B, h, w] in [0, 1] (sigmoid)
  semantics: jax.Array  # [B, h, w, 7] logits
  bev: jax.Array  # [B, s, s, 3] logits
  heatmap: jax.Array  # [B, s, s] logits (sigmoid gives the centre probability)
  yaw_class: jax.Array  # [B, s, s, num_yaw_bins] logits
  box_regression: jax.Array  # [B, s, s, 5]
  # [B, N_image, (8p)^2 * 3] camera pixels per token ([B, N_image, D] with model.reconstruction_target='tokens')
  reconstruction_image: Optional[jax.Array] = None
  # [B, N_bev, (8p)^2 * 2] BEV histogram per token ([B, N_bev, D] with model.reconstruction_target='tokens')
  reconstruction_lidar: Optional[jax.Array] = None
