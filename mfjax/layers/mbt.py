"""Monotonic-to-BEV Translation (MBT) attention, the paper's early fusion (Sec. III-B-1).

One MBT block exchanges information between an image feature map
[B, H, W, C] and a LiDAR BEV feature map [B, S, S, C]:

1. Columns. The image map is cut into its W columns; each column is a
   sequence of H tokens (plus a sin-cos PE of the row) encoded by a
   transformer (`column_layers` self-attention layers of width `dim`).
2. Polar queries. The polar map has R depth bins x W_p columns
   (W_p = k W; with k > 1, polar column j reads image column j // k, which
   contains it). Each (bin, column) query is a learned embedding of the
   sin-cos encodings of the bin's ground range and the column's azimuth; the
   queries of a column cross-attend to its encoded column (`decoder_layers`),
   giving the polar map [B, R, W_p, dim].
3. Explicit polar-ray gather. `polar_to_bev` resamples the polar map into
   the LiDAR grid using the camera geometry (zero outside the view and the
   stage's depth range).
4. Fusion. Camera-BEV and LiDAR-BEV tokens (optionally average-pooled to a
   g x g grid) get PE + SE, are concatenated (N* = 2 g^2 tokens) and pass
   `fusion_layers` self-attention layers.
5. Return paths. The LiDAR half is projected to C and added to the LiDAR
   map. The camera half is resampled back onto the polar grid
   (`bev_to_polar`), and each image column's H tokens cross-attend to their
   polar column's R tokens; the result (averaged over the k polar columns of
   an image column) is projected to C and added to the image map.
   The paper leaves the image return path open; this is mfjax's choice
   (BUILD_NOTES.md).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import CameraConfig, LidarConfig
from mfjax.geometry import camera as camera_geometry
from mfjax.layers import polar as polar_ops
from mfjax.layers.attention import TransformerBlock, TransformerEncoder
from mfjax.layers.plain_fusion import average_pool_to
from mfjax.layers.tokens import PositionSegmentEmbedding, sincos_1d

Dtype = Any


def upsample_grid(x_BxGxGxD: jax.Array, size: int) -> jax.Array:
  """Bilinear upsampling of a square map to size x size."""
  b, g, _, d = x_BxGxGxD.shape
  if g == size:
    return x_BxGxGxD
  return jax.image.resize(x_BxGxGxD, (b, size, size, d), method="bilinear")  # [B, S, S, D]


def polar_query_encoding(camera: CameraConfig, grid: polar_ops.PolarGrid, dim: int) -> np.ndarray:
  """[R, W_p, dim] fixed encodings of each polar cell: sin-cos of range (dm) | azimuth (0.1 deg)."""
  if dim % 4:
    raise ValueError(f"MBT width must be divisible by 4, got {dim}")
  depth = sincos_1d(dim // 2, grid.bin_centres() * 10.0)  # [R, dim / 2]
  azimuth = camera_geometry.feature_column_azimuths(camera, grid.num_columns)  # [W_p] rad
  azimuth = sincos_1d(dim // 2, np.degrees(azimuth) * 10.0)  # [W_p, dim / 2]
  r, w = grid.num_bins, grid.num_columns
  out = np.concatenate([np.broadcast_to(depth[:, None], (r, w, dim // 2)), np.broadcast_to(azimuth[None], (r, w, dim // 2))], axis=-1)
  return out.astype(np.float32)


class MBTAttention(nn.Module):
  """MBT early-fusion block between an image map and a LiDAR BEV map.

  Call: `image_out, bev_out, aux = MBTAttention(...)(image_BxHxWxC, bev_BxSxSxC)`
  with aux = {'polar': [B, R, W_p, dim], 'camera_bev': [B, S, S, dim]}.
  """

  camera: CameraConfig
  lidar: LidarConfig
  grid: polar_ops.PolarGrid
  dim: int = 512
  num_heads: int = 4
  column_layers: int = 2
  decoder_layers: int = 1
  fusion_layers: int = 1
  fusion_grid: int = 0  # 0 = attend over the full S x S grids
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, image_BxHxWxC: jax.Array, bev_BxSxSxC: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    b, h, w, c_image = image_BxHxWxC.shape
    _, s, s2, c_bev = bev_BxSxSxC.shape
    wp, r, d = self.grid.num_columns, self.grid.num_bins, self.dim
    if s != s2:
      raise ValueError(f"BEV map must be square, got {s}x{s2}")
    if wp % w:
      raise ValueError(f"polar columns {wp} must be a multiple of the image width {w}")
    k = wp // w
    g = self.fusion_grid or s

    # 1. Column encoder: each image column is a sequence of H tokens.
    x = nn.Dense(d, dtype=self.dtype, name="image_in")(image_BxHxWxC)  # [B, H, W, D]
    x = jnp.transpose(x, (0, 2, 1, 3)) + jnp.asarray(sincos_1d(d, np.arange(h)), x.dtype)[None, None]  # [B, W, H, D]
    columns = TransformerEncoder(self.column_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="column_encoder")(
        x.reshape(b * w, h, d)
    )  # [B*W, H, D]
    columns = jnp.repeat(columns.reshape(b, w, h, d), k, axis=1).reshape(b * wp, h, d)  # [B*Wp, H, D]

    # 2. Polar ray queries cross-attend to their column.
    encoding = jnp.asarray(polar_query_encoding(self.camera, self.grid, d), self.dtype)  # [R, Wp, D]
    queries = nn.Dense(d, dtype=self.dtype, name="query_embed")(encoding)  # [R, Wp, D]
    queries = jnp.broadcast_to(jnp.transpose(queries, (1, 0, 2))[None], (b, wp, r, d)).reshape(b * wp, r, d)  # [B*Wp, R, D]
    polar = TransformerEncoder(self.decoder_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="polar_decoder")(
        queries, columns
    )  # [B*Wp, R, D]
    polar_BxRxWpxD = jnp.transpose(polar.reshape(b, wp, r, d), (0, 2, 1, 3))

    # 3. Explicit polar-ray gather into the LiDAR grid.
    camera_bev = polar_ops.polar_to_bev(polar_BxRxWpxD, self.camera, self.lidar, self.grid, s)  # [B, S, S, D]

    # 4. Self-attention over [camera BEV, LiDAR BEV] tokens (N* = 2 g^2).
    lidar_tokens = nn.Dense(d, dtype=self.dtype, name="bev_in")(bev_BxSxSxC)  # [B, S, S, D]
    camera_g, lidar_g = (average_pool_to(t, (g, g)) if g != s else t for t in (camera_bev, lidar_tokens))  # [B, g, g, D]
    segments = PositionSegmentEmbedding(((g, g), (g, g)), name="fusion_embedding")(
        [camera_g.reshape(b, g * g, d), lidar_g.reshape(b, g * g, d)]
    )
    fused = TransformerEncoder(self.fusion_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="fusion")(
        jnp.concatenate(segments, axis=1)
    )  # [B, 2 g^2, D]
    camera_out = upsample_grid(fused[:, : g * g].reshape(b, g, g, d), s)  # [B, S, S, D]
    lidar_out = upsample_grid(fused[:, g * g :].reshape(b, g, g, d), s)  # [B, S, S, D]

    # 5a. LiDAR return path: a residual in the LiDAR branch.
    bev_out = bev_BxSxSxC + nn.Dense(c_bev, dtype=self.dtype, name="bev_out")(lidar_out)  # [B, S, S, C]

    # 5b. Image return path: BEV -> polar (reverse gather) -> per-column cross-attention.
    back = polar_ops.bev_to_polar(camera_out, self.camera, self.lidar, self.grid)  # [B, R, Wp, D]
    back = jnp.transpose(back, (0, 2, 1, 3)).reshape(b * wp, r, d)  # [B*Wp, R, D]
    image_update = TransformerBlock(self.num_heads, self.mlp_ratio, dtype=self.dtype, name="image_return")(columns, back)  # [B*Wp, H, D]
    image_update = image_update.reshape(b, w, k, h, d).mean(axis=2)  # [B, W, H, D]
    image_update = nn.Dense(c_image, dtype=self.dtype, name="image_out")(jnp.transpose(image_update, (0, 2, 1, 3)))  # [B, H, W, C]
    image_out = image_BxHxWxC + image_update
    return image_out, bev_out, {"polar": polar_BxRxWpxD, "camera_bev": camera_bev}
