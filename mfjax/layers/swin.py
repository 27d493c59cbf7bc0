"""Shifted-window (Swin) attention over a 2-D token grid, the late fusion of the paper's Swin rows.

`MaskedSwin` encodes one modality's token grid [B, h * w, D] (row-major) with
`num_layers` Swin blocks at constant width: no patch merging, so it has the
depth and width of the ViT it replaces. Block i attends inside non-
overlapping `window` x `window` windows, offset by `window // 2` cells on odd
blocks (the shifted windows); each block is
x + WindowAttention(LN(x)), then x + MLP(LN(x)) (GELU), with Swin's learned
relative position bias [(2 window - 1)^2, heads] per block, and a final
LayerNorm closes the encoder.

Windows are resolved once in numpy (`window_partition`): each window lists
the grid tokens it holds, padded with empty slots that no query attends to.
A shifted partition starts its windows `shift` cells before the grid, so its
edge windows are the partial ones; this gives the same attention sets as
Swin's cyclic shift with its region mask, and needs no roll. Grids that are
not a multiple of the window are padded the same way; an axis that fits in
one window is not shifted (as Swin sets the shift to 0 when the window
covers the resolution).

Masking is SimMIM-style: windows need the whole grid, so removed tokens are
not dropped as in MAE but replaced by a learned mask token before the
encoder. The mask and restore ids follow MAE's semantics
(`mfjax.layers.masking.random_masking`), so the MAE decoder works unchanged.
"""

from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mfjax.layers.attention import MlpBlock
from mfjax.layers.masking import no_masking, num_kept, random_masking

Dtype = Any


def window_partition(grid_hw: tuple[int, int], window: int, shift: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Windows of a row-major h x w grid.

  Args:
    grid_hw: (h, w) token grid.
    window: window side in cells.
    shift: offset of the window boundaries in cells (0 <= shift < window);
      ignored on an axis that fits in one window.

  Returns:
    index [nW, window^2] int32: flat grid index of each window slot (0 where
    empty); valid [nW, window^2] bool; slot [h * w] int32: flat
    (window * window^2 + slot) position of each grid token (every token is
    in exactly one window).
  """
  h, w = grid_hw
  if window <= 0 or not 0 <= shift < window:
    raise ValueError(f"window must be > 0 and 0 <= shift < window, got window={window}, shift={shift}")

  def starts(size: int) -> list[int]:
    offset = shift if size > window else 0
    return list(range(-offset, size, window))

  index, valid = [], []
  slot = np.full(h * w, -1, np.int64)
  for r0 in starts(h):
    for c0 in starts(w):
      idx = np.zeros(window * window, np.int64)
      ok = np.zeros(window * window, bool)
      for dr in range(window):
        for dc in range(window):
          r, c = r0 + dr, c0 + dc
          if 0 <= r < h and 0 <= c < w:
            idx[dr * window + dc] = r * w + c
            ok[dr * window + dc] = True
            slot[r * w + c] = len(index) * window * window + dr * window + dc
      if ok.any():
        index.append(idx)
        valid.append(ok)
  assert (slot >= 0).all()
  return np.stack(index).astype(np.int32), np.stack(valid), slot.astype(np.int32)


def relative_position_index(window: int) -> np.ndarray:
  """[window^2, window^2] index into the (2 window - 1)^2 relative-position table (Swin's)."""
  rows, cols = np.meshgrid(np.arange(window), np.arange(window), indexing="ij")
  rows, cols = rows.reshape(-1), cols.reshape(-1)
  dr = rows[:, None] - rows[None, :] + window - 1
  dc = cols[:, None] - cols[None, :] + window - 1
  return (dr * (2 * window - 1) + dc).astype(np.int32)


class WindowAttention(nn.Module):
  """Multi-head self-attention inside each window, with a learned relative position bias."""

  grid_hw: tuple[int, int]
  window: int
  shift: int
  num_heads: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD: jax.Array) -> jax.Array:
    b, length, d = x_BxLxD.shape
    if length != self.grid_hw[0] * self.grid_hw[1]:
      raise ValueError(f"{length} tokens do not fill the grid {self.grid_hw}")
    if d % self.num_heads:
      raise ValueError(f"width {d} is not divisible by {self.num_heads} heads")
    index, valid, slot = window_partition(self.grid_hw, self.window, self.shift)
    n_windows, area = index.shape
    head = d // self.num_heads
    windows = jnp.take(x_BxLxD, jnp.asarray(index.reshape(-1)), axis=1).reshape(b, n_windows, area, d)  # [B, nW, A, D]
    dense = lambda name: nn.DenseGeneral((self.num_heads, head), dtype=self.dtype, name=name)
    q_BxWxAxNxH, k_BxWxAxNxH, v_BxWxAxNxH = dense("query")(windows), dense("key")(windows), dense("value")(windows)
    table = self.param("relative_position_bias", nn.initializers.truncated_normal(0.02), ((2 * self.window - 1) ** 2, self.num_heads))
    bias_NxAxA = jnp.transpose(table[jnp.asarray(relative_position_index(self.window))], (2, 0, 1))  # [N, A, A]
    logits = jnp.einsum("bwqnh,bwknh->bwnqk", q_BxWxAxNxH, k_BxWxAxNxH) / np.sqrt(head)  # [B, nW, N, A, A]
    logits = logits + bias_NxAxA.astype(logits.dtype)[None, None]
    key_ok = jnp.asarray(valid)[None, :, None, None, :]  # [1, nW, 1, 1, A]
    logits = jnp.where(key_ok, logits, jnp.finfo(logits.dtype).min)
    weights = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("bwnqk,bwknh->bwqnh", weights, v_BxWxAxNxH)  # [B, nW, A, N, H]
    out = nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, name="out")(out)  # [B, nW, A, D]
    return jnp.take(out.reshape(b, n_windows * area, d), jnp.asarray(slot), axis=1)  # [B, L, D]


