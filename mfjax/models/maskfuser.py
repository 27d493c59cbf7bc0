"""MaskFuser: hybrid camera-LiDAR fusion with masked cross-modal pretraining (paper Sec. III).

    image [B,H,W,3] --stem--stage1--+        +--stage2--+        +--1x1--> [B,H/8,W/8,F] --patch 4--> image tokens
                                    | fusion |          | fusion |
    LiDAR [B,S,S,c] --stem--stage1--+        +--stage2--+        +--1x1--> [B,S/8,S/8,F] --patch 4--> BEV tokens

    tokens + PE + SE --(MAE masking)--> shared ViT --restore--> heads (waypoints, depth, semantics, BEV, CenterNet)
                                                 \\--> MAE decoder --> reconstruction of camera pixels and LiDAR BEV
                                                                   \\-> heads (when reconstructing)

Early fusion ('none' | 'plain' | 'mbt') and late fusion ('cnn' | 'vit_separate' |
'vit_shared' | 'swin_separate') are config switches (the paper's ablation
table, Table III). TransFuser itself, with four stages, is
`mfjax.models.TransFuser`; `mfjax.models.build_model(config)` picks the
network of `config.model.architecture`. `modalities='camera'` is the
image-only variant: its LiDAR branch reads a fixed coordinate grid.

`MaskFuser(config)(inputs, mask_ratio=0.0, reconstruct=False)` returns
`(Predictions, aux)`. mask_ratio = 0 is the driving mode; mask_ratio > 0 needs
the 'masking' rng (`apply(..., rngs={'masking': key})`) or explicit
`mask_noise` [B, N] (per-sample noise, as the data-parallel train step passes). `token_keep` [B, N]
bool (True = visible) instead masks a per-sample set of tokens with the ratio
left traced, for test-time token damage (`mfjax.sensors.damage.token_keep`):
the encoder then attends only to visible tokens, which gives MAE's output
for that set. `reconstruct=True`
runs the MAE decoder (pretraining): the perception heads then read the
decoder's restored tokens, and the reconstruction fields are filled (raw
sensor patches, or the tokens themselves with `model.reconstruction_target`
= 'tokens').
"""

from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import Config
from mfjax.encodings.tokens import num_tokens, token_grids
from mfjax.layers import polar as polar_ops
from mfjax.layers.mbt import MBTAttention
from mfjax.layers.patches import patchify
from mfjax.layers.plain_fusion import PlainFusion
from mfjax.layers.swin import MaskedSwin
from mfjax.layers.tokens import PatchEmbed, PositionSegmentEmbedding
from mfjax.layers.vit import MAEDecoder, MaskedViT
from mfjax.models.backbone import RegNetStage, Stem, stage_kwargs
from mfjax.models.heads import CenterNetHead, PerceptionDecoder, ReconstructionHead, WaypointGRU
from mfjax.models.lidar_encoder import LidarEncoder
from mfjax.types import Predictions, SensorInput

def polar_grids(config: Config) -> tuple[polar_ops.PolarGrid, polar_ops.PolarGrid]:
  """The polar grids of the two MBT stages (paper: 25 x 176 over 0-20 m, 13 x 176 over 20-30.4 m)."""
  m = config.model
  return tuple(
      polar_ops.stage_polar_grid(m.max_depth, m.mbt_depth_fractions[i], m.mbt_depth_bins[i], m.mbt_polar_columns[i])
      for i in range(2)
  )


