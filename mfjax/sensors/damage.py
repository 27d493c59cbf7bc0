"""Sensor damage: blank a given ratio of the input patches of the camera image and of the LiDAR BEV.

A patch is the model's token patch: `patch_px` = 8 * model.patch_size
pixels (camera) or cells (BEV) per side, on the grid that starts at the top
left corner. Of the L patches of each input, L - int(L (1 - ratio)) are set
to zero, the same count MAE removes (`layers/masking.py`), chosen uniformly
without replacement by sorting uniform noise, independently for the camera
and the BEV.

Modes:
  * 'frame': a fresh mask for every frame: the key is fold_in(rng, frame);
  * 'episode': a fixed mask for the whole episode (mud on the lens): the key
    is `rng` itself, which should be the episode's key; `frame` is ignored.
Evaluation uses ratios 0.25, 0.5 and 0.75. The ratio may be a Python float
(static) or a traced [] array, so one compiled closed loop serves every
ratio; both give the same masks. (A traced ratio counts in float32, which
could differ from the float64 count by one patch when L (1 - ratio) lies
within float32 rounding of an integer; it is exact for 0, 0.25, 0.5, 0.75 on
the presets' patch grids.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_patch_count(num_patches: int, ratio: float | jax.Array) -> int | jax.Array:
  """How many of `num_patches` are blanked at `ratio` (MAE's L - int(L (1 - ratio))); [] int32 if traced."""
  if isinstance(ratio, (int, float)):
    return num_patches - int(num_patches * (1.0 - ratio))
  return num_patches - jnp.floor(num_patches * (1.0 - jnp.asarray(ratio, jnp.float32))).astype(jnp.int32)


def patch_mask(rng: jax.Array, rows: int, cols: int, ratio: float | jax.Array) -> jax.Array:
  """[rows, cols] bool, True for the masked_patch_count(rows * cols, ratio) blanked patches."""
  num = rows * cols
  count = masked_patch_count(num, ratio)
  order = jnp.argsort(jax.random.uniform(rng, (num,)))  # [L] random permutation
  mask = jnp.zeros(num, bool).at[order].set(jnp.arange(num) < count)  # the first `count` of the permutation
  return mask.reshape(rows, cols)


def apply_patch_mask(x: jax.Array, mask: jax.Array, patch_px: int) -> jax.Array:
  """Zeros the patches of x [..., H, W, C] where mask [H / p, W / p] is True."""
  pixels = jnp.repeat(jnp.repeat(mask, patch_px, axis=0), patch_px, axis=1)  # [H, W]
  return jnp.where(pixels[..., None], jnp.zeros((), x.dtype), x)


def mask_patches(rng: jax.Array, image: jax.Array, lidar_bev: jax.Array, ratio: float | jax.Array, patch_px: int,
                 mode: str = "frame", frame: jax.Array | int = 0):
  """Blanks `ratio` of the patches of one frame's camera image and LiDAR BEV (jittable; vmap for a batch).

  Args:
    rng: the episode's key (see module docstring for the modes).
    image: [H, W, 3]; lidar_bev: [S, S, C]; H, W, S divisible by patch_px.
    ratio: fraction in [0, 1], a float or a traced [] array.
    patch_px: patch side in px / cells (8 * model.patch_size).
    mode: 'frame' or 'episode'.
    frame: [] int, the frame index ('frame' mode).

  Returns:
    (image, lidar_bev, image_mask [H / p, W / p] bool, bev_mask [S / p, S / p] bool).
  """
  if mode not in ("frame", "episode"):
    raise ValueError(f"mode must be 'frame' or 'episode', got {mode!r}")
  height, width = image.shape[-3], image.shape[-2]
  size = lidar_bev.shape[-2]
  if height % patch_px or width % patch_px or size % patch_px:
    raise ValueError(f"image {height}x{width} and BEV {size} must be divisible by patch_px={patch_px}")
  key = jax.random.fold_in(rng, frame) if mode == "frame" else rng
  key_image, key_bev = jax.random.split(key)
  image_mask = patch_mask(key_image, height // patch_px, width // patch_px, ratio)
  bev_mask = patch_mask(key_bev, size // patch_px, size // patch_px, ratio)
  return (apply_patch_mask(image, image_mask, patch_px), apply_patch_mask(lidar_bev, bev_mask, patch_px),
          image_mask, bev_mask)
