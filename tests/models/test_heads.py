"""Heads: paper-preset shapes (eval_shape), CenterNet prior, waypoint GRU behaviour."""

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import get_config
from mfjax.models.heads import CenterNetHead, PerceptionDecoder, ReconstructionHead, WaypointGRU

PAPER = get_config("paper")


def _shapes(module, *inputs):
  """Output shapes/dtypes of module.init + apply, without running it."""

  def run(*xs):
    variables = module.init(jax.random.key(0), *xs)
    return module.apply(variables, *xs), variables

  return jax.eval_shape(run, *inputs)


def test_paper_shapes():
  m = PAPER.model
  tokens_image = jax.ShapeDtypeStruct((2, 5, 22, m.token_dim), jnp.float32)
  tokens_bev = jax.ShapeDtypeStruct((2, 8, 8, m.token_dim), jnp.float32)
  image_hw = (PAPER.camera.height // m.perception_stride, PAPER.camera.width // m.perception_stride)
  label_hw = (m.bev_label_size, m.bev_label_size)

  depth, _ = _shapes(PerceptionDecoder(m.head_channels, 1, image_hw, sigmoid=True), tokens_image)
  assert depth.shape == (2, 160, 704, 1)
  semantics, _ = _shapes(PerceptionDecoder(m.head_channels, m.num_semantic_classes, image_hw), tokens_image)
  assert semantics.shape == (2, 160, 704, 7)
  bev, _ = _shapes(PerceptionDecoder(m.head_channels, m.num_bev_classes, label_hw), tokens_bev)
  assert bev.shape == (2, 64, 64, 3)

  features = jax.ShapeDtypeStruct((2, 64, 64, m.head_channels), jnp.float32)
  det, _ = _shapes(CenterNetHead(m.head_channels, m.num_yaw_bins), features)
  assert det["heatmap"].shape == (2, 64, 64)
  assert det["yaw_class"].shape == (2, 64, 64, 12)
  assert det["box_regression"].shape == (2, 64, 64, 5)

  joint = jax.ShapeDtypeStruct((2, 5 * 22 + 8 * 8, m.token_dim), jnp.float32)
  recon, _ = _shapes(ReconstructionHead(m.decoder_dim, m.token_px ** 2 * 3), joint)
  assert recon.shape == (2, 174, 3072)
  gru = WaypointGRU(m.num_waypoints, m.waypoint_hidden, m.waypoint_token_dim)
  waypoints, variables = _shapes(gru, joint, jax.ShapeDtypeStruct((2, 2), jnp.float32))
  assert waypoints.shape == (2, 4, 2)
  assert variables["params"]["to_z"]["kernel"].shape == (174 * 32, 256)  # z in R^256


def test_bfloat16_compute_keeps_float32_params_and_outputs():
  decoder = PerceptionDecoder(8, 3, (10, 17), dtype=jnp.bfloat16)  # 3x5 -> 1 doubling, then resize
  out, variables = _shapes(decoder, jax.ShapeDtypeStruct((1, 3, 5, 4), jnp.float32))
  assert out.shape == (1, 10, 17, 3) and out.dtype == jnp.float32
  assert all(p.dtype == jnp.float32 for p in jax.tree.leaves(variables))
  assert "up_0" in variables["params"] and "up_1" not in variables["params"]


def test_heatmap_prior_and_depth_range():
  head = CenterNetHead(channels=8)
  decoder = PerceptionDecoder(4, 1, (8, 8), sigmoid=True)

  @jax.jit
  def run(features):
    heatmap = head.apply(head.init(jax.random.key(2), features), features)["heatmap"]
    small = features[:, :2, :2] * 50
    depth = decoder.apply(decoder.init(jax.random.key(3), small), small)
    return jnp.mean(jax.nn.sigmoid(heatmap)), depth

  mean_prob, depth = run(jax.random.normal(jax.random.key(1), (2, 16, 16, 8)))
  assert abs(float(mean_prob) - 0.1) < 0.005, float(mean_prob)
  assert depth.shape == (2, 8, 8, 1)
  assert bool(jnp.all((depth >= 0) & (depth <= 1)))


def test_waypoint_gru_target_point_prefix_and_single_token():
  tokens = jax.random.normal(jax.random.key(4), (2, 1, 16))  # N = 1: pooled CNN feature
  target = jnp.array([[10.0, 0.0], [10.0, 0.0]])
  gru4 = WaypointGRU(num_waypoints=4, hidden=16, token_dim=8)
  gru2 = WaypointGRU(num_waypoints=2, hidden=16, token_dim=8)
  params = gru4.init(jax.random.key(5), tokens, target)

  @jax.jit
  def run(params, target):
    return gru4.apply(params, tokens, target), gru2.apply(params, tokens, target)

  w4, w2 = run(params, target)
  assert w4.shape == (2, 4, 2)
  # Autoregressive and causal: later steps do not change earlier ones.
  np.testing.assert_allclose(w2, w4[:, :2], atol=1e-6)
  # The target point is an input of every step.
  moved, _ = run(params, target.at[0].set(jnp.array([5.0, 8.0])))
  assert float(jnp.max(jnp.abs(moved[0] - w4[0]))) > 1e-4
  np.testing.assert_allclose(moved[1], w4[1], atol=1e-6)  # batch rows independent
