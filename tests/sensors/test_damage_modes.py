"""Every damage mode changes what the encoder sees, exactly as the mode says, and nothing else.

Pure damage functions on tiny-preset shapes (no network): camera and BEV
patches against a numpy block reference, LiDAR points against a numpy
point-in-blanked-patch reference, the histogram of the remaining points
against the blanked histogram, the target point and the labels untouched.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import ConfigError, get_config
from mfjax.encodings import bev_histogram
from mfjax.layers.masking import random_masking
from mfjax.sensors.damage import (DAMAGE_MODES, check_damage, damage_inputs, keep_from_noise, mask_patches,
                                  masked_patch_count, sensor_ratios)
from mfjax.synthetic import random_batch

CONFIG = get_config("tiny")
PATCH = CONFIG.model.token_px
RATIO = 0.5
BATCH = 2
HISTOGRAM = jax.jit(bev_histogram, static_argnums=2)  # everything jitted: eager ops each compile on their own


@pytest.fixture(scope="module")
def clean():
  inputs, labels = random_batch(jax.random.key(0), CONFIG, BATCH)
  points = np.asarray(inputs.lidar_points).copy()
  points[:, :, 0] = np.abs(points[:, :, 0]) % 40.0  # some points beyond the 32 m grid, most inside
  points = jnp.asarray(points)
  valid = jnp.asarray(np.arange(points.shape[1]) % 7 != 0)[None].repeat(BATCH, 0)  # padding points too
  inputs = inputs.replace(image=0.5 * inputs.image + 0.25, lidar_points=points, lidar_valid=valid,
                          lidar_bev=HISTOGRAM(points, valid, CONFIG.lidar))  # the BEV the points give
  return inputs, labels


@pytest.fixture(scope="module")
def damaged(clean):
  inputs, _ = clean
  keys = jax.random.split(jax.random.key(5), BATCH)
  fn = jax.jit(lambda k, x, d: damage_inputs(k, x, jnp.float32(RATIO), PATCH, CONFIG.lidar, d), static_argnums=2)
  return {mode: jax.tree.map(np.asarray, fn(keys, inputs, mode)) for mode in DAMAGE_MODES}


def _blocks(x):
  """[B, H, W, C] -> [B, H / p, W / p, p * p * C]."""
  b, h, w, c = x.shape
  return x.reshape(b, h // PATCH, PATCH, w // PATCH, PATCH, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, h // PATCH, w // PATCH, -1)


def _check_patches(out, original, mask, expected_count):
  out_b, orig_b = _blocks(out), _blocks(np.asarray(original))
  np.testing.assert_array_equal(out_b[mask], 0.0)  # blanked patches are exactly zero
  np.testing.assert_array_equal(out_b[~mask], orig_b[~mask])  # every other patch is untouched
  assert mask.sum(axis=(1, 2)).tolist() == [expected_count] * BATCH


@pytest.mark.parametrize("mode", DAMAGE_MODES)
def test_mode_damages_exactly_its_sensors(clean, damaged, mode):
  inputs, _ = clean
  out, image_mask, bev_mask = damaged[mode]
  n_image = image_mask[0].size
  n_bev = bev_mask[0].size
  camera_ratio, lidar_ratio = sensor_ratios(mode, RATIO)
  _check_patches(out.image, inputs.image, image_mask, masked_patch_count(n_image, camera_ratio))
  _check_patches(out.lidar_bev, inputs.lidar_bev, bev_mask, masked_patch_count(n_bev, lidar_ratio))
  np.testing.assert_array_equal(out.target_point, np.asarray(inputs.target_point))  # never touched

  # Points: removed exactly where their BEV cell lies in a blanked patch (all of them for lidar_drop).
  points, valid = np.asarray(inputs.lidar_points), np.asarray(inputs.lidar_valid)
  size, res = CONFIG.lidar.bev_size, CONFIG.lidar.range_m / CONFIG.lidar.bev_size
  row = np.floor((CONFIG.lidar.range_m - points[..., 0]) / res)
  col = np.floor((0.5 * CONFIG.lidar.range_m - points[..., 1]) / res)
  inside = (row >= 0) & (row < size) & (col >= 0) & (col < size)
  pr, pc = np.clip(row // PATCH, 0, size // PATCH - 1).astype(int), np.clip(col // PATCH, 0, size // PATCH - 1).astype(int)
  removed = inside & np.take_along_axis(bev_mask.reshape(BATCH, -1), pr * (size // PATCH) + pc, axis=1)
  if mode == "lidar_drop":
    removed = np.ones_like(removed)
    assert not out.lidar_valid.any() and not out.lidar_bev.any()  # the LiDAR is empty
  np.testing.assert_array_equal(out.lidar_valid, valid & ~removed)
  np.testing.assert_array_equal(out.lidar_points[removed], 0.0)
  np.testing.assert_array_equal(out.lidar_points[~removed], points[~removed])
  # What the pillar net reads equals what the histogram shows.
  np.testing.assert_array_equal(np.asarray(HISTOGRAM(out.lidar_points, out.lidar_valid, CONFIG.lidar)), out.lidar_bev)
  if mode in ("patch", "patch_camera", "patch_lidar", "camera_drop", "lidar_drop"):
    assert (image_mask.any() or bev_mask.any())
  if mode == "camera_drop":
    assert not out.image.any()  # black camera
  if mode == "token":  # sensors intact: the tokens are masked in the network
    for name in ("image", "lidar_bev", "lidar_points", "lidar_valid"):
      np.testing.assert_array_equal(getattr(out, name), np.asarray(getattr(inputs, name)))


def test_labels_are_not_an_input_of_the_damage(clean):
  """Training's augmentation returns only inputs; the labels it is trained on are the caller's, unchanged."""
  from mfjax.train.step import augment_inputs

  inputs, labels = clean
  before = jax.tree.map(np.asarray, labels)
  augment = jax.jit(augment_inputs, static_argnums=(3, 4, 5, 6))
  for mode in ("patch", "camera_drop", "lidar_drop"):
    out = augment(inputs, jax.random.key(1), jnp.arange(BATCH), RATIO, PATCH, mode, CONFIG.lidar)
    assert type(out) is type(inputs)
    np.testing.assert_array_equal(np.asarray(out.target_point), np.asarray(inputs.target_point))
  jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, labels), before)


def test_patch_mode_is_todays_mask_patches(clean, damaged):
  inputs, _ = clean
  keys = jax.random.split(jax.random.key(5), BATCH)
  out, image_mask, bev_mask = damaged["patch"]
  one = jax.jit(lambda k, im, bev: mask_patches(k, im, bev, RATIO, PATCH, mode="episode"))
  for b in range(BATCH):
    image, bev, im, bm = one(keys[b], inputs.image[b], inputs.lidar_bev[b])
    np.testing.assert_array_equal(np.asarray(im), image_mask[b])
    np.testing.assert_array_equal(np.asarray(bm), bev_mask[b])
    np.testing.assert_array_equal(np.asarray(image), out.image[b])


@pytest.mark.parametrize("ratio", [0.25, 0.5, 0.75])
@pytest.mark.parametrize("segments", [(12,), (4, 8)])
def test_token_keep_is_maes_kept_set(ratio, segments):
  noise = jax.random.uniform(jax.random.key(3), (3, sum(segments)))
  keep = np.asarray(jax.jit(keep_from_noise, static_argnums=2)(noise, jnp.float32(ratio), segments))  # traced ratio
  masking = jax.jit(lambda tokens, n: random_masking(None, tokens, ratio, n)[1])
  start = 0
  for length in segments:
    mask = masking(jnp.zeros((3, length, 1)), noise[:, start:start + length])
    np.testing.assert_array_equal(keep[:, start:start + length], np.asarray(mask) == 0)
    assert (keep[:, start:start + length].sum(1) == int(length * (1 - ratio))).all()
    start += length


def test_unknown_modes_are_refused():
  with pytest.raises(ValueError, match="damage must be one of"):
    check_damage("mud")
  with pytest.raises(ConfigError, match="augment_damage"):
    get_config("tiny", overrides=["train.augment_damage=mud"])
  with pytest.raises(ConfigError, match="augment_ratio_draw must be 'fixed' or 'uniform'"):
    get_config("tiny", overrides=["train.augment_ratio_draw=beta"])
  with pytest.raises(ConfigError, match="augment_ratio_draw='uniform' draws a ratio per sample"):
    get_config("tiny", overrides=["train.augment_ratio_draw=uniform", "train.augment_damage=token"])
