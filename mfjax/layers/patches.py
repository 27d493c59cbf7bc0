"""Square patches of an NHWC tensor, in MAE order.

MAE (facebookresearch/mae) cuts an image into a `h x w` grid of `p x p`
patches and flattens the grid row-major (patch index = row * w + column);
inside a patch the values are ordered (p, q, c): pixel row, pixel column,
channel last. `patchify` and `unpatchify` are exact inverses, so the
reconstruction targets of the camera image and the LiDAR BEV histogram line up
with the token order of the ViT (row-major over the token grid).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def patchify(images: jax.Array, patch: int) -> jax.Array:
  """Cuts images into flattened square patches, MAE order.

  Args:
    images: [B, H, W, C], any dtype; H and W must be multiples of `patch`.
    patch: side of a square patch in pixels (cells for a BEV grid).

  Returns:
    [B, (H / patch) * (W / patch), patch * patch * C]: patch n = i * (W / patch) + j
    holds images[:, i*patch:(i+1)*patch, j*patch:(j+1)*patch, :] flattened (p, q, c).

  Raises:
    ValueError: wrong rank, non-positive patch, or H / W not divisible by patch.
  """
  if images.ndim != 4:
    raise ValueError(f"patchify expects [B, H, W, C], got shape {images.shape}")
  if patch <= 0:
    raise ValueError(f"patchify: patch must be > 0, got {patch}")
  b, height, width, channels = images.shape
  if height % patch or width % patch:
    raise ValueError(f"patchify: image {height}x{width} is not divisible by patch={patch}")
  h, w = height // patch, width // patch
  x = images.reshape(b, h, patch, w, patch, channels)  # [B, h, p, w, q, C]
  x = jnp.transpose(x, (0, 1, 3, 2, 4, 5))  # [B, h, w, p, q, C]
  return x.reshape(b, h * w, patch * patch * channels)  # [B, h*w, p*q*C]


def unpatchify(patches: jax.Array, patch: int, grid_hw: tuple[int, int], channels: int) -> jax.Array:
  """Inverse of `patchify`.

  Args:
    patches: [B, h * w, patch * patch * channels] in MAE order.
    patch: side of a square patch.
    grid_hw: (h, w), the patch grid.
    channels: C.

  Returns:
    [B, h * patch, w * patch, channels].

  Raises:
    ValueError: the patch count or patch length does not match grid_hw / channels.
  """
  if patches.ndim != 3:
    raise ValueError(f"unpatchify expects [B, N, P], got shape {patches.shape}")
  h, w = grid_hw
  b, n, length = patches.shape
  if n != h * w:
    raise ValueError(f"unpatchify: {n} patches do not fill a {h}x{w} grid")
  if length != patch * patch * channels:
    raise ValueError(
        f"unpatchify: patch length {length} != patch^2 * channels = {patch}^2 * {channels}"
    )
  x = patches.reshape(b, h, w, patch, patch, channels)  # [B, h, w, p, q, C]
  x = jnp.transpose(x, (0, 1, 3, 2, 4, 5))  # [B, h, p, w, q, C]
  return x.reshape(b, h * patch, w * patch, channels)  # [B, H, W, C]
