"""Prediction heads of MaskFuser: perception decoders, CenterNet, reconstruction, waypoints.

All modules are NHWC, keep float32 parameters and compute in `dtype`; every
head returns float32 so that losses never see bfloat16 logits.

* `PerceptionDecoder`: TransFuser-style convolutional decoder from a token grid
  to a dense map (depth and semantics on the image token grid, BEV
  segmentation and the CenterNet feature map on the BEV token grid).
* `CenterNetHead`: heatmap / yaw-bin / box-regression branches (TransFuser's
  LiDAR CenterNet head, one vehicle class).
* `ReconstructionHead`: the per-token MLP that reconstructs raw sensor patches
  from the MAE decoder tokens (paper Eq. "mse").
* `WaypointGRU`: joint tokens -> z in R^256 -> autoregressive GRU over
  waypoint deltas (paper "Waypoints Prediction", TransFuser 2022).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any

# Prior probability of a vehicle centre used to initialise the heatmap bias
# (CenterNet / TransFuser `bias_init_with_prob(0.1)`).
HEATMAP_PRIOR = 0.1
# Std of the normal init of the last 1x1 conv of every CenterNet branch
# (mmdet/TransFuser `normal_init(std=0.001)` for the regression branches).
HEAD_KERNEL_STD = 1e-3


def _upsample_count(in_hw: tuple[int, int], out_hw: tuple[int, int]) -> int:
  """Largest n with in * 2^n <= out on both axes (0 when out is not larger)."""
  n = 0
  while in_hw[0] * 2 ** (n + 1) <= out_hw[0] and in_hw[1] * 2 ** (n + 1) <= out_hw[1]:
    n += 1
  return n


class PerceptionDecoder(nn.Module):
  """Token grid -> dense prediction map (TransFuser's perception decoders).

  1x1 conv + ReLU to `channels`, then `num_upsamples` x (bilinear 2x upsample
  -> 3x3 conv -> ReLU), a bilinear resize to exactly `out_hw` (a no-op when the
  doublings already hit it), and a 3x3 conv -> ReLU -> 1x1 conv to
  `out_channels`.

  Examples (paper preset): image tokens [B, 5, 22, 512] -> depth [B, 160, 704, 1]
  (5 doublings); BEV tokens [B, 8, 8, 512] -> BEV logits [B, 64, 64, 3]
  (3 doublings).
  """

  channels: int = 64  # width of every intermediate conv
  out_channels: int = 1  # 1 for depth, 7 for semantics, 3 for BEV segmentation
  out_hw: tuple[int, int] = (160, 704)  # exact output size (rows, columns)
  num_upsamples: Optional[int] = None  # None: as many 2x steps as fit into out_hw
  sigmoid: bool = False  # apply a sigmoid to the output (depth in [0, 1])
  dtype: Dtype = jnp.float32  # compute dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    """[B, h0, w0, D] -> [B, out_h, out_w, out_channels] float32."""
    conv = lambda features, kernel, name: nn.Conv(
        features, (kernel, kernel), padding="SAME", dtype=self.dtype, param_dtype=jnp.float32, name=name
    )
    x = nn.relu(conv(self.channels, 1, "project")(x))  # [B, h0, w0, C]
    steps = self.num_upsamples
    if steps is None:
      steps = _upsample_count(x.shape[1:3], self.out_hw)
    for i in range(steps):
      b, h, w, c = x.shape
      x = jax.image.resize(x, (b, 2 * h, 2 * w, c), method="bilinear")  # [B, 2h, 2w, C]
      x = nn.relu(conv(self.channels, 3, f"up_{i}")(x))  # [B, 2h, 2w, C]
    if tuple(x.shape[1:3]) != tuple(self.out_hw):
      x = jax.image.resize(x, (x.shape[0], *self.out_hw, x.shape[-1]), method="bilinear")  # [B, H, W, C]
    x = nn.relu(conv(self.channels, 3, "head_conv")(x))  # [B, H, W, C]
    x = conv(self.out_channels, 1, "head_out")(x).astype(jnp.float32)  # [B, H, W, out]
    return nn.sigmoid(x) if self.sigmoid else x


class CenterNetHead(nn.Module):
  """CenterNet branches on a BEV feature map (one class: vehicle).

  Each output is its own 3x3 conv -> ReLU -> 1x1 conv branch. The heatmap's
  last bias starts at -log((1 - 0.1) / 0.1) so that sigmoid(heatmap) starts at
  the prior 0.1; the last kernels of all branches start at N(0, 0.001^2).

  Returns a dict named like the `Predictions` fields:
    heatmap: [B, s, s] logits of a vehicle centre in the cell;
    yaw_class: [B, s, s, num_yaw_bins] logits;
    box_regression: [B, s, s, 5] = length, width (m), centre offset
      (row, column; cells in [0, 1)), yaw residual (rad) -- see
      `mfjax.encodings.centernet`.
  """

  channels: int = 64  # width of the 3x3 conv of each branch
  num_yaw_bins: int = 12
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, features: jax.Array) -> dict[str, jax.Array]:
    """features: [B, s, s, C] -> dict of float32 maps (see the class docstring)."""
    prior_bias = -math.log((1.0 - HEATMAP_PRIOR) / HEATMAP_PRIOR)

    def branch(out: int, name: str, bias_init=nn.initializers.zeros) -> jax.Array:
      x = nn.Conv(self.channels, (3, 3), padding="SAME", dtype=self.dtype, param_dtype=jnp.float32, name=f"{name}_conv")(
          features
      )  # [B, s, s, C]
      x = nn.Conv(
          out,
          (1, 1),
          dtype=self.dtype,
          param_dtype=jnp.float32,
          kernel_init=nn.initializers.normal(HEAD_KERNEL_STD),
          bias_init=bias_init,
          name=f"{name}_out",
      )(nn.relu(x))  # [B, s, s, out]
      return x.astype(jnp.float32)

    heatmap = branch(1, "heatmap", nn.initializers.constant(prior_bias))[..., 0]  # [B, s, s]
    yaw_class = branch(self.num_yaw_bins, "yaw_class")  # [B, s, s, Y]
    box_regression = branch(5, "box_regression")  # [B, s, s, 5]
    return {"heatmap": heatmap, "yaw_class": yaw_class, "box_regression": box_regression}


class ReconstructionHead(nn.Module):
  """Per-token MLP (Dense -> GELU -> Dense) from decoder tokens to raw sensor patches.

  tokens [B, N, D] -> [B, N, out_dim] float32, where out_dim is the flattened
  patch length (model.token_px^2 * 3 for camera tokens, * 2 for LiDAR
  histogram tokens), in `mfjax.layers.patches.patchify` order.
  """

  hidden: int = 512
  out_dim: int = 3072
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens: jax.Array) -> jax.Array:
    x = nn.Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32, name="hidden")(tokens)  # [B, N, hidden]
    x = nn.gelu(x, approximate=False)  # torch's nn.GELU
    x = nn.Dense(self.out_dim, dtype=self.dtype, param_dtype=jnp.float32, name="out")(x)  # [B, N, out_dim]
    return x.astype(jnp.float32)


class WaypointGRU(nn.Module):
  """Joint tokens and target point -> future waypoints (paper "Waypoints Prediction").

  z = ReLU(Dense_hidden(flatten(ReLU(Dense_token_dim(tokens))))) is the
  observation state (z in R^256 in the paper) and the GRU's initial hidden
  state. Step t feeds [w_{t-1}, target_point] (4 numbers, w_0 = (0, 0)) to a
  GRU cell, a Dense(2) reads the delta from the new hidden state and
  w_t = w_{t-1} + delta_t.

  The token count N must be the same at init and apply (it fixes the flatten
  width); N = 1 is the pooled vector of the CNN late fusion.
  """

  num_waypoints: int = 4  # T
  hidden: int = 256  # z and GRU hidden width
  token_dim: int = 32  # per-token projection before flattening
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, tokens: jax.Array, target_point: jax.Array) -> jax.Array:
    """
    Args:
      tokens: [B, N, D] joint tokens (or [B, 1, D] pooled features).
      target_point: [B, 2] m, vehicle frame (x forward, y left).

    Returns:
      [B, T, 2] float32 waypoints, m, vehicle frame.
    """
    b = tokens.shape[0]
    x = nn.Dense(self.token_dim, dtype=self.dtype, param_dtype=jnp.float32, name="token_proj")(tokens)  # [B, N, t]
    x = nn.relu(x).reshape(b, -1)  # [B, N*t]
    z = nn.relu(nn.Dense(self.hidden, dtype=self.dtype, param_dtype=jnp.float32, name="to_z")(x))  # [B, hidden]
    return _gru_waypoints(z, target_point, self.num_waypoints, self.hidden, self.dtype)


def _gru_waypoints(z: jax.Array, target_point: jax.Array, num_waypoints: int, hidden: int, dtype: Dtype) -> jax.Array:
  """The autoregressive GRU decoder from z [B, hidden]; call inside a compact module (owns 'gru', 'delta')."""
  cell = nn.GRUCell(hidden, dtype=dtype, param_dtype=jnp.float32, name="gru")
  to_delta = nn.Dense(2, dtype=dtype, param_dtype=jnp.float32, name="delta")
  target_point = target_point.astype(jnp.float32)  # [B, 2]
  waypoint = jnp.zeros((z.shape[0], 2), jnp.float32)  # [B, 2]
  state = z
  waypoints = []
  for _ in range(num_waypoints):
    step_in = jnp.concatenate([waypoint, target_point], axis=-1)  # [B, 4]
    state, _ = cell(state, step_in)  # [B, hidden]
    waypoint = waypoint + to_delta(state).astype(jnp.float32)  # [B, 2]
    waypoints.append(waypoint)
  return jnp.stack(waypoints, axis=1)  # [B, T, 2]


class JoinGRU(nn.Module):
  """TransFuser 2022's waypoint decoder: the `join` MLP, then the same GRU as `WaypointGRU`.

  fused [B, F] -> join (Dense -> ReLU for each of `join_widths`, paper
  512 -> 256 -> 128 -> 64) -> z [B, join_widths[-1]], the GRU's initial
  hidden state; the GRU steps on [w_{t-1}, target point] and predicts deltas.
  Returns [B, T, 2] float32 waypoints, m, vehicle frame.
  """

  num_waypoints: int = 4
  join_widths: tuple[int, ...] = (256, 128, 64)
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, fused: jax.Array, target_point: jax.Array) -> jax.Array:
    z = fused
    for i, width in enumerate(self.join_widths):
      z = nn.relu(nn.Dense(width, dtype=self.dtype, param_dtype=jnp.float32, name=f"join_{i}")(z))  # [B, width]
    return _gru_waypoints(z, target_point, self.num_waypoints, self.join_widths[-1], self.dtype)
