"""TransFuser 2022 (Chitta et al., the released `transFuser` backbone) and its early-fusion relatives.

    image [B,H,W,3] --stem--s1--+      +--s2--+      +--s3--+      +--s4--+      +--1x1 F--> [B,H/32,W/32,F] --+
                                | fuse |      | fuse |      | fuse |      | fuse |                              GAP, sum
    LiDAR + target [B,S,S,c+1] --s1--+  +--s2--+      +--s3--+      +--s4--+      +--1x1 F--> [B,S/32,S/32,F] --+
                                                                                          |                     |
                                                                             top-down FPN |           join MLP -> GRU -> waypoints
                                                                             BEV map, CenterNet      depth, semantics (image map)

Both branches run all four RegNetY stages (paper: widths 72, 216, 576,
1512, depths 2, 5, 13, 1; stem 32, group width 24, SE 0.25; GroupNorm as
MaskFuser). After each stage `model.early_fusion` fuses the two maps:

* 'plain': TransFuser's GPT at the stage's width (`mfjax.layers.GPTFusion`:
  anchors 5 x 22 and 8 x 8, `gpt_layers` = 4 layers, 4 heads, MLP x4,
  learned positional embedding, dropout 0.1), upsampled back and added;
* 'mbt': MBT attention between every CNN block (the paper's 'MBT + CNN'
  ablation row); stages 1-2 use MaskFuser's two polar grids, stages 3-4
  `deep_mbt_depth_fractions` / `deep_mbt_depth_bins` with stage 2's columns;
* 'none': Late TransFuser (no exchange before the pooled sum).

The target point is drawn into the LiDAR input as an extra channel
(`target_point_bev`, TransFuser's `use_target_point_image`). After stage 4
both maps go through a 1x1 conv to `feature_dim` (512), are globally
average-pooled and summed; the `join` MLP (512 -> 256 -> 128 -> 64) gives
the GRU's hidden state (`JoinGRU`). Depth and semantics decode the image
map; the BEV segmentation and CenterNet read the LiDAR branch's top-down
decoder (1x1 conv to `head_channels`, then bilinear 2x + 1x1 conv + ReLU
until `bev_label_size`). With `modalities='camera'` the LiDAR branch reads
a fixed coordinate grid plus the target channel (Latent TransFuser).

`TransFuser(config)(inputs, mask_ratio=0.0, reconstruct=False)` returns
`(Predictions, aux)` like `MaskFuser`; it has no tokens to mask, so
mask_ratio must be 0 and reconstruct False. aux: 'image_stage{1..4}',
'bev_stage{1..4}' (after fusion), 'fusion_tokens_stage{i}' (GPT only),
'image_features', 'bev_features' (after the 1x1 convs), 'fused' [B, F],
'bev_top_down' [B, s, s, head_channels].
"""

from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import Config, LidarConfig
from mfjax.geometry.bev import metres_to_cells
from mfjax.layers import polar as polar_ops
from mfjax.layers.gpt import GPTFusion
from mfjax.layers.mbt import MBTAttention
from mfjax.models.backbone import RegNetStage, Stem
from mfjax.models.heads import CenterNetHead, JoinGRU, PerceptionDecoder, _upsample_count
from mfjax.models.lidar_encoder import LidarEncoder
from mfjax.models.maskfuser import check_inputs, coordinate_grid, polar_grids
from mfjax.types import Predictions, SensorInput

NUM_STAGES = 4
TRUNK_STRIDE = 32  # stem 2 x four stride-2 stages
# TransFuser draws the target point as a ring of radius 5 px and thickness 3 px at 8 px/m.
TARGET_RADIUS_M = 5.0 / 8.0
TARGET_HALF_THICKNESS_M = 1.5 / 8.0


