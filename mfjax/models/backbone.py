"""RegNetY-style CNN trunk pieces shared by the image and the LiDAR branch.

MaskFuser (like TransFuser) runs two RegNetY-3.2GF trunks, one on the
stitched camera image and one on the LiDAR BEV, and fuses them after each
stage. The model calls the pieces in order so it can fuse in between:

    x = Stem(...)(image)            # [B, H/2, W/2, stem_width]
    x1 = RegNetStage(...)(x)        # [B, H/4, W/4, stage_widths[0]]
    ... fuse x1 with the other branch ...
    x2 = RegNetStage(...)(x1)       # [B, H/8, W/8, stage_widths[1]]

`RegNetTrunk` runs the three for users who want the trunk alone.

All maps are NHWC. The paper disables batch norm, so every norm here is a
GroupNorm and the modules only own a 'params' collection. Params are float32;
computations run in the module's `dtype`. Convolutions pad like PyTorch
(symmetric `kernel // 2`), so a stride-2 layer maps an even side n to n / 2.

Paper shapes: image [B, 160, 704, 3] -> stage 1 [B, 40, 176, 72] -> stage 2
[B, 20, 88, 216]; LiDAR [B, 256, 256, C] -> [B, 64, 64, 72] -> [B, 32, 32, 216].
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfjax.configs import ModelConfig

Dtype = Any

# He initialisation on fan-out, as torchvision and timm initialise RegNet convs.
conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def _conv(features: int, kernel: int, stride: int = 1, groups: int = 1, dtype: Dtype = jnp.float32, name: str | None = None) -> nn.Conv:
  """A bias-free convolution (a GroupNorm follows) with PyTorch-style padding."""
  pad = kernel // 2
  return nn.Conv(
      features,
      (kernel, kernel),
      strides=(stride, stride),
      padding=((pad, pad), (pad, pad)),
      feature_group_count=groups,
      use_bias=False,
      kernel_init=conv_init,
      dtype=dtype,
      param_dtype=jnp.float32,
      name=name,
  )


class GroupedConv(nn.Module):
  """Bias-free k x k grouped convolution with two equivalent implementations.

  The kernel parameter is [k, k, C_in / groups, C_out], as `nn.Conv` with
  `feature_group_count=groups` stores it, so checkpoints do not depend on the
  implementation. 'native' calls XLA's grouped convolution; 'dense' expands the
  kernel to its block-diagonal [k, k, C_in, C_out] form and runs one dense
  convolution: `groups` times the FLOPs, but several times faster on XLA CPU,
  whose grouped convolutions are slow (experiments/bench_model.py).
  """

  features: int
  kernel: int = 3
  stride: int = 1
  groups: int = 1
  implementation: str = "native"  # 'native' | 'dense'
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    c_in, g, k = x.shape[-1], self.groups, self.kernel
    if c_in % g or self.features % g:
      raise ValueError(f"{g} groups do not divide {c_in} input / {self.features} output channels")
    kernel = self.param("kernel", conv_init, (k, k, c_in // g, self.features), jnp.float32).astype(self.dtype)
    if self.implementation == "dense" and g > 1:
      blocks = kernel.reshape(k, k, c_in // g, g, self.features // g)  # [k, k, Cin/g, g, Cout/g]
      kernel = jnp.einsum("hwcgo,Gg->hwGcgo", blocks, jnp.eye(g, dtype=kernel.dtype)).reshape(k, k, c_in, self.features)
      g = 1
    elif self.implementation not in ("native", "dense"):
      raise ValueError(f"grouped conv implementation must be 'native' or 'dense', got {self.implementation!r}")
    pad = k // 2
    return jax.lax.conv_general_dilated(
        x.astype(self.dtype), kernel, (self.stride, self.stride), ((pad, pad), (pad, pad)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=g,
    )  # [B, H/s, W/s, C_out]


def _norm(groups: int, dtype: Dtype, name: str | None = None) -> nn.GroupNorm:
  return nn.GroupNorm(num_groups=groups, dtype=dtype, param_dtype=jnp.float32, name=name)


class Stem(nn.Module):
  """3x3 conv stride 2 -> GroupNorm -> ReLU: [B, H, W, C] -> [B, H/2, W/2, width]."""

  width: int = 32  # output channels (model.stem_width)
  norm_groups: int = 8  # GroupNorm groups
  dtype: Dtype = jnp.float32  # compute dtype; params stay float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    x = _conv(self.width, 3, stride=2, dtype=self.dtype, name="conv")(x)  # [B, H/2, W/2, width]
    x = _norm(self.norm_groups, self.dtype, name="norm")(x)  # [B, H/2, W/2, width]
    return nn.relu(x)


class SqueezeExcitation(nn.Module):
  """Channel gating: x * sigmoid(W2 relu(W1 mean_hw(x))), as in RegNetY."""

  hidden: int  # reduced channels (se_ratio x the block's input width)
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    dense = lambda features, name: nn.Dense(features, dtype=self.dtype, param_dtype=jnp.float32, name=name)
    s = jnp.mean(x, axis=(-3, -2), keepdims=True)  # [B, 1, 1, C]
    s = nn.relu(dense(self.hidden, "reduce")(s))  # [B, 1, 1, hidden]
    s = nn.sigmoid(dense(x.shape[-1], "expand")(s))  # [B, 1, 1, C]
    return x * s  # [B, H, W, C]


class RegNetBlock(nn.Module):
  """One RegNetY bottleneck block (bottleneck ratio 1).

  1x1 conv-GN-ReLU, 3x3 grouped conv (stride) - GN - ReLU, squeeze-excitation
  (hidden = round(se_ratio x input width), skipped when se_ratio = 0),
  1x1 conv - GN; shortcut = 1x1 conv (stride) + GN when the shape changes,
  identity otherwise; ReLU after the add.
  [B, H, W, C_in] -> [B, H/stride, W/stride, width].
  """

  width: int  # output (and bottleneck) channels
  group_width: int = 24  # channels per group of the 3x3 conv
  se_ratio: float = 0.25  # relative to the block's input width; 0 disables SE
  norm_groups: int = 8
  stride: int = 1
  grouped_conv: str = "native"  # GroupedConv implementation: 'native' | 'dense'
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    in_width = x.shape[-1]
    groups = self.width // self.group_width
    y = _conv(self.width, 1, dtype=self.dtype, name="conv1")(x)  # [B, H, W, width]
    y = nn.relu(_norm(self.norm_groups, self.dtype, name="norm1")(y))
    y = GroupedConv(self.width, 3, self.stride, groups, self.grouped_conv, self.dtype, name="conv2")(y)  # [B, H/s, W/s, width]
    y = nn.relu(_norm(self.norm_groups, self.dtype, name="norm2")(y))
    if self.se_ratio > 0:
      hidden = max(1, int(round(self.se_ratio * in_width)))
      y = SqueezeExcitation(hidden, dtype=self.dtype, name="se")(y)  # [B, H/s, W/s, width]
    y = _conv(self.width, 1, dtype=self.dtype, name="conv3")(y)  # [B, H/s, W/s, width]
    y = _norm(self.norm_groups, self.dtype, name="norm3")(y)
    shortcut = x.astype(self.dtype)  # [B, H, W, C_in]
    if self.stride != 1 or in_width != self.width:
      shortcut = _conv(self.width, 1, stride=self.stride, dtype=self.dtype, name="shortcut_conv")(x)  # [B, H/s, W/s, width]
      shortcut = _norm(self.norm_groups, self.dtype, name="shortcut_norm")(shortcut)
    return nn.relu(y + shortcut)  # [B, H/s, W/s, width]


class RegNetStage(nn.Module):
  """`depth` RegNetY blocks; the first one strides and changes the width.

  [B, H, W, C_in] -> [B, H/stride, W/stride, width].
  """

  width: int  # output channels
  depth: int  # number of blocks
  group_width: int = 24
  se_ratio: float = 0.25
  norm_groups: int = 8
  stride: int = 2  # applied in the first block
  grouped_conv: str = "native"  # GroupedConv implementation: 'native' | 'dense'
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for index in range(self.depth):
      x = RegNetBlock(
          width=self.width,
          group_width=self.group_width,
          se_ratio=self.se_ratio,
          norm_groups=self.norm_groups,
          stride=self.stride if index == 0 else 1,
          grouped_conv=self.grouped_conv,
          dtype=self.dtype,
          name=f"block{index}",
      )(x)  # [B, H/stride, W/stride, width]
    return x


def stage_kwargs(config: ModelConfig, stage: int) -> dict[str, Any]:
  """RegNetStage arguments for stage 0 or 1 of `config`'s trunk."""
  return dict(
      width=config.stage_widths[stage],
      depth=config.stage_depths[stage],
      group_width=config.group_width,
      se_ratio=config.se_ratio,
      norm_groups=config.norm_groups,
      stride=2,
      grouped_conv=config.grouped_conv,
      dtype=jnp.dtype(config.dtype),
  )


class RegNetTrunk(nn.Module):
  """Stem -> stage 1 -> stage 2, with no fusion in between.

  Returns:
    (x2, aux): x2 [B, H/8, W/8, stage_widths[1]] the stage-2 map; aux has
    'stem' [B, H/2, W/2, stem_width], 'stage1' [B, H/4, W/4, stage_widths[0]]
    and 'stage2' (= x2).
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, x: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    c = self.config
    dtype = jnp.dtype(c.dtype)
    x0 = Stem(c.stem_width, c.norm_groups, dtype=dtype, name="stem")(x)  # [B, H/2, W/2, stem]
    x1 = RegNetStage(**stage_kwargs(c, 0), name="stage1")(x0)  # [B, H/4, W/4, w1]
    x2 = RegNetStage(**stage_kwargs(c, 1), name="stage2")(x1)  # [B, H/8, W/8, w2]
    return x2, {"stem": x0, "stage1": x1, "stage2": x2}