class SwinBlock(nn.Module):
  """Pre-LN Swin block: x + WindowAttention(LN(x)), x + MLP(LN(x))."""

  grid_hw: tuple[int, int]
  window: int
  shift: int
  num_heads: int
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x_BxLxD: jax.Array) -> jax.Array:
    y = nn.LayerNorm(dtype=self.dtype, name="norm_attention")(x_BxLxD)
    x_BxLxD = x_BxLxD + WindowAttention(self.grid_hw, self.window, self.shift, self.num_heads, self.dtype, name="attention")(y)
    y = nn.LayerNorm(dtype=self.dtype, name="norm_mlp")(x_BxLxD)
    return x_BxLxD + MlpBlock(self.mlp_ratio, self.dtype, name="mlp")(y)  # [B, L, D]


class MaskedSwin(nn.Module):
  """Swin encoder over one token grid, with SimMIM-style masking; the call of `MaskedViT`.

  `(restored [B, L, D], aux) = MaskedSwin(...)(tokens_BxLxD, mask_ratio, rng, noise_BxL)`
  with aux 'mask' [B, L] (1 = removed), 'ids_restore' [B, L] and 'visible'
  [B, K, D] (the encoded kept tokens, in MAE's shuffled order). `restored`
  is the encoder output at every grid position.
  """

  grid_hw: tuple[int, int]
  num_layers: int
  num_heads: int
  window: int = 4
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(
      self,
      tokens_BxLxD: jax.Array,
      mask_ratio: float = 0.0,
      rng: Optional[jax.Array] = None,
      noise_BxL: Optional[jax.Array] = None,
      keep_BxL: Optional[jax.Array] = None,
  ) -> tuple[jax.Array, dict]:
    """`keep_BxL` (bool, True = visible; with mask_ratio 0): test-time masking with a per-sample count, SimMIM-style
    as in training (removed tokens become the mask token); aux 'visible' is then the whole [B, L, D] output."""
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (tokens_BxLxD.shape[-1],))
    if keep_BxL is not None:
      if mask_ratio > 0.0:
        raise ValueError("MaskedSwin: give mask_ratio or keep_BxL, not both")
      mask = (~keep_BxL.astype(bool)).astype(jnp.float32)  # [B, L]
      ids_restore = jnp.argsort(jnp.argsort(mask, axis=1, stable=True), axis=1).astype(jnp.int32)
      x = jnp.where(mask[:, :, None] > 0, mask_token.astype(tokens_BxLxD.dtype), tokens_BxLxD)  # [B, L, D]
    elif mask_ratio > 0.0:
      if noise_BxL is None:
        rng = self.make_rng("masking") if rng is None else rng
      _, mask, ids_restore = random_masking(rng, tokens_BxLxD, mask_ratio, noise_BxL)
      x = jnp.where(mask[:, :, None] > 0, mask_token.astype(tokens_BxLxD.dtype), tokens_BxLxD)  # [B, L, D]
    else:
      _, mask, ids_restore = no_masking(tokens_BxLxD)
      x = tokens_BxLxD
    for i in range(self.num_layers):
      shift = self.window // 2 if i % 2 else 0
      x = SwinBlock(self.grid_hw, self.window, shift, self.num_heads, self.mlp_ratio, self.dtype, name=f"block_{i}")(x)
    x = nn.LayerNorm(dtype=self.dtype, name="norm")(x)  # [B, L, D]
    if keep_BxL is not None:
      return x, {"visible": x, "mask": mask, "ids_restore": ids_restore}
    ids_shuffle = jnp.argsort(ids_restore, axis=1)  # [B, L]
    keep = x.shape[1] if mask_ratio == 0.0 else num_kept(x.shape[1], mask_ratio)
    visible = jnp.take_along_axis(x, ids_shuffle[:, :keep, None], axis=1)  # [B, K, D]
    return x, {"visible": visible, "mask": mask, "ids_restore": ids_restore}
