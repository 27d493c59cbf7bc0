"""Sensor damage blanks exactly the requested number of token patches, per frame or fixed per episode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.sensors import mask_patches, masked_patch_count


def _blank_patches(x, patch):
  h, w = x.shape[0] // patch, x.shape[1] // patch
  blocks = x.reshape(h, patch, w, patch, -1).transpose(0, 2, 1, 3, 4)
  zero = np.all(blocks == 0, axis=(2, 3, 4))
  intact = np.all(blocks == 1, axis=(2, 3, 4))
  assert np.all(zero | intact), "a patch is partly masked"
  return zero


@pytest.mark.parametrize("ratio", [0.25, 0.5, 0.75])
def test_masks_exactly_the_requested_patch_count(ratio):
  cpu = get_config("cpu")
  patch = cpu.model.token_px
  image = jnp.ones((cpu.camera.height, cpu.camera.width, 3))
  bev = jnp.ones((cpu.lidar.bev_size, cpu.lidar.bev_size, 2))
  fn = jax.jit(lambda k, f: mask_patches(k, image, bev, ratio, patch, "frame", f))
  out_image, out_bev, image_mask, bev_mask = jax.tree.map(np.asarray, fn(jax.random.PRNGKey(0), 3))
  n_image = (cpu.camera.height // patch) * (cpu.camera.width // patch)
  n_bev = (cpu.lidar.bev_size // patch) ** 2
  assert masked_patch_count(n_image, ratio) == n_image - int(n_image * (1 - ratio))
  np.testing.assert_array_equal(_blank_patches(out_image, patch), image_mask)
  np.testing.assert_array_equal(_blank_patches(out_bev, patch), bev_mask)
  assert image_mask.sum() == masked_patch_count(n_image, ratio)
  assert bev_mask.sum() == masked_patch_count(n_bev, ratio)


def test_frame_mode_changes_per_frame_episode_mode_does_not():
  image, bev = jnp.ones((64, 256, 3)), jnp.ones((128, 128, 2))
  key = jax.random.PRNGKey(7)
  frame = [np.asarray(mask_patches(key, image, bev, 0.5, 32, "frame", f)[2]) for f in range(4)]
  episode = [np.asarray(mask_patches(key, image, bev, 0.5, 32, "episode", f)[2]) for f in range(4)]
  assert any(not np.array_equal(frame[0], m) for m in frame[1:])
  assert all(np.array_equal(episode[0], m) for m in episode[1:])
  with pytest.raises(ValueError):
    mask_patches(key, image, bev, 0.5, 32, "sometimes")
