"""TransFuser 2022's fusion transformer ("GPT") between an image map and a LiDAR BEV map.

One `GPTFusion` fuses the two branches after one CNN stage, at that stage's
channel width C (no projection in or out):

1. both maps are average-pooled to anchor grids (paper scale: image 5 x 22,
   BEV 8 x 8), flattened and concatenated: N = 110 + 64 tokens of width C;
2. a learned positional embedding [N, C] (initialised to zeros) is added,
   then embedding dropout;
3. `num_layers` pre-LN blocks: x + Drop(Proj(Attn(LN(x)))), x + MLP(LN(x))
   with MLP = Dense(mlp_ratio C) -> ReLU -> Dense(C) -> Drop (TransFuser
   replaced GPT's GELU by a ReLU); attention probabilities get dropout too;
4. a final LayerNorm; each half is reshaped to its anchor grid, bilinearly
   resized to its map's size and added to the map.

Linear kernels start at N(0, 0.02^2) and biases at 0, as TransFuser's
`_init_weights`. Parameters of one block: 12 C^2 + 13 C (4 C (C + 1) for the
q, k, v and output projections, 2 x 2 C for the LayerNorms, 8 C^2 + 5 C for
the MLP with mlp_ratio 4).

Dropout is active only when the module is applied with a 'dropout' rng
(`apply(..., rngs={'dropout': key})`); without one it is the identity, so
driving and evaluation are deterministic.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.layers.plain_fusion import average_pool_to

Dtype = Any

gpt_init = nn.initializers.normal(0.02)


class GPTBlock(nn.Module):
  """One TransFuser GPT block over [B, N, C] tokens (see the module docstring)."""

  num_heads: int = 4
  mlp_ratio: float = 4.0
  dropout: float = 0.1
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxNxC: jax.Array) -> jax.Array:
    b, n, c = x_BxNxC.shape
    if c % self.num_heads:
      raise ValueError(f"GPT width {c} is not divisible by {self.num_heads} heads")
    deterministic = not self.has_rng("dropout")
    dense = lambda features, name: nn.Dense(features, dtype=self.dtype, kernel_init=gpt_init, name=name)
    head = c // self.num_heads
    y = nn.LayerNorm(dtype=self.dtype, name="ln1")(x_BxNxC)
    q_BxNxHxD = dense(c, "query")(y).reshape(b, n, self.num_heads, head)
    k_BxNxHxD = dense(c, "key")(y).reshape(b, n, self.num_heads, head)
    v_BxNxHxD = dense(c, "value")(y).reshape(b, n, self.num_heads, head)
    logits_BxHxNxN = jnp.einsum("bqhd,bkhd->bhqk", q_BxNxHxD, k_BxNxHxD) / jnp.sqrt(jnp.asarray(head, self.dtype))
    weights = nn.Dropout(self.dropout, name="attn_drop")(jax.nn.softmax(logits_BxHxNxN, axis=-1), deterministic)
    attended = jnp.einsum("bhqk,bkhd->bqhd", weights, v_BxNxHxD).reshape(b, n, c)  # [B, N, C]
    x_BxNxC = x_BxNxC + nn.Dropout(self.dropout, name="resid_drop")(dense(c, "proj")(attended), deterministic)
    y = nn.LayerNorm(dtype=self.dtype, name="ln2")(x_BxNxC)
    y = nn.relu(dense(int(self.mlp_ratio * c), "mlp_in")(y))  # [B, N, mlp_ratio C]
    y = nn.Dropout(self.dropout, name="mlp_drop")(dense(c, "mlp_out")(y), deterministic)  # [B, N, C]
    return x_BxNxC + y


class GPTFusion(nn.Module):
  """TransFuser's per-stage fusion; `(image_out, bev_out, aux) = GPTFusion(...)(image, bev)`.

  image [B, H, W, C] and bev [B, S, S', C] (same C) -> the same shapes;
  aux = {'tokens': [B, N, C]} the fused anchor tokens (image first).
  """

  image_anchors: tuple[int, int] = (5, 22)
  bev_anchors: tuple[int, int] = (8, 8)
  num_layers: int = 4
  num_heads: int = 4
  mlp_ratio: float = 4.0
  dropout: float = 0.1
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, image_BxHxWxC: jax.Array, bev_BxSxSxC: jax.Array) -> tuple[jax.Array, jax.Array, dict]:
    b, h, w, c = image_BxHxWxC.shape
    _, s, s2, c_bev = bev_BxSxSxC.shape
    if c != c_bev:
      raise ValueError(f"GPT fusion needs both maps at one width, got image {c} and BEV {c_bev} channels")
    (ih, iw), (bh, bw) = self.image_anchors, self.bev_anchors
    n_image = ih * iw
    image_tokens = average_pool_to(image_BxHxWxC, (ih, iw)).reshape(b, n_image, c)  # [B, ih*iw, C]
    bev_tokens = average_pool_to(bev_BxSxSxC, (bh, bw)).reshape(b, bh * bw, c)  # [B, bh*bw, C]
    tokens = jnp.concatenate([image_tokens, bev_tokens], axis=1).astype(self.dtype)  # [B, N, C]
    position = self.param("position_embedding", nn.initializers.zeros, (tokens.shape[1], c))
    x = tokens + position.astype(tokens.dtype)[None]
    x = nn.Dropout(self.dropout, name="embed_drop")(x, not self.has_rng("dropout"))
    for i in range(self.num_layers):
      x = GPTBlock(self.num_heads, self.mlp_ratio, self.dropout, self.dtype, name=f"block_{i}")(x)  # [B, N, C]
    x = nn.LayerNorm(dtype=self.dtype, name="ln_f")(x)
    image_update = jax.image.resize(x[:, :n_image].reshape(b, ih, iw, c), (b, h, w, c), method="bilinear")  # [B, H, W, C]
    bev_update = jax.image.resize(x[:, n_image:].reshape(b, bh, bw, c), (b, s, s2, c), method="bilinear")  # [B, S, S', C]
    return image_BxHxWxC + image_update, bev_BxSxSxC + bev_update, {"tokens": x}