def check_inputs(inputs: SensorInput, config: Config) -> None:
  """Raises ValueError naming the field when shapes or dtypes do not fit `config` (trace-time).

  Concrete (not traced) inputs are also checked by value: images and BEV
  histograms must lie in [0, 1] (not 0-255) and target points be finite.
  Inside `jit` only shapes and dtypes can be checked; a non-finite target
  point then gives NaN waypoints instead of plausible ones (see __call__).
  """
  for name in ("image", "target_point"):
    value = getattr(inputs, name, None)
    if value is None or not hasattr(value, "shape"):
      raise ValueError(f"inputs.{name} is missing or not an array (got {type(value).__name__})")
  b = inputs.image.shape[0]
  cam, lid = config.camera, config.lidar
  expected = {"image": (b, cam.height, cam.width, 3), "target_point": (b, 2)}
  if config.model.modalities == "camera_lidar":
    if lid.encoder == "histogram" or inputs.lidar_bev is not None:
      expected["lidar_bev"] = (b, lid.bev_size, lid.bev_size, 2)
    if lid.encoder == "pillars":
      if inputs.lidar_points is None:
        raise ValueError("lidar.encoder='pillars' needs inputs.lidar_points [B, P, 4]")
      if inputs.lidar_points.ndim != 3 or inputs.lidar_points.shape[0] != b or inputs.lidar_points.shape[2] != 4:
        raise ValueError(f"inputs.lidar_points must be [B={b}, P, 4], got {inputs.lidar_points.shape}")
  for name, shape in expected.items():
    value = getattr(inputs, name)
    if value is None:
      raise ValueError(f"inputs.{name} is missing; expected shape {shape}")
    if tuple(value.shape) != shape:
      raise ValueError(f"inputs.{name} has shape {tuple(value.shape)}, expected {shape} for config {config.name!r}")
    if not jnp.issubdtype(value.dtype, jnp.floating):
      raise ValueError(f"inputs.{name} must be floating point, got {value.dtype}")
  _check_values(inputs)


def nan_without_target(waypoints: jax.Array, target_point: jax.Array) -> jax.Array:
  """[B, T, 2] waypoints, NaN for every sample whose [B, 2] target point is not finite (no silent plausible path)."""
  finite = jnp.all(jnp.isfinite(target_point), axis=-1)  # [B]
  return jnp.where(finite[:, None, None], waypoints, jnp.nan)


def _check_values(inputs: SensorInput) -> None:
  """Value checks of concrete inputs (skipped for tracers, which have no values yet)."""

  for name, unit in (("image", "[0, 1]"), ("lidar_bev", "[0, 1]"), ("target_point", "finite")):
    value = getattr(inputs, name)
    if value is None or isinstance(value, jax.core.Tracer):
      continue
    value = np.asarray(value)
    if not np.all(np.isfinite(value)):
      raise ValueError(f"inputs.{name} holds NaN or inf")
    if unit == "[0, 1]" and value.size and (value.min() < 0.0 or value.max() > 1.0):
      hint = " (an image in 0-255? divide by 255)" if name == "image" and value.max() > 1.0 else ""
      raise ValueError(f"inputs.{name} holds values in [{value.min():g}, {value.max():g}], expected [0, 1]{hint}")


def reconstruction_targets(inputs: SensorInput, config: Config) -> tuple[jax.Array, Optional[jax.Array]]:
  """Raw sensor patches the MAE decoder reconstructs, one row per token.

  Returns:
    image patches [B, N_image, (8p)^2 * 3] and LiDAR BEV histogram patches
    [B, N_bev, (8p)^2 * 2] (None for the image-only variant), in token order.
  """
  px = config.model.token_px
  image = patchify(inputs.image.astype(jnp.float32), px)
  if config.model.modalities == "camera":
    return image, None
  if inputs.lidar_bev is None:
    raise ValueError("reconstruction needs inputs.lidar_bev (the BEV histogram is the LiDAR target)")
  return image, patchify(inputs.lidar_bev.astype(jnp.float32), px)


def token_reconstruction_targets(aux: dict, config: Config) -> tuple[jax.Array, Optional[jax.Array]]:
  """The tokens themselves as the MAE target (`model.reconstruction_target='tokens'`, paper "ablationrec").

  "The tokens" are the tokeniser's patch embeddings (`PatchEmbed` of the fused
  stride-8 maps, before PE + SE, which the decoder adds back itself), under
  `stop_gradient`: the target moves as the trunk trains, but the loss does not
  pull the targets towards the predictions.

  Returns:
    image tokens [B, N_image, D] and BEV tokens [B, N_bev, D] (None for the
    image-only variant), in token order.
  """
  (ih, iw), _ = token_grids(config)
  tokens = jax.lax.stop_gradient(aux["patch_tokens"]).astype(jnp.float32)  # [B, N, D]
  if config.model.modalities == "camera":
    return tokens[:, : ih * iw], None
  return tokens[:, : ih * iw], tokens[:, ih * iw :]


