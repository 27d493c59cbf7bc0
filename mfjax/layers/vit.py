"""The masked ViT encoder and the MAE decoder (paper Sec. "Masked Cross-Modality Pretraining").

`MaskedViT` encodes only the visible tokens and restores the full sequence
with a learned mask token at the removed places, using MAE's restore ids.
`MAEDecoder` embeds the restored sequence to the decoder width, puts its own
mask token at every removed place, adds its positional and segment
embeddings, and runs `num_layers` transformer layers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.layers.attention import TransformerEncoder
from mfjax.layers.masking import no_masking, random_masking, restore_tokens
from mfjax.layers.tokens import PositionSegmentEmbedding

Dtype = Any


class MaskedViT(nn.Module):
  """ViT encoder over [B, L, D] tokens (PE already added) with optional MAE masking.

  The parameters do not depend on `mask_ratio`, so a model pretrained with
  masking drives with mask_ratio = 0 unchanged.
  """

  num_layers: int
  num_heads: int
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
    """Returns (restored [B, L, D], aux).

    aux: 'visible' [B, K, D] encoded visible tokens (shuffled order), 'mask'
    [B, L] (1 = removed), 'ids_restore' [B, L].
    `rng` defaults to the module's 'masking' rng stream; `noise_BxL`, when
    given, is ranked instead of drawing noise (see `random_masking`).

    `keep_BxL` (bool, True = visible; with mask_ratio 0) is test-time token
    masking with a per-sample count: every token is encoded, but attention
    reads only visible keys, so a visible token's output equals MAE's
    encoding of the visible set alone (all other layers act per token); the
    removed places get the mask token. aux 'visible' is then the restored
    [B, L, D] sequence and 'ids_restore' puts the visible tokens first.
    """
    if keep_BxL is not None:
      if mask_ratio > 0.0:
        raise ValueError("MaskedViT: give mask_ratio or keep_BxL, not both")
      keep = keep_BxL.astype(bool)  # [B, L]
      attend_BxLxL = jnp.broadcast_to(keep[:, None, :], keep.shape + keep.shape[-1:])  # keys that may be read
      encoded_BxLxD = TransformerEncoder(self.num_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="encoder")(
          tokens_BxLxD, mask_BxLxM=attend_BxLxL)
      mask_token = self.param("mask_token", nn.initializers.normal(0.02), (tokens_BxLxD.shape[-1],))
      restored_BxLxD = jnp.where(keep[:, :, None], encoded_BxLxD, mask_token.astype(encoded_BxLxD.dtype))
      mask = (~keep).astype(jnp.float32)  # [B, L]
      ids_restore = jnp.argsort(jnp.argsort(mask, axis=1, stable=True), axis=1).astype(jnp.int32)  # [B, L]
      return restored_BxLxD, {"visible": restored_BxLxD, "mask": mask, "ids_restore": ids_restore}
    if mask_ratio > 0.0:
      if noise_BxL is None:
        rng = self.make_rng("masking") if rng is None else rng
      visible, mask, ids_restore = random_masking(rng, tokens_BxLxD, mask_ratio, noise_BxL)  # [B, K, D]
    else:
      visible, mask, ids_restore = no_masking(tokens_BxLxD)
    encoded_BxKxD = TransformerEncoder(self.num_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="encoder")(visible)
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (tokens_BxLxD.shape[-1],))
    restored_BxLxD = restore_tokens(encoded_BxKxD, mask_token, ids_restore)
    return restored_BxLxD, {"visible": encoded_BxKxD, "mask": mask, "ids_restore": ids_restore}


class MAEDecoder(nn.Module):
  """MAE decoder over the restored sequence of one or more token segments.

  MAE embeds the visible tokens, appends mask tokens and unshuffles them with
  ids_restore; given the restored encoder sequence and its mask this is the
  same as embedding every token and replacing the removed ones by the
  decoder's mask token, which is what is done here (it also serves two
  independently masked segments, as in the `vit_separate` ablation).
  """

  dim: int
  num_layers: int
  num_heads: int
  grids: Sequence[tuple[int, int]]  # token grid of each segment, in order
  mlp_ratio: float = 4.0
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, restored_BxLxE: jax.Array, mask_BxL: jax.Array) -> jax.Array:
    x = nn.Dense(self.dim, dtype=self.dtype, name="embed")(restored_BxLxE)  # [B, L, Dd]
    mask_token = self.param("mask_token", nn.initializers.normal(0.02), (self.dim,))
    x = jnp.where(mask_BxL[:, :, None] > 0, mask_token.astype(x.dtype), x)  # [B, L, Dd]
    sizes = [h * w for h, w in self.grids]
    splits = list(jnp.split(x, [sum(sizes[: i + 1]) for i in range(len(sizes) - 1)], axis=1))
    x = jnp.concatenate(PositionSegmentEmbedding(self.grids, name="embedding")(splits), axis=1)  # [B, L, Dd]
    return TransformerEncoder(self.num_layers, self.num_heads, self.mlp_ratio, dtype=self.dtype, name="decoder")(x)