def target_point_bev(target_point: jax.Array, lidar: LidarConfig) -> jax.Array:
  """TransFuser's target-point channel: a ring around the target point on the LiDAR BEV grid.

  Args:
    target_point: [B, 2] m, vehicle frame (x forward, y left).
    lidar: the BEV grid (LiDAR frame, origin lidar.position[0] m ahead of the vehicle's).

  Returns:
    [B, S, S, 1] float32: 1 on cells whose centre lies within
    TARGET_RADIUS_M +- max(TARGET_HALF_THICKNESS_M, half a cell) of the target
    point, 0 elsewhere. A target beyond the grid is drawn at the nearest grid
    edge point (TransFuser clips the pixel).
  """
  size = lidar.bev_size
  x = target_point[:, 0] - lidar.position[0]  # [B] m, LiDAR frame
  y = target_point[:, 1]  # [B] m
  row, col = metres_to_cells(lidar, x, y, size, xp=jnp)  # [B] continuous cells
  row, col = jnp.clip(row, 0.0, size), jnp.clip(col, 0.0, size)
  centres = np.arange(size, dtype=np.float32) + 0.5  # [S]
  cell_m = 1.0 / lidar.pixels_per_meter
  dr = (centres[None, :, None] - row[:, None, None]) * cell_m  # [B, S, 1] m
  dc = (centres[None, None, :] - col[:, None, None]) * cell_m  # [B, 1, S] m
  distance = jnp.sqrt(dr * dr + dc * dc)  # [B, S, S] m
  half = max(TARGET_HALF_THICKNESS_M, 0.5 * cell_m)
  ring = jnp.abs(distance - TARGET_RADIUS_M) <= half  # [B, S, S]
  return ring.astype(jnp.float32)[..., None]


