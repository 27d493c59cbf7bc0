"""TransFuser-style plain attention between the image and BEV grids (the ablation's 'Plain').

Both maps are average-pooled to fixed anchor grids (TransFuser: 5 x 22 image
anchors and 8 x 8 BEV anchors for a 160 x 704 / 256 x 256 input), projected to
`dim`, given a learned positional embedding, and passed together through
`num_layers` self-attention layers. Each half is projected back to its
channels, bilinearly upsampled to its map and added as a residual. No camera
geometry is used: this is element-free, geometry-free attention, the baseline
that MBT is compared against.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.layers.attention import TransformerEncoder

Dtype = Any


def average_pool_to(x_BxHxWxC: jax.Array, grid_hw: tuple[int, int]) -> jax.Array:
  """Average-pools [B, H, W, C] to [B, gh, gw, C]; H and W must be multiples of the grid."""
  b, h, w, c = x_BxHxWxC.shape
  gh, gw = grid_hw
  if h % gh or w % gw:
    raise ValueError(f"cannot pool a {h}x{w} map to anchors {gh}x{gw}")
  return x_BxHxWxC.reshape(b, gh, h // gh, gw, w // gw, c).mean(axis=(2, 4))


class PlainFusion(nn.Module):
  """Plain (TransFuser GPT-style) fusion block; returns (image_out, bev_out, aux)."""

  image_anchors: tuple[int, int]
  bev_anchors: tuple[int, int]
  dim: int = 512
  num_heads: int = 4
  num_layers: int = 1
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, image_BxHxWxC: jax.Array, bev_BxSxSxC: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    b, h, w, c_image = image_BxHxWxC.shape
    _, s, s2, c_bev = bev_BxSxSxC.shape
    (ih, iw), (bh, bw) = self.image_anchors, self.bev_anchors
    image_tokens = nn.Dense(self.dim, dtype=self.dtype, name="image_in")(average_pool_to(image_BxHxWxC, (ih, iw)))  # [B, ih, iw, D]
    bev_tokens = nn.Dense(self.dim, dtype=self.dtype, name="bev_in")(average_pool_to(bev_BxSxSxC, (bh, bw)))  # [B, bh, bw, D]
    n_image = ih * iw
    tokens = jnp.concatenate([image_tokens.reshape(b, n_image, self.dim), bev_tokens.reshape(b, bh * bw, self.dim)], axis=1)
    position = self.param("position_embedding", nn.initializers.normal(0.02), (tokens.shape[1], self.dim))
    tokens = TransformerEncoder(self.num_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="transformer")(
        tokens + position.astype(tokens.dtype)[None]
    )  # [B, N, D]
    image_update = nn.Dense(c_image, dtype=self.dtype, name="image_out")(tokens[:, :n_image].reshape(b, ih, iw, self.dim))
    bev_update = nn.Dense(c_bev, dtype=self.dtype, name="bev_out")(tokens[:, n_image:].reshape(b, bh, bw, self.dim))
    image_update = jax.image.resize(image_update, (b, h, w, c_image), method="bilinear")  # [B, H, W, C]
    bev_update = jax.image.resize(bev_update, (b, s, s2, c_bev), method="bilinear")  # [B, S, S, C]
    return image_BxHxWxC + image_update, bev_BxSxSxC + bev_update, {}
