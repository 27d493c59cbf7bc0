"""patchify / unpatchify: MAE order, exact inverse, clear errors."""

import numpy as np
import pytest

from mfjax.layers.patches import patchify, unpatchify


def _numpy_patchify(images, p):
  b, height, width, c = images.shape
  out = []
  for i in range(height // p):
    for j in range(width // p):
      patch = images[:, i * p:(i + 1) * p, j * p:(j + 1) * p, :]  # [B, p, q, C]
      out.append(patch.reshape(b, -1))  # (p, q, c) order
  return np.stack(out, axis=1)


def test_patchify_matches_numpy_loop_and_round_trips():
  images = np.random.default_rng(0).normal(size=(2, 8, 12, 3)).astype(np.float32)
  patches = np.asarray(patchify(images, 4))
  assert patches.shape == (2, 6, 48)
  np.testing.assert_array_equal(patches, _numpy_patchify(images, 4))
  back = np.asarray(unpatchify(patches, 4, (2, 3), 3))
  np.testing.assert_array_equal(back, images)


def test_patch_order_is_row_major_with_channels_last():
  # Value encodes (row, col, channel) so the order is checked explicitly.
  rows, cols, chans = np.meshgrid(np.arange(4), np.arange(6), np.arange(2), indexing="ij")
  images = (100 * rows + 10 * cols + chans)[None].astype(np.float32)  # [1, 4, 6, 2]
  patches = np.asarray(patchify(images, 2))  # [1, 6, 8]
  # Patch 1 is grid cell (0, 1): pixels rows 0-1, cols 2-3.
  np.testing.assert_array_equal(patches[0, 1], [20, 21, 30, 31, 120, 121, 130, 131])
  # Patch 3 is grid cell (1, 0).
  assert patches[0, 3, 0] == 200


def test_errors_on_bad_shapes():
  with pytest.raises(ValueError, match="not divisible"):
    patchify(np.zeros((1, 10, 12, 3)), 4)
  with pytest.raises(ValueError, match="B, H, W, C"):
    patchify(np.zeros((10, 12, 3)), 4)
  with pytest.raises(ValueError, match="do not fill"):
    unpatchify(np.zeros((1, 5, 48)), 4, (2, 3), 3)
  with pytest.raises(ValueError, match="patch length"):
    unpatchify(np.zeros((1, 6, 47)), 4, (2, 3), 3)


def test_patch_embed_is_the_strided_convolution_it_replaces():
  """`PatchEmbed` (a matmul over patches) = a p x p, stride-p VALID convolution, with nn.Conv's parameters."""
  import flax.linen as nn
  import jax

  from mfjax.layers import PatchEmbed

  class ConvEmbed(nn.Module):  # the embedding as a convolution: nn.Conv, auto-named Conv_0
    @nn.compact
    def __call__(self, x):
      return nn.Conv(7, (4, 4), strides=(4, 4), padding="VALID")(x)

  x = np.asarray(jax.random.normal(jax.random.key(0), (2, 8, 12, 5)), np.float64)
  params = PatchEmbed(7, 4).init(jax.random.key(1), x.astype(np.float32))
  conv_params = ConvEmbed().init(jax.random.key(1), x.astype(np.float32))
  # The same tree and initial values from the same key: checkpoints of either load into the other.
  assert jax.tree.structure(params) == jax.tree.structure(conv_params)
  assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(conv_params)))
  kernel = np.asarray(params["params"]["Conv_0"]["kernel"], np.float64)  # [p, p, C, D]
  assert kernel.shape == (4, 4, 5, 7) and np.std(kernel) > 0.05 and not np.any(params["params"]["Conv_0"]["bias"])
  bias = np.linspace(-1.0, 1.0, 7)
  params = {"params": {"Conv_0": {"kernel": kernel.astype(np.float32), "bias": bias.astype(np.float32)}}}
  out = np.asarray(PatchEmbed(7, 4).apply(params, x.astype(np.float32)))
  # numpy: token i * 3 + j is patch (i, j) of the 2 x 3 grid, contracted with the kernel over (p, q, c).
  reference = np.stack([np.stack([np.einsum("pqc,pqcd->d", x[b, 4 * i:4 * i + 4, 4 * j:4 * j + 4], kernel) + bias
                                  for i in range(2) for j in range(3)]) for b in range(2)])
  np.testing.assert_allclose(out, reference, rtol=1e-5, atol=1e-5)
  convolved = np.asarray(ConvEmbed().apply(params, x.astype(np.float32)))
  np.testing.assert_allclose(out, convolved.reshape(2, 6, 7), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="not divisible by patch size 4"):
    PatchEmbed(7, 4).init(jax.random.key(1), np.zeros((1, 6, 12, 5), np.float32))
