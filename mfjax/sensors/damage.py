"""Sensor damage: what the encoder is allowed to see of the camera, the LiDAR and the joint tokens.

One vocabulary (`DAMAGE_MODES`) serves the closed-loop evaluation
(`experiments.closed_loop --damage`) and training's masked augmentation
(`train.augment_damage` with `train.augment_mask_ratio`). Each mode takes a
ratio r in [0, 1):

  mode           camera                LiDAR (BEV histogram and raw points)    joint tokens
  'patch'        r of patches blanked  r of patches blanked                    -
  'patch_camera' r of patches blanked  intact                                  -
  'patch_lidar'  intact                r of patches blanked                    -
  'camera_drop'  black (all patches)   r of patches blanked                    -
  'lidar_drop'   r of patches blanked  empty (no points, zero histogram)       -
  'token'        intact                intact                                  r removed before the encoder (MAE)

So at r = 0 the drop modes are pure whole-sensor failures and 'patch*' /
'token' do nothing; a drop mode at r > 0 also damages the sensor that is
left. 'token' is MAE's masking of the joint token sequence at test time
(`token_keep`), "the ratio of features not visible to the encoder"; only
token models (the MaskFuser variants with a ViT or Swin late fusion) have
joint tokens, so it is refused for TransFuser and the CNN rows.

Patches. A patch is the model's token patch (`mfjax.encodings.tokens`):
`patch_px` = model.token_px = 8 * model.patch_size pixels (camera) or cells
(BEV) per side, on the grid that starts at the top left corner. Of the L patches of a damaged input, L - int(L (1 - r)) are
blanked, the count MAE removes (`layers/masking.py`), chosen uniformly without
replacement by sorting uniform noise, independently for the camera and the
BEV; a dropped sensor has all L blanked. Blanking sets the pixels / cells to
zero and removes every LiDAR point whose BEV cell lies in a blanked patch
(valid = False, coordinates and intensity zeroed), so a pillar encoder sees
exactly what the histogram shows: the histogram of the remaining points is
the blanked histogram. Points outside the BEV grid are outside every patch
and are left alone (no encoder sees them); 'lidar_drop' removes all points.

Keys:
  * 'frame': a fresh draw every frame: key = fold_in(rng, frame);
  * 'episode': fixed for the whole episode (mud on the lens): key = `rng`
    itself, which should be the episode's key; `frame` is ignored.
The camera and BEV masks use split(key) (in that order), the token mask
fold_in(key, TOKEN_SALT). The ratio may be a Python float (static) or a
traced [] array, so one compiled closed loop serves every ratio; both give
the same masks. (A traced ratio counts in float32, which could differ from
the float64 count by one patch when L (1 - ratio) lies within float32
rounding of an integer; it is exact for 0, 0.25, 0.5, 0.75 on the presets'
grids.)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.encodings.tokens import token_grids
from mfjax.geometry.bev import metres_to_cells

DAMAGE_MODES = ("patch", "patch_camera", "patch_lidar", "camera_drop", "lidar_drop", "token")
TOKEN_MODES = ("token",)  # modes that need a token model
TOKEN_SALT = 0x70CE

# (camera, LiDAR) per mode: 'r' = patches at the ratio, 'drop' = every patch, None = intact.
_SENSOR_DAMAGE = {
    "patch": ("r", "r"), "patch_camera": ("r", None), "patch_lidar": (None, "r"),
    "camera_drop": ("drop", "r"), "lidar_drop": ("r", "drop"), "token": (None, None),
}


def check_damage(damage: str) -> str:
  """Returns `damage` if it names a mode of `DAMAGE_MODES`, else raises ValueError listing them."""
  if damage not in DAMAGE_MODES:
    raise ValueError(f"damage must be one of {', '.join(DAMAGE_MODES)}; got {damage!r}")
  return damage


def masked_patch_count(num_patches: int, ratio: float | jax.Array) -> int | jax.Array:
  """How many of `num_patches` are blanked at `ratio` (MAE's L - int(L (1 - ratio))); [] int32 if traced."""
  if isinstance(ratio, (int, float)):
    return num_patches - int(num_patches * (1.0 - ratio))
  return num_patches - jnp.floor(num_patches * (1.0 - jnp.asarray(ratio, jnp.float32))).astype(jnp.int32)


def sensor_ratios(damage: str, ratio: float | jax.Array) -> tuple[float | jax.Array, float | jax.Array]:
  """(camera ratio, LiDAR ratio) of patches blanked by `damage` at `ratio`: `ratio`, 1.0 (dropped) or 0.0."""
  pick = {"r": ratio, "drop": 1.0, None: 0.0}
  camera, lidar = _SENSOR_DAMAGE[check_damage(damage)]
  return pick[camera], pick[lidar]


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


def remove_points(points: jax.Array, valid: jax.Array, bev_mask: jax.Array, patch_px: int, bev_size: int, lidar,
                  drop_all: bool = False) -> tuple[jax.Array, jax.Array]:
  """Removes the LiDAR points whose BEV cell lies in a blanked patch (all points when `drop_all`).

  Args:
    points: [P, 4] x, y, z (m, LiDAR frame), intensity.
    valid: [P] bool.
    bev_mask: [S / p, S / p] bool, True = blanked patch.
    patch_px: cells per patch side; bev_size: S, cells per BEV side.
    lidar: the `LidarConfig` of the grid (its extent).
    drop_all: remove every point (the LiDAR is empty).

  Returns:
    (points [P, 4] with removed points zeroed, valid [P] False where removed).
  """
  row, col = metres_to_cells(lidar, points[:, 0], points[:, 1], bev_size, xp=jnp)  # [P] continuous cells
  row, col = jnp.floor(row), jnp.floor(col)
  inside = (row >= 0) & (row < bev_size) & (col >= 0) & (col < bev_size)  # [P], False for NaN
  patches = bev_size // patch_px
  pr = jnp.clip(row // patch_px, 0, patches - 1).astype(jnp.int32)
  pc = jnp.clip(col // patch_px, 0, patches - 1).astype(jnp.int32)
  removed = inside & bev_mask[pr, pc]  # [P]
  if drop_all:
    removed = jnp.ones_like(removed)
  keep = valid.astype(bool) & ~removed
  return jnp.where(removed[:, None], jnp.zeros((), points.dtype), points), keep


@flax.struct.dataclass
class DamagedFrame:
  """One frame as the encoder may see it (`damage_frame`)."""

  image: jax.Array  # [H, W, 3] in [0, 1], blanked patches 0
  lidar_bev: jax.Array  # [S, S, C] in [0, 1], blanked patches 0
  points: Optional[jax.Array]  # [P, 4] (None when no points were given), removed points zeroed
  valid: Optional[jax.Array]  # [P] bool, False for removed and padding points
  image_mask: jax.Array  # [H / p, W / p] bool, True = blanked camera patch
  bev_mask: jax.Array  # [S / p, S / p] bool, True = blanked BEV patch


def damage_frame(rng: jax.Array, image: jax.Array, lidar_bev: jax.Array, ratio: float | jax.Array, patch_px: int,
                 damage: str = "patch", mode: str = "frame", frame: jax.Array | int = 0,
                 points: Optional[jax.Array] = None, valid: Optional[jax.Array] = None, lidar=None) -> DamagedFrame:
  """Applies the sensor part of `damage` at `ratio` to one frame (jittable; vmap for a batch).

  Args:
    rng: the key (see the module docstring for the modes).
    image: [H, W, 3]; lidar_bev: [S, S, C]; H, W, S divisible by patch_px.
    ratio: fraction in [0, 1], a float or a traced [] array.
    patch_px: patch side in px / cells (model.token_px).
    damage: a mode of `DAMAGE_MODES` ('token' leaves the sensors intact).
    mode: 'frame' or 'episode'.
    frame: [] int, the frame index ('frame' mode).
    points, valid: optional raw LiDAR [P, 4] and [P] bool; with them,
      `lidar` (the `LidarConfig`) is needed to place the points on the grid.

  Returns:
    `DamagedFrame`.
  """
  if mode not in ("frame", "episode"):
    raise ValueError(f"mode must be 'frame' or 'episode', got {mode!r}")
  height, width = image.shape[-3], image.shape[-2]
  size = lidar_bev.shape[-2]
  if height % patch_px or width % patch_px or size % patch_px:
    raise ValueError(f"image {height}x{width} and BEV {size} must be divisible by patch_px={patch_px}")
  camera_ratio, lidar_ratio = sensor_ratios(damage, ratio)
  key = jax.random.fold_in(rng, frame) if mode == "frame" else rng
  key_image, key_bev = jax.random.split(key)
  image_mask = patch_mask(key_image, height // patch_px, width // patch_px, camera_ratio)
  bev_mask = patch_mask(key_bev, size // patch_px, size // patch_px, lidar_ratio)
  if points is not None:
    if lidar is None:
      raise ValueError("damage_frame with points needs lidar= (the LidarConfig of the BEV grid)")
    valid = jnp.ones(points.shape[:-1], bool) if valid is None else valid
    points, valid = remove_points(points, valid, bev_mask, patch_px, size, lidar, drop_all=damage == "lidar_drop")
  return DamagedFrame(image=apply_patch_mask(image, image_mask, patch_px),
                      lidar_bev=apply_patch_mask(lidar_bev, bev_mask, patch_px), points=points, valid=valid,
                      image_mask=image_mask, bev_mask=bev_mask)


def mask_patches(rng: jax.Array, image: jax.Array, lidar_bev: jax.Array, ratio: float | jax.Array, patch_px: int,
                 mode: str = "frame", frame: jax.Array | int = 0):
  """'patch' damage of one frame's camera image and LiDAR BEV (jittable; vmap for a batch).

  `damage_frame(..., damage='patch')` without points. Returns
  (image, lidar_bev, image_mask [H / p, W / p] bool, bev_mask [S / p, S / p] bool).
  """
  out = damage_frame(rng, image, lidar_bev, ratio, patch_px, "patch", mode, frame)
  return out.image, out.lidar_bev, out.image_mask, out.bev_mask


def token_keep(rng: jax.Array, ratio: float | jax.Array, segments: Sequence[int]) -> jax.Array:
  """[L] bool, True for the tokens the encoder sees under 'token' damage at `ratio`.

  MAE masking of one sample's token sequence, segment by segment (one
  segment of L tokens for a shared encoder; one per modality for separate
  encoders, each masked at the same ratio, as in training): of each segment
  of L_s tokens the int(L_s (1 - ratio)) with the smallest noise
  (uniform, from `rng`) are kept, the set `layers.masking.random_masking`
  keeps for the same noise. `ratio` may be traced.
  """
  noise = jax.random.uniform(rng, (sum(segments),))  # [L]
  return keep_from_noise(noise, ratio, segments)


def token_segments(config) -> tuple[int, ...]:
  """Token counts masked together: (N,) for a shared ViT, (N_image, N_bev) for separate encoders.

  Raises ValueError for networks without joint tokens (TransFuser, CNN late fusion).
  """
  m = config.model
  if m.architecture != "maskfuser" or m.late_fusion == "cnn":
    raise ValueError(f"'token' damage masks the joint tokens of a token model (a MaskFuser variant with a ViT or Swin "
                     f"late fusion); {config.name!r} (architecture {m.architecture!r}, late_fusion {m.late_fusion!r}) "
                     "has none: use a sensor damage mode (patch, patch_camera, patch_lidar, camera_drop, lidar_drop)")
  (ih, iw), (bh, bw) = token_grids(config)
  return (ih * iw + bh * bw,) if m.late_fusion == "vit_shared" else (ih * iw, bh * bw)


def check_token_ratios(config, ratios) -> None:
  """Raises ValueError when a ratio leaves no visible token in some segment (int(L_s (1 - r)) = 0)."""
  for ratio in ratios:
    for length in token_segments(config):
      if int(length * (1.0 - float(ratio))) == 0:
        raise ValueError(f"'token' damage at ratio {ratio} keeps int({length} * (1 - {ratio})) = 0 of {length} "
                         "tokens: nothing would be visible to the encoder; use a smaller ratio")


def keep_from_noise(noise: jax.Array, ratio: float | jax.Array, segments: Sequence[int]) -> jax.Array:
  """[..., L] bool: per segment, the tokens whose noise ranks below int(L_s (1 - ratio)) (MAE's kept set)."""
  keeps, start = [], 0
  for length in segments:
    seg = noise[..., start:start + length]  # [..., L_s]
    rank = jnp.argsort(jnp.argsort(seg, axis=-1), axis=-1)  # [..., L_s] position in the ranking
    keeps.append(rank < length - masked_patch_count(length, ratio))
    start += length
  if start != noise.shape[-1]:
    raise ValueError(f"token segments {tuple(segments)} sum to {start}, but the noise has {noise.shape[-1]} tokens")
  return jnp.concatenate(keeps, axis=-1)


def damage_inputs(keys: jax.Array, inputs, ratio: float | jax.Array, patch_px: int, lidar, damage: str = "patch",
                  mode: str = "episode", frame: jax.Array | int = 0):
  """`damage_frame` over a batch of model inputs: (damaged `SensorInput`, image masks, BEV masks).

  Args:
    keys: [B] keys, one per sample (its episode key in 'episode' mode).
    inputs: `mfjax.types.SensorInput` [B, ...]; its raw points, when present,
      lose the points of blanked patches. The target point is never touched.
    ratio: a float, a [] or a [B] array.
    patch_px, lidar, damage, mode, frame: as `damage_frame`.

  Returns:
    (SensorInput, image_mask [B, H / p, W / p] bool, bev_mask [B, S / p, S / p] bool).
  """
  ratio_axis = 0 if (hasattr(ratio, "ndim") and ratio.ndim == 1) else None
  one = lambda k, r, im, bev, pts, val: damage_frame(k, im, bev, r, patch_px, damage, mode, frame, pts, val, lidar)
  out = jax.vmap(one, in_axes=(0, ratio_axis, 0, 0, 0, 0))(
      keys, ratio, inputs.image, inputs.lidar_bev, inputs.lidar_points, inputs.lidar_valid)
  damaged = inputs.replace(image=out.image, lidar_bev=out.lidar_bev, lidar_points=out.points, lidar_valid=out.valid)
  return damaged, out.image_mask, out.bev_mask
