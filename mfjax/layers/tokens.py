"""Unified tokenization (paper Sec. "Late Fusion"): patch tokens with PE + SE.

Each modality's final feature map is cut into patch x patch cells (a strided
convolution, ViT's patch embedding, computed as a matmul). Every token gets the 2-D sin-cos
positional embedding of its own modality grid (MAE's `get_2d_sincos_pos_embed`)
plus a learned segment embedding that says which modality (range view or BEV)
it comes from.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.layers.patches import patchify

Dtype = Any


def sincos_1d(dim: int, positions: np.ndarray) -> np.ndarray:
  """[len(positions), dim] sin-cos embedding (first half sin, second half cos)."""
  if dim % 2:
    raise ValueError(f"sin-cos embedding needs an even width, got {dim}")
  omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))  # [dim / 2]
  angles = np.asarray(positions, np.float64).reshape(-1)[:, None] * omega[None, :]  # [P, dim / 2]
  return np.concatenate([np.sin(angles), np.cos(angles)], axis=1)


def sincos_2d(dim: int, grid_hw: tuple[int, int]) -> np.ndarray:
  """[h * w, dim] 2-D sin-cos embedding of a row-major grid (half width per axis)."""
  if dim % 4:
    raise ValueError(f"2-D sin-cos embedding needs a width divisible by 4, got {dim}")
  h, w = grid_hw
  rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  return np.concatenate([sincos_1d(dim // 2, rows), sincos_1d(dim // 2, cols)], axis=1).astype(np.float32)


class PatchConv(nn.Module):
  """A p x p, stride-p 'VALID' convolution computed as one matmul over the flattened patches.

  The same function and parameters as `nn.Conv(dim, (p, p), strides=(p, p), padding='VALID')`
  (kernel [p, p, C, D] LeCun-normal, bias [D] zeros; `PatchEmbed` names it `Conv_0`, as
  that convolution was named, so checkpoints load either way). As a `dot`, its input
  gradient is a matmul too: a strided convolution's is a base-dilated one, which XLA CPU
  runs on a slow generic path (BUILD_NOTES "Test suite speed").
  """

  dim: int
  patch_size: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
    """[B, H, W, C] -> [B, (H / p) * (W / p), D], tokens row-major over the patch grid."""
    p, c = self.patch_size, x_BxHxWxC.shape[-1]
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (p, p, c, self.dim), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.dim,), jnp.float32)
    x, kernel, bias = nn.dtypes.promote_dtype(x_BxHxWxC, kernel, bias, dtype=self.dtype)
    patches = patchify(x, p)  # [B, N, p*p*C], (p, q, c) order as the kernel's first three axes
    return jnp.einsum("bnk,kd->bnd", patches, kernel.reshape(p * p * c, self.dim)) + bias[None, None]  # [B, N, D]


class PatchEmbed(nn.Module):
  """[B, H, W, C] -> [B, (H / p) * (W / p), D] by a p x p, stride-p convolution (`PatchConv`)."""

  dim: int
  patch_size: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
    _, h, w, _ = x_BxHxWxC.shape
    p = self.patch_size
    if h % p or w % p:
      raise ValueError(f"feature map {h}x{w} is not divisible by patch size {p}")
    return PatchConv(self.dim, p, dtype=self.dtype, name="Conv_0")(x_BxHxWxC)  # [B, N, D]


class PositionSegmentEmbedding(nn.Module):
  """Adds sin-cos PE of each segment's grid and a learned segment embedding (PE + SE).

  Call with a list of token sequences [B, N_i, D] and their grids (h_i, w_i);
  returns the same list with the embeddings added.
  """

  grids: Sequence[tuple[int, int]]

  @nn.compact
  def __call__(self, segments: Sequence[jax.Array]) -> list[jax.Array]:
    if len(segments) != len(self.grids):
      raise ValueError(f"{len(segments)} segments for {len(self.grids)} grids")
    dim = segments[0].shape[-1]
    segment_embedding = self.param("segment_embedding", nn.initializers.normal(0.02), (len(self.grids), dim))
    out = []
    for i, (tokens, grid) in enumerate(zip(segments, self.grids)):
      if tokens.shape[1] != grid[0] * grid[1]:
        raise ValueError(f"segment {i} has {tokens.shape[1]} tokens, grid {grid} needs {grid[0] * grid[1]}")
      pe = jnp.asarray(sincos_2d(dim, grid), tokens.dtype)  # [N_i, D]
      out.append(tokens + pe[None] + segment_embedding[i].astype(tokens.dtype)[None, None])  # [B, N_i, D]
    return out
