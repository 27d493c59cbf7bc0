"""Transformer building blocks: multi-head attention, pre-LN blocks, encoders.

Shape letters: B batch, L query tokens, M key/value tokens, N heads, H head
width, D model width.

Attention maps: when the 'intermediates' collection is mutable
(`apply(..., mutable=['intermediates'])`; `init` keeps it immutable, so the
parameter tree is unchanged), every `MultiHeadAttention` computes its softmax
weights explicitly, sows their mean over heads as `intermediates/.../weights`
[B, L, M] (each row sums to 1) and uses those same weights for its output;
otherwise it calls `jax.nn.dot_product_attention`. Both paths compute the same
output (to float rounding).
"""

from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


class MultiHeadAttention(nn.Module):
  """Scaled dot-product attention with `num_heads` heads (softmax(q k^T / sqrt(H)) v)."""

  num_heads: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD: jax.Array, context_BxMxD: Optional[jax.Array] = None, mask_BxLxM: Optional[jax.Array] = None) -> jax.Array:
    """Self-attention when `context` is None, else cross-attention from x to context.

    `mask_BxLxM` (bool, True = may attend) is optional.
    """
    context_BxMxD = x_BxLxD if context_BxMxD is None else context_BxMxD
    dim = x_BxLxD.shape[-1]
    if dim % self.num_heads:
      raise ValueError(f"width {dim} is not divisible by {self.num_heads} heads")
    head_dim = dim // self.num_heads
    dense = lambda name: nn.DenseGeneral((self.num_heads, head_dim), dtype=self.dtype, name=name)
    q_BxLxNxH = dense("query")(x_BxLxD)
    k_BxMxNxH = dense("key")(context_BxMxD)
    v_BxMxNxH = dense("value")(context_BxMxD)
    mask = None if mask_BxLxM is None else mask_BxLxM[:, None, :, :]  # [B, 1, L, M]
    if self.is_mutable_collection("intermediates"):
      logits_BxNxLxM = jnp.einsum("blnh,bmnh->bnlm", q_BxLxNxH, k_BxMxNxH) / jnp.sqrt(head_dim).astype(q_BxLxNxH.dtype)
      if mask is not None:
        logits_BxNxLxM = jnp.where(mask, logits_BxNxLxM, jnp.finfo(logits_BxNxLxM.dtype).min)
      weights_BxNxLxM = jax.nn.softmax(logits_BxNxLxM.astype(jnp.float32), axis=-1).astype(v_BxMxNxH.dtype)
      self.sow("intermediates", "weights", weights_BxNxLxM.mean(axis=1))  # [B, L, M], mean over heads
      out_BxLxNxH = jnp.einsum("bnlm,bmnh->blnh", weights_BxNxLxM, v_BxMxNxH)
    else:
      out_BxLxNxH = jax.nn.dot_product_attention(q_BxLxNxH, k_BxMxNxH, v_BxMxNxH, mask=mask)
    return nn.DenseGeneral(dim, axis=(-2, -1), dtype=self.dtype, name="out")(out_BxLxNxH)  # [B, L, D]


class MlpBlock(nn.Module):
  """Dense(mlp_ratio * D) -> GELU -> Dense(D)."""

  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    dim = x.shape[-1]
    x = nn.Dense(int(self.mlp_ratio * dim), dtype=self.dtype)(x)  # [..., mlp_ratio * D]
    return nn.Dense(dim, dtype=self.dtype)(nn.gelu(x))  # [..., D]


class TransformerBlock(nn.Module):
  """Pre-LN transformer layer: x + MHA(LN(x) [, LN(context)]), then x + MLP(LN(x)).

  With `context` it is a decoder-style cross-attention layer (queries from x,
  keys and values from context); without it, a self-attention layer.
  """

  num_heads: int
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD: jax.Array, context_BxMxD: Optional[jax.Array] = None, mask_BxLxM: Optional[jax.Array] = None) -> jax.Array:
    y = nn.LayerNorm(dtype=self.dtype, name="norm_query")(x_BxLxD)
    context = None if context_BxMxD is None else nn.LayerNorm(dtype=self.dtype, name="norm_context")(context_BxMxD)
    x_BxLxD = x_BxLxD + MultiHeadAttention(self.num_heads, self.dtype, name="attention")(y, context, mask_BxLxM)
    y = nn.LayerNorm(dtype=self.dtype, name="norm_mlp")(x_BxLxD)
    return x_BxLxD + MlpBlock(self.mlp_ratio, self.dtype, name="mlp")(y)  # [B, L, D]


class TransformerEncoder(nn.Module):
  """`num_layers` pre-LN blocks followed by a final LayerNorm.

  With `context`, every block cross-attends to it (a decoder without causal
  masking, as the MBT polar queries use). `mask_BxLxM` (bool, True = may
  attend) reaches every block's attention.
  """

  num_layers: int
  num_heads: int
  mlp_ratio: float = 4.0
  final_norm: bool = True
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD: jax.Array, context_BxMxD: Optional[jax.Array] = None,
               mask_BxLxM: Optional[jax.Array] = None) -> jax.Array:
    for i in range(self.num_layers):
      x_BxLxD = TransformerBlock(self.num_heads, self.mlp_ratio, self.dtype, name=f"block_{i}")(x_BxLxD, context_BxMxD, mask_BxLxM)
    if self.final_norm:
      x_BxLxD = nn.LayerNorm(dtype=self.dtype, name="norm")(x_BxLxD)
    return x_BxLxD