def coordinate_grid(config: Config, batch: int) -> jax.Array:
  """[B, S, S, 2] BEV cell coordinates scaled to [-1, 1]: the image-only variant's LiDAR input."""
  s = config.lidar.bev_size
  axis = (np.arange(s) + 0.5) / s * 2.0 - 1.0
  grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).astype(np.float32)  # [S, S, 2]
  return jnp.broadcast_to(jnp.asarray(grid), (batch, s, s, 2))


class MaskFuser(nn.Module):
  """The whole MaskFuser network; see the module docstring."""

  config: Config

  def _early_fusion(self, stage: int, image: jax.Array, bev: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    m, dtype = self.config.model, jnp.dtype(self.config.model.dtype)
    if m.early_fusion == "mbt":
      return MBTAttention(
          camera=self.config.camera,
          lidar=self.config.lidar,
          grid=polar_grids(self.config)[stage],
          dim=m.mbt_dim,
          num_heads=m.mbt_heads,
          column_layers=m.mbt_column_layers,
          decoder_layers=m.mbt_decoder_layers,
          fusion_layers=m.mbt_fusion_layers,
          fusion_grid=m.mbt_fusion_grid[stage],
          mlp_ratio=m.mlp_ratio,
          dtype=dtype,
          name=f"mbt{stage + 1}",
      )(image, bev)
    if m.early_fusion == "plain":
      return PlainFusion(
          image_anchors=m.plain_image_anchors,
          bev_anchors=m.plain_bev_anchors,
          dim=m.mbt_dim,
          num_heads=m.mbt_heads,
          num_layers=m.plain_layers,
          mlp_ratio=m.mlp_ratio,
          dtype=dtype,
          name=f"plain{stage + 1}",
      )(image, bev)
    return image, bev, {}

  def _perception_heads(self, image_grid: jax.Array, bev_grid: jax.Array) -> dict:
    """Depth and semantics from the image grid; BEV map and CenterNet from the BEV grid."""
    m, cfg = self.config.model, self.config
    dtype = jnp.dtype(m.dtype)
    out_hw = (cfg.camera.height // m.perception_stride, cfg.camera.width // m.perception_stride)
    bev_hw = (m.bev_label_size, m.bev_label_size)
    depth = PerceptionDecoder(m.head_channels, 1, out_hw, sigmoid=True, dtype=dtype, name="depth_head")(image_grid)[..., 0]
    semantics = PerceptionDecoder(m.head_channels, m.num_semantic_classes, out_hw, dtype=dtype, name="semantic_head")(image_grid)
    bev_features = nn.relu(PerceptionDecoder(m.head_channels, m.head_channels, bev_hw, dtype=dtype, name="bev_decoder")(bev_grid))
    bev = nn.Conv(m.num_bev_classes, (1, 1), dtype=dtype, name="bev_head")(bev_features).astype(jnp.float32)  # [B, s, s, 3]
    detection = CenterNetHead(m.head_channels, m.num_yaw_bins, dtype=dtype, name="detection_head")(bev_features)
    return dict(depth=depth, semantics=semantics, bev=bev, **detection)

  @nn.compact
  def __call__(
      self,
      inputs: SensorInput,
      mask_ratio: float = 0.0,
      reconstruct: bool = False,
      mask_noise: Optional[jax.Array] = None,
      token_keep: Optional[jax.Array] = None,
  ) -> tuple[Predictions, dict]:
    cfg, m = self.config, self.config.model
    dtype = jnp.dtype(m.dtype)
    if m.architecture != "maskfuser":
      raise ValueError(f"MaskFuser got model.architecture={m.architecture!r}; build it with mfjax.models.build_model(config)")
    check_inputs(inputs, cfg)
    if not 0.0 <= mask_ratio < 1.0:
      raise ValueError(f"mask_ratio must be in [0, 1), got {mask_ratio}")
    if mask_ratio > 0.0 and m.late_fusion != "cnn":
      (ih, iw), (bh, bw) = token_grids(cfg)
      lengths = [ih * iw + bh * bw] if m.late_fusion == "vit_shared" else [ih * iw, bh * bw]
      for length in lengths:
        if int(length * (1.0 - mask_ratio)) == 0:
          raise ValueError(f"mask_ratio={mask_ratio} keeps int({length} * (1 - {mask_ratio})) = 0 of {length} "
                           "tokens: nothing would be visible to the encoder; use a smaller ratio")
    if m.late_fusion == "cnn" and (mask_ratio > 0.0 or reconstruct or token_keep is not None):
      raise ValueError("token masking and reconstruction need a ViT late fusion; model.late_fusion is 'cnn'")
    if token_keep is not None and (mask_ratio > 0.0 or token_keep.shape != (inputs.batch_size, num_tokens(cfg))):
      raise ValueError(f"token_keep must be [B, N] = {(inputs.batch_size, num_tokens(cfg))} with mask_ratio 0, "
                       f"got {token_keep.shape} with mask_ratio {mask_ratio}")
    b = inputs.batch_size
    aux: dict = {}

    # Two CNN branches with early fusion after stages 1 and 2.
    image = inputs.image.astype(dtype) * 2.0 - 1.0  # [B, H, W, 3] in [-1, 1]
    if m.modalities == "camera":
      lidar = coordinate_grid(cfg, b).astype(dtype)  # [B, S, S, 2]
    else:
      lidar = LidarEncoder(cfg, name="lidar_encoder")(inputs.lidar_bev, inputs.lidar_points, inputs.lidar_valid)  # [B, S, S, c]
    image = Stem(m.stem_width, m.norm_groups, dtype=dtype, name="image_stem")(image)  # [B, H/2, W/2, stem]
    lidar = Stem(m.stem_width, m.norm_groups, dtype=dtype, name="lidar_stem")(lidar)  # [B, S/2, S/2, stem]
    for stage in range(2):
      image = RegNetStage(**stage_kwargs(m, stage), name=f"image_stage{stage + 1}")(image)  # [B, H/4|8, W/4|8, w]
      lidar = RegNetStage(**stage_kwargs(m, stage), name=f"lidar_stage{stage + 1}")(lidar)  # [B, S/4|8, S/4|8, w]
      image, lidar, fusion_aux = self._early_fusion(stage, image, lidar)
      aux[f"image_stage{stage + 1}"], aux[f"bev_stage{stage + 1}"] = image, lidar
      for key, value in fusion_aux.items():
        aux[f"{key}_stage{stage + 1}"] = value  # polar_stage1 [B, R, Wp, D], camera_bev_stage1 [B, S/4, S/4, D], ...
    image = nn.Conv(m.feature_dim, (1, 1), dtype=dtype, name="image_project")(image)  # [B, H/8, W/8, F]
    lidar = nn.Conv(m.feature_dim, (1, 1), dtype=dtype, name="lidar_project")(lidar)  # [B, S/8, S/8, F]
    aux["image_features"], aux["bev_features"] = image, lidar

    if m.late_fusion == "cnn":
      # TransFuser: global average pool of each branch, summed.
      fused = image.mean(axis=(1, 2)) + lidar.mean(axis=(1, 2))  # [B, F]
      waypoints = WaypointGRU(m.num_waypoints, m.waypoint_hidden, m.waypoint_token_dim, dtype=dtype, name="waypoint_head")(
          fused[:, None], inputs.target_point
      )
      waypoints = nan_without_target(waypoints, inputs.target_point)
      heads = self._perception_heads(image, lidar)
      return Predictions(waypoints=waypoints, **heads), aux

    # Unified tokenization: 4x4 patches, PE + SE.
    (ih, iw), (bh, bw) = grids = token_grids(cfg)
    n_image = ih * iw
    image_tokens = PatchEmbed(m.token_dim, m.patch_size, dtype=dtype, name="image_patch_embed")(image)  # [B, Ni, D]
    bev_tokens = PatchEmbed(m.token_dim, m.patch_size, dtype=dtype, name="bev_patch_embed")(lidar)  # [B, Nb, D]
    aux["patch_tokens"] = jnp.concatenate([image_tokens, bev_tokens], axis=1)  # [B, N, D], before PE + SE
    image_tokens, bev_tokens = PositionSegmentEmbedding(grids, name="token_embedding")([image_tokens, bev_tokens])
    aux["tokens"] = jnp.concatenate([image_tokens, bev_tokens], axis=1)  # [B, N, D]

    vit = lambda name: MaskedViT(m.vit_layers, m.vit_heads, m.mlp_ratio, dtype=dtype, name=name)
    if m.late_fusion == "vit_shared":
      encoded, vit_aux = vit("encoder")(aux["tokens"], mask_ratio, noise_BxL=mask_noise, keep_BxL=token_keep)  # [B, N, D]
      mask, ids_restore, visible = vit_aux["mask"], vit_aux["ids_restore"], vit_aux["visible"]
    else:  # vit_separate | swin_separate: one encoder per modality, each masked at the same ratio.
      noise = (None, None) if mask_noise is None else (mask_noise[:, :n_image], mask_noise[:, n_image:])
      keep = (None, None) if token_keep is None else (token_keep[:, :n_image], token_keep[:, n_image:])
      if m.late_fusion == "swin_separate":
        encoder = lambda name, grid: MaskedSwin(grid, m.vit_layers, m.vit_heads, m.swin_window, m.mlp_ratio, dtype=dtype, name=name)
      else:
        encoder = lambda name, grid: vit(name)
      encoded_image, image_aux = encoder("image_encoder", grids[0])(image_tokens, mask_ratio, noise_BxL=noise[0], keep_BxL=keep[0])
      encoded_bev, bev_aux = encoder("bev_encoder", grids[1])(bev_tokens, mask_ratio, noise_BxL=noise[1], keep_BxL=keep[1])
      encoded = jnp.concatenate([encoded_image, encoded_bev], axis=1)  # [B, N, D]
      mask = jnp.concatenate([image_aux["mask"], bev_aux["mask"]], axis=1)  # [B, N]
      ids_restore = jnp.concatenate([image_aux["ids_restore"], bev_aux["ids_restore"] + n_image], axis=1)
      visible = jnp.concatenate([image_aux["visible"], bev_aux["visible"]], axis=1)
    aux.update(encoded=encoded, mask=mask, ids_restore=ids_restore, visible=visible)

    waypoints = WaypointGRU(m.num_waypoints, m.waypoint_hidden, m.waypoint_token_dim, dtype=dtype, name="waypoint_head")(
        encoded, inputs.target_point
    )  # [B, T, 2]
    waypoints = nan_without_target(waypoints, inputs.target_point)

    head_tokens = encoded
    reconstruction = {}
    if reconstruct:
      decoded = MAEDecoder(m.decoder_dim, m.decoder_layers, m.decoder_heads, grids, m.mlp_ratio, dtype=dtype, name="decoder")(
          encoded, mask
      )  # [B, N, Dd]
      aux["decoder_tokens"] = decoded
      px = m.token_px
      tokens = m.reconstruction_target == "tokens"  # else raw pixels / BEV histogram cells
      reconstruction["reconstruction_image"] = ReconstructionHead(
          m.decoder_dim, m.token_dim if tokens else px * px * 3, dtype=dtype, name="reconstruct_image"
      )(decoded[:, :n_image])  # [B, Ni, px*px*3 | D]
      if m.modalities == "camera_lidar":
        reconstruction["reconstruction_lidar"] = ReconstructionHead(
            m.decoder_dim, m.token_dim if tokens else px * px * 2, dtype=dtype, name="reconstruct_lidar"
        )(decoded[:, n_image:])  # [B, Nb, px*px*2 | D]
      head_tokens = nn.Dense(m.token_dim, dtype=dtype, name="decoder_to_heads")(decoded)  # [B, N, D]

    image_grid = head_tokens[:, :n_image].reshape(b, ih, iw, m.token_dim)  # [B, ih, iw, D]
    bev_grid = head_tokens[:, n_image:].reshape(b, bh, bw, m.token_dim)  # [B, bh, bw, D]
    heads = self._perception_heads(image_grid, bev_grid)
    return Predictions(waypoints=waypoints, **heads, **reconstruction), aux