def stage_shapes(config: Config) -> list[tuple[tuple[int, int], tuple[int, int], int]]:
  """Per stage: (image map hw, BEV map hw, channels); paper ((40, 176), (64, 64), 72) ... ((5, 22), (8, 8), 1512)."""
  m, cam, s = config.model, config.camera, config.lidar.bev_size
  widths = (*m.stage_widths, *m.deep_stage_widths)
  return [((cam.height // 2 ** (i + 2), cam.width // 2 ** (i + 2)), (s // 2 ** (i + 2),) * 2, widths[i]) for i in range(NUM_STAGES)]


def transfuser_polar_grids(config: Config) -> tuple[polar_ops.PolarGrid, ...]:
  """The polar grids of MBT at the four stages: MaskFuser's two, then `deep_mbt_*` with stage 2's columns."""
  m = config.model
  deep = tuple(
      polar_ops.stage_polar_grid(m.max_depth, m.deep_mbt_depth_fractions[i], m.deep_mbt_depth_bins[i], m.mbt_polar_columns[1])
      for i in range(2)
  )
  return (*polar_grids(config), *deep)


class TransFuser(nn.Module):
  """TransFuser 2022 and its per-stage-fusion relatives; see the module docstring."""

  config: Config

  def _stage_kwargs(self, stage: int) -> dict[str, Any]:
    m = self.config.model
    return dict(
        width=(*m.stage_widths, *m.deep_stage_widths)[stage],
        depth=(*m.stage_depths, *m.deep_stage_depths)[stage],
        group_width=m.group_width,
        se_ratio=m.se_ratio,
        norm_groups=m.norm_groups,
        stride=2,
        grouped_conv=m.grouped_conv,
        dtype=jnp.dtype(m.dtype),
    )

  def _fuse(self, stage: int, image: jax.Array, bev: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    m, dtype = self.config.model, jnp.dtype(self.config.model.dtype)
    if m.early_fusion == "plain":
      image, bev, aux = GPTFusion(
          image_anchors=m.gpt_image_anchors,
          bev_anchors=m.gpt_bev_anchors,
          num_layers=m.gpt_layers,
          num_heads=m.gpt_heads,
          mlp_ratio=m.mlp_ratio,
          dropout=m.gpt_dropout,
          dtype=dtype,
          name=f"transformer{stage + 1}",
      )(image, bev)
      return image, bev, {"fusion_tokens": aux["tokens"]}
    if m.early_fusion == "mbt":
      return MBTAttention(
          camera=self.config.camera,
          lidar=self.config.lidar,
          grid=transfuser_polar_grids(self.config)[stage],
          dim=m.mbt_dim,
          num_heads=m.mbt_heads,
          column_layers=m.mbt_column_layers,
          decoder_layers=m.mbt_decoder_layers,
          fusion_layers=m.mbt_fusion_layers,
          fusion_grid=m.mbt_fusion_grid[stage] if stage < 2 else 0,
          mlp_ratio=m.mlp_ratio,
          dtype=dtype,
          name=f"mbt{stage + 1}",
      )(image, bev)
    return image, bev, {}

  @nn.compact
  def __call__(
      self,
      inputs: SensorInput,
      mask_ratio: float = 0.0,
      reconstruct: bool = False,
      mask_noise: Optional[jax.Array] = None,
  ) -> tuple[Predictions, dict]:
    cfg, m = self.config, self.config.model
    dtype = jnp.dtype(m.dtype)
    if m.architecture != "transfuser":
      raise ValueError(f"TransFuser got model.architecture={m.architecture!r}; build it with mfjax.models.build_model(config)")
    check_inputs(inputs, cfg)
    if mask_ratio != 0.0 or reconstruct or mask_noise is not None:
      raise ValueError("token masking and reconstruction need a ViT late fusion; TransFuser pools and sums its CNN maps")
    b = inputs.batch_size
    aux: dict = {}

    image = inputs.image.astype(dtype) * 2.0 - 1.0  # [B, H, W, 3] in [-1, 1]
    if m.modalities == "camera":
      lidar = coordinate_grid(cfg, b).astype(dtype)  # [B, S, S, 2]
    else:
      lidar = LidarEncoder(cfg, name="lidar_encoder")(inputs.lidar_bev, inputs.lidar_points, inputs.lidar_valid)  # [B, S, S, c]
    if m.target_point_channel:
      lidar = jnp.concatenate([lidar, target_point_bev(inputs.target_point, cfg.lidar).astype(lidar.dtype)], axis=-1)  # [B, S, S, c+1]
    image = Stem(m.stem_width, m.norm_groups, dtype=dtype, name="image_stem")(image)  # [B, H/2, W/2, stem]
    lidar = Stem(m.stem_width, m.norm_groups, dtype=dtype, name="lidar_stem")(lidar)  # [B, S/2, S/2, stem]
    for stage in range(NUM_STAGES):
      image = RegNetStage(**self._stage_kwargs(stage), name=f"image_stage{stage + 1}")(image)  # [B, H/2^(i+2), W/2^(i+2), w_i]
      lidar = RegNetStage(**self._stage_kwargs(stage), name=f"lidar_stage{stage + 1}")(lidar)  # [B, S/2^(i+2), S/2^(i+2), w_i]
      image, lidar, fusion_aux = self._fuse(stage, image, lidar)
      aux[f"image_stage{stage + 1}"], aux[f"bev_stage{stage + 1}"] = image, lidar
      for key, value in fusion_aux.items():
        aux[f"{key}_stage{stage + 1}"] = value
    image = nn.Conv(m.feature_dim, (1, 1), dtype=dtype, name="image_project")(image)  # [B, H/32, W/32, F]
    lidar = nn.Conv(m.feature_dim, (1, 1), dtype=dtype, name="lidar_project")(lidar)  # [B, S/32, S/32, F]
    aux["image_features"], aux["bev_features"] = image, lidar
    fused = image.mean(axis=(1, 2)) + lidar.mean(axis=(1, 2))  # [B, F]
    aux["fused"] = fused
    waypoints = JoinGRU(m.num_waypoints, m.join_widths, dtype=dtype, name="waypoint_head")(fused, inputs.target_point)  # [B, T, 2]

    # Image heads on the stage-4 image map.
    out_hw = (cfg.camera.height // m.perception_stride, cfg.camera.width // m.perception_stride)
    depth = PerceptionDecoder(m.head_channels, 1, out_hw, sigmoid=True, dtype=dtype, name="depth_head")(image)[..., 0]
    semantics = PerceptionDecoder(m.head_channels, m.num_semantic_classes, out_hw, dtype=dtype, name="semantic_head")(image)

    # LiDAR top-down decoder (TransFuser's FPN top_down): the finest level feeds the BEV heads.
    conv = lambda features, kernel, name: nn.Conv(features, (kernel, kernel), padding="SAME", dtype=dtype, name=name)
    top = nn.relu(conv(m.head_channels, 1, "top_down_lateral")(lidar))  # [B, S/32, S/32, C]
    bev_hw = (m.bev_label_size, m.bev_label_size)
    for i in range(_upsample_count(top.shape[1:3], bev_hw)):
      _, h, w, c = top.shape
      top = jax.image.resize(top, (b, 2 * h, 2 * w, c), method="bilinear")  # [B, 2h, 2w, C]
      top = nn.relu(conv(m.head_channels, 1, f"top_down_{i}")(top))
    if tuple(top.shape[1:3]) != bev_hw:
      top = jax.image.resize(top, (b, *bev_hw, top.shape[-1]), method="bilinear")  # [B, s, s, C]
    aux["bev_top_down"] = top
    bev = conv(m.num_bev_classes, 1, "bev_head_out")(nn.relu(conv(m.head_channels, 3, "bev_head_conv")(top)))  # [B, s, s, 3]
    detection = CenterNetHead(m.head_channels, m.num_yaw_bins, dtype=dtype, name="detection_head")(top)
    return Predictions(waypoints=waypoints, depth=depth, semantics=semantics, bev=bev.astype(jnp.float32), **detection), aux
