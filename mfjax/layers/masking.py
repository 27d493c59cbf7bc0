"""MAE random masking with restore ids (He et al. 2022), exactly as facebookresearch/mae.

For tokens [B, L, D] and a ratio r, `len_keep = int(L * (1 - r))`:

    noise ~ U(0, 1) [B, L]
    ids_shuffle = argsort(noise)        # small noise is kept
    ids_restore = argsort(ids_shuffle)  # the inverse permutation
    visible     = x[ids_shuffle[:, :len_keep]]
    mask        = [0] * len_keep + [1] * (L - len_keep), unshuffled by ids_restore
                  (1 = removed)

`restore_tokens` appends L - len_keep copies of a mask token to the visible
tokens and unshuffles them with ids_restore, so every visible token returns to
its original place and every removed place holds the mask token.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def num_kept(length: int, mask_ratio: float) -> int:
  """MAE's len_keep = int(L * (1 - mask_ratio)); mask_ratio must be a Python float in [0, 1)."""
  if not 0.0 <= mask_ratio < 1.0:
    raise ValueError(f"mask_ratio must be in [0, 1), got {mask_ratio}")
  return int(length * (1.0 - mask_ratio))


def random_masking(
    rng: jax.Array, tokens: jax.Array, mask_ratio: float, noise: jax.Array | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Keeps a random int(L * (1 - mask_ratio)) tokens of each sequence.

  Args:
    rng: PRNG key (unused when `noise` is given).
    tokens: [B, L, D].
    mask_ratio: static Python float in [0, 1).
    noise: optional [B, L] uniform noise to rank instead of drawing it; a data-
      parallel step passes per-sample noise so that the masks do not depend on
      how the batch is split over devices.

  Returns:
    visible: [B, len_keep, D], the kept tokens in shuffled order.
    mask: [B, L] float32, 1 where a token was removed, 0 where kept.
    ids_restore: [B, L] int32, position of each original token in the
      shuffled order (argsort of ids_shuffle).
  """
  batch, length, _ = tokens.shape
  len_keep = num_kept(length, mask_ratio)
  if noise is None:
    noise = jax.random.uniform(rng, (batch, length))  # [B, L]
  elif noise.shape != (batch, length):
    raise ValueError(f"masking noise has shape {noise.shape}, expected {(batch, length)}")
  ids_shuffle = jnp.argsort(noise, axis=1).astype(jnp.int32)  # [B, L]
  ids_restore = jnp.argsort(ids_shuffle, axis=1).astype(jnp.int32)  # [B, L]
  ids_keep = ids_shuffle[:, :len_keep]  # [B, len_keep]
  visible = jnp.take_along_axis(tokens, ids_keep[:, :, None], axis=1)  # [B, len_keep, D]
  mask = jnp.ones((batch, length), jnp.float32).at[:, :len_keep].set(0.0)  # [B, L] in shuffled order
  mask = jnp.take_along_axis(mask, ids_restore, axis=1)  # [B, L] in original order
  return visible, mask, ids_restore


def restore_tokens(visible: jax.Array, mask_token: jax.Array, ids_restore: jax.Array) -> jax.Array:
  """Puts visible tokens back in place and fills removed places with `mask_token`.

  Args:
    visible: [B, K, D], tokens in shuffled order (e.g. encoder outputs).
    mask_token: [D] (or broadcastable to [B, L - K, D]).
    ids_restore: [B, L] from `random_masking`.

  Returns:
    [B, L, D] in the original token order.
  """
  batch, kept, dim = visible.shape
  length = ids_restore.shape[1]
  if kept > length:
    raise ValueError(f"{kept} visible tokens but ids_restore has length {length}")
  fill = jnp.broadcast_to(mask_token.astype(visible.dtype), (batch, length - kept, dim))  # [B, L - K, D]
  shuffled = jnp.concatenate([visible, fill], axis=1)  # [B, L, D]
  return jnp.take_along_axis(shuffled, ids_restore[:, :, None], axis=1)  # [B, L, D]


def per_sample_noise(rng: jax.Array, sample_ids: jax.Array, length: int) -> jax.Array:
  """[B, L] masking noise where row b depends only on (rng, sample_ids[b])."""
  return jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(rng, i), (length,)))(sample_ids)


def no_masking(tokens: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """The mask_ratio = 0 case without randomness: identity order, nothing removed."""
  batch, length, _ = tokens.shape
  ids = jnp.broadcast_to(jnp.arange(length, dtype=jnp.int32), (batch, length))
  return tokens, jnp.zeros((batch, length), jnp.float32), ids
