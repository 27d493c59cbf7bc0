"""RegNetY trunk: paper shapes, no batch norm, block structure, a finite differentiable forward."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.models.backbone import RegNetBlock, RegNetStage, RegNetTrunk, Stem, stage_kwargs


def _shapes(module, x_shape, dtype=jnp.float32):
  """(variables, outputs) as ShapeDtypeStructs: traces, compiles nothing."""
  x = jax.ShapeDtypeStruct(x_shape, dtype)
  return jax.eval_shape(lambda x: module.init_with_output(jax.random.key(0), x)[::-1], x)


@pytest.mark.parametrize(
    "input_shape, stage1, stage2",
    [
        ((2, 160, 704, 3), (2, 40, 176, 72), (2, 20, 88, 216)),  # camera
        ((2, 256, 256, 2), (2, 64, 64, 72), (2, 32, 32, 216)),  # LiDAR histogram
        ((2, 256, 256, 33), (2, 64, 64, 72), (2, 32, 32, 216)),  # LiDAR pillars
    ],
)
def test_paper_shapes_and_params_only(input_shape, stage1, stage2):
  config = get_config("paper").model
  variables, (out, aux) = _shapes(RegNetTrunk(config), input_shape)
  assert aux["stem"].shape == (input_shape[0], input_shape[1] // 2, input_shape[2] // 2, config.stem_width)
  assert aux["stage1"].shape == stage1
  assert aux["stage2"].shape == stage2 == out.shape
  assert set(variables) == {"params"}  # no 'batch_stats': the paper disables batch norm
  names = {"/".join(str(k.key) for k in path) for path, _ in jax.tree_util.tree_leaves_with_path(variables)}
  assert not any("batch" in name.lower() for name in names)
  params = variables["params"]
  assert set(params["stage1"]) == {f"block{i}" for i in range(config.stage_depths[0])}
  assert set(params["stage2"]) == {f"block{i}" for i in range(config.stage_depths[1])}


def test_bfloat16_computes_in_bfloat16_with_float32_params():
  config = dataclasses.replace(get_config("paper").model, dtype="bfloat16")
  variables, (out, aux) = _shapes(RegNetTrunk(config), (1, 64, 64, 3))
  assert out.dtype == jnp.bfloat16 and aux["stage1"].dtype == jnp.bfloat16
  assert {leaf.dtype for leaf in jax.tree_util.tree_leaves(variables)} == {jnp.dtype(jnp.float32)}


def test_block_structure_grouped_conv_se_and_shortcut():
  # Paper stage 1 first block: 32 -> 72 channels, stride 2, groups 72 / 24 = 3, SE on 0.25 * 32 = 8.
  variables, y = _shapes(RegNetBlock(width=72, group_width=24, se_ratio=0.25, norm_groups=8, stride=2), (1, 16, 16, 32))
  p = variables["params"]
  assert y.shape == (1, 8, 8, 72)
  assert p["conv2"]["kernel"].shape == (3, 3, 24, 72)  # grouped: each filter sees one group of 24
  assert p["se"]["reduce"]["kernel"].shape == (72, 8)
  assert p["se"]["expand"]["kernel"].shape == (8, 72)
  assert p["shortcut_conv"]["kernel"].shape == (1, 1, 32, 72)
  assert "bias" not in p["conv1"] and "scale" in p["norm3"]
  # Same shape in and out: identity shortcut; se_ratio 0: no SE.
  variables, y = _shapes(RegNetBlock(width=72, group_width=24, se_ratio=0.0, stride=1), (1, 16, 16, 72))
  assert y.shape == (1, 16, 16, 72)
  assert not {"se", "shortcut_conv", "shortcut_norm"} & set(variables["params"])
  # Only the first block of a stage strides and projects its shortcut.
  variables, y = _shapes(RegNetStage(width=72, depth=3, group_width=24), (1, 16, 16, 32))
  assert y.shape == (1, 8, 8, 72)
  assert "shortcut_conv" in variables["params"]["block0"]
  assert "shortcut_conv" not in variables["params"]["block1"] and "shortcut_conv" not in variables["params"]["block2"]


def test_tiny_forward_is_finite_and_differentiable():
  config = get_config("tiny")
  model = config.model
  image = jax.random.uniform(jax.random.key(1), (2, config.camera.height, config.camera.width, 3))  # [B, H, W, 3]
  trunk = RegNetTrunk(model)
  params = jax.jit(trunk.init)(jax.random.key(0), image)["params"]
  stem, stage1 = Stem(model.stem_width, model.norm_groups), RegNetStage(**stage_kwargs(model, 0))
  weights = jax.random.normal(jax.random.key(2), (2, 4, 16, model.stage_widths[1]))  # [B, H/8, W/8, w2]

  @jax.jit
  def loss_and_grads(params, image):
    def loss_fn(params, image):
      out, aux = trunk.apply({"params": params}, image)
      # The pieces, called one by one with the trunk's params, give the trunk's stage-1 map.
      x0 = stem.apply({"params": params["stem"]}, image)
      x1 = stage1.apply({"params": params["stage1"]}, x0)
      return jnp.sum(out * weights), (out, jnp.max(jnp.abs(x1 - aux["stage1"])))

    return jax.value_and_grad(loss_fn, argnums=(0, 1), has_aux=True)(params, image)

  (loss, (out, pieces_error)), (grads, image_grad) = loss_and_grads(params, image)
  assert out.shape == (2, 4, 16, model.stage_widths[1])
  assert np.isfinite(float(loss)) and np.all(np.isfinite(out))
  assert float(pieces_error) == 0.0
  assert np.all(out >= 0)  # ReLU after the residual add
  assert np.all(np.isfinite(image_grad)) and np.any(image_grad != 0)
  for path, grad in jax.tree_util.tree_leaves_with_path(grads):
    name = jax.tree_util.keystr(path)
    assert np.all(np.isfinite(grad)), name
    # The tiny preset's SE has 2 hidden ReLU units on positive inputs; both can be off at init.
    if "'se'" not in name:
      assert np.any(grad != 0), f"zero gradient at {name}"


def test_dense_grouped_conv_equals_native():
  """The block-diagonal 'dense' implementation computes exactly XLA's grouped convolution."""
  from mfjax.models.backbone import GroupedConv

  x = jax.random.normal(jax.random.key(0), (2, 9, 11, 12))
  native = GroupedConv(18, 3, stride=2, groups=3, implementation="native")
  dense = GroupedConv(18, 3, stride=2, groups=3, implementation="dense")
  params = native.init(jax.random.key(1), x)
  assert params["params"]["kernel"].shape == (3, 3, 4, 18)
  np.testing.assert_allclose(dense.apply(params, x), native.apply(params, x), rtol=1e-5, atol=1e-5)
