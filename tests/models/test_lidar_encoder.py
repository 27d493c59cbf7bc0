"""LiDAR encoders: the histogram and the pillar net against numpy loops, geometry, invariances."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.encodings import bev_histogram
from mfjax.geometry.bev import cell_centers
from mfjax.models.lidar_encoder import LidarEncoder, PointPillars

TINY = get_config("tiny").lidar  # 64 x 64 cells of 0.5 m, R = 32 m


def _cell(lidar, x, y):
  """(row, col) of a point from the grid convention, in float32 like the model; None outside."""
  res = np.float32(lidar.range_m / lidar.bev_size)
  row = np.floor((np.float32(lidar.range_m) - np.float32(x)) / res)
  col = np.floor((np.float32(0.5 * lidar.range_m) - np.float32(y)) / res)
  inside = 0 <= row < lidar.bev_size and 0 <= col < lidar.bev_size  # False for NaN
  return (int(row), int(col)) if inside else None


def _random_points(rng, shape, lidar, cluster_cells=6):
  """[..., P, 4] points: half clustered in a few cells, the rest spread over and beyond the grid."""
  r = lidar.range_m
  spread = np.stack(
      [rng.uniform(-2, r + 2, shape), rng.uniform(-r / 2 - 2, r / 2 + 2, shape), rng.uniform(-3, 1, shape), rng.uniform(0, 1, shape)],
      axis=-1,
  )
  centres = rng.uniform([2, -r / 2 + 2], [r - 2, r / 2 - 2], (cluster_cells, 2))
  pick = centres[rng.integers(0, cluster_cells, shape)] + rng.uniform(-0.1, 0.1, shape + (2,))
  clustered = rng.random(shape) < 0.5
  spread[..., :2] = np.where(clustered[..., None], pick, spread[..., :2])
  return spread.astype(np.float32)


def _numpy_histogram(points, valid, lidar):
  """[S, S, 2] by a loop over points."""
  size, max_count = lidar.bev_size, lidar.histogram_max_count
  counts = np.zeros((size, size, 2))
  for (x, y, z, _), ok in zip(points, valid):
    cell = _cell(lidar, x, y)
    if ok and cell is not None:
      above = np.float32(z) + np.float32(lidar.position[2]) > np.float32(lidar.histogram_split_height)
      counts[cell[0], cell[1], int(above)] += 1
  return np.minimum(counts, max_count) / max_count


def test_histogram_matches_numpy_loop_with_edges_invalid_and_batch_dims():
  rng = np.random.default_rng(0)
  r = TINY.range_m
  points = _random_points(rng, (2, 3, 200), TINY)  # [2, 3, P, 4]
  # Edges: x in (0, R], y in (-R/2, R/2] by floor((R - x) / res) and floor((R/2 - y) / res).
  edges = np.array(
      [[0.0, 0, 0, 0], [r, 0, 0, 0], [r + 1e-3, 0, 0, 0], [-1e-3, 0, 0, 0], [5, r / 2, 0, 0], [5, -r / 2, 0, 0], [5, -r / 2 + 1e-3, 0, 0], [np.nan, 0, 0, 0]],
      np.float32,
  )
  points[0, 0, : len(edges)] = edges
  points[0, 1, :12] = [3.2, 1.1, -2.4, 0.5]  # 12 points in one cell and channel: clipped at max_count
  valid = rng.random((2, 3, 200)) < 0.8  # [2, 3, P]
  valid[0, 0, : len(edges)] = True
  valid[0, 1, :12] = True

  @jax.jit
  def run(points, valid):
    flat = jax.vmap(lambda p, v: bev_histogram(p, v, TINY))(points.reshape(6, 200, 4), valid.reshape(6, 200))
    return bev_histogram(points, valid, TINY), flat

  hist, flat = run(points, valid)
  assert hist.shape == (2, 3, 64, 64, 2) and hist.dtype == jnp.float32
  np.testing.assert_array_equal(flat.reshape(hist.shape), hist)
  for b in np.ndindex(2, 3):
    np.testing.assert_allclose(hist[b], _numpy_histogram(points[b], valid[b], TINY), atol=1e-7, err_msg=str(b))
  assert float(hist[0, 1].max()) == 1.0  # the 12-point cell is clipped
  # The edge points alone: x = R, y = R/2 and y = -R/2 + 1e-3 count; x = 0, beyond R, behind, y = -R/2, NaN do not.
  edge_hist = _numpy_histogram(edges, np.ones(len(edges), bool), TINY)
  assert round(edge_hist.sum() * TINY.histogram_max_count) == 3
  assert edge_hist[0, 32].sum() > 0 and edge_hist[54, 0].sum() > 0 and edge_hist[54, 63].sum() > 0


def test_point_ten_metres_ahead_lands_eighty_cells_ahead():
  lidar = get_config("paper").lidar  # 256 cells, 8 px/m, R = 32 m, sensor 2.5 m up
  points = np.array(
      [
          [10.0, 0.0, 0.0, 0.0],  # row (32 - 10) * 8 = 176: row 176 holds x in (9.875, 10]
          [10.1, 0.0, 0.0, 0.0],  # x in (10, 10.125] -> row 175
          [20.0, 1.0, -2.4, 0.0],  # 0.1 m above ground -> channel 0; y = 1 m left -> col (16 - 1) * 8 = 120
      ],
      np.float32,
  )
  hist = np.asarray(bev_histogram(jnp.asarray(points), jnp.ones(3, bool), lidar))  # [256, 256, 2]
  expected = np.zeros_like(hist)
  expected[176, 128, 1] = expected[175, 128, 1] = expected[96, 120, 0] = 1 / lidar.histogram_max_count
  np.testing.assert_array_equal(hist, expected)
  x, y = cell_centers(lidar, lidar.bev_size)
  assert abs(x[176, 128] - 9.9375) < 1e-9 and abs(y[176, 128] + 0.0625) < 1e-9


def _numpy_pillars(points, valid, params, lidar):
  """[S, S, F + 1] by loops: 9 features per point, Dense -> LayerNorm -> ReLU, max per pillar."""
  size, res, r = lidar.bev_size, lidar.range_m / lidar.bev_size, lidar.range_m
  kernel, bias = (np.asarray(params["dense"][k], np.float64) for k in ("kernel", "bias"))
  scale, shift = (np.asarray(params["norm"][k], np.float64) for k in ("scale", "bias"))
  members = {}
  for point, ok in zip(points.astype(np.float64), valid):
    cell = _cell(lidar, point[0], point[1])
    if ok and cell is not None:
      members.setdefault(cell, []).append(point)
  out = np.zeros((size, size, kernel.shape[1] + 1))
  for (row, col), group in members.items():
    group = np.array(group)  # [n, 4]
    mean = group[:, :3].mean(axis=0)
    centre = np.array([r - (row + 0.5) * res, r / 2 - (col + 0.5) * res])
    feats = np.concatenate([group, group[:, :3] - mean, group[:, :2] - centre], axis=1)  # [n, 9]
    h = feats @ kernel + bias
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6) * scale + shift
    out[row, col, :-1] = np.maximum(h, 0).max(axis=0)
    out[row, col, -1] = min(len(group), lidar.histogram_max_count) / lidar.histogram_max_count
  return out


def test_pillars_match_numpy_and_are_invariant_to_order_and_padding():
  rng = np.random.default_rng(1)
  points = _random_points(rng, (2, 64), TINY)  # [B, P, 4]
  valid = rng.random((2, 64)) < 0.85  # [B, P]
  # Just outside the near and right edges (row = S, col = S): must not spill into the next batch or row.
  points[0, :3] = [[0.0, 3.0, 0, 1], [-0.2, 3.0, 0, 1], [5.0, -TINY.range_m / 2, 0, 1]]
  valid[0, :3] = True
  model = PointPillars(lidar=TINY)
  params = model.init(jax.random.key(0), points, valid)["params"]
  perm = rng.permutation(64)
  garbage = np.full((2, 16, 4), np.nan, np.float32)
  garbage[1] = 5.0  # in-grid but invalid
  padded = np.concatenate([points, garbage], axis=1)  # [B, P + 16, 4]
  padded_valid = np.concatenate([valid, np.zeros((2, 16), bool)], axis=1)  # [B, P + 16]

  @jax.jit
  def run(params):
    out = model.apply({"params": params}, points, valid)
    permuted = model.apply({"params": params}, points[:, perm], valid[:, perm])
    padded_out = model.apply({"params": params}, padded, padded_valid)
    grads = jax.grad(lambda p: jnp.sum(model.apply({"params": p}, padded, padded_valid) ** 2))(params)
    return out, permuted, padded_out, grads

  out, permuted, padded_out, grads = run(params)
  features = TINY.pillar_features
  assert out.shape == (2, 64, 64, features + 1)
  for b in range(2):
    reference = _numpy_pillars(points[b], valid[b], params, TINY)
    np.testing.assert_allclose(out[b], reference, rtol=1e-4, atol=1e-5)
    empty = reference[..., -1] == 0
    assert empty.sum() > 0 and (~empty).sum() > 5
    np.testing.assert_array_equal(np.asarray(out[b])[empty], 0.0)  # empty pillars exactly 0
  np.testing.assert_allclose(permuted, out, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(padded_out, out, rtol=1e-6, atol=1e-6)
  for leaf in jax.tree_util.tree_leaves(grads):
    assert np.all(np.isfinite(leaf)) and np.any(leaf != 0)  # NaN padding does not poison gradients


def test_lidar_encoder_dispatch_and_shapes():
  config = get_config("tiny")
  rng = np.random.default_rng(2)
  points = _random_points(rng, (2, 32), config.lidar)  # [B, P, 4]
  lidar_bev = jnp.asarray(rng.random((2, 64, 64, 2)), jnp.float32)  # [B, S, S, 2]
  encoder = LidarEncoder(config)
  assert encoder.init(jax.random.key(0), lidar_bev) == {}  # the histogram encoder learns nothing
  np.testing.assert_array_equal(encoder.apply({}, lidar_bev), lidar_bev)  # passed through
  from_points = encoder.apply({}, None, points, np.ones((2, 32), bool))
  np.testing.assert_array_equal(from_points, bev_histogram(points, np.ones((2, 32), bool), config.lidar))
  with pytest.raises(ValueError, match="lidar_bev has shape"):
    encoder.apply({}, lidar_bev[..., :1])
  paper = get_config("paper", overrides=["lidar.encoder='pillars'"])
  points = jax.ShapeDtypeStruct((2, paper.lidar.max_points, 4), jnp.float32)
  valid = jax.ShapeDtypeStruct((2, paper.lidar.max_points), jnp.bool_)
  out, variables = jax.eval_shape(lambda p, v: LidarEncoder(paper).init_with_output(jax.random.key(0), None, p, v), points, valid)
  assert out.shape == (2, 256, 256, 33) == (2, 256, 256, paper.lidar.input_channels)
  assert set(variables) == {"params"}
