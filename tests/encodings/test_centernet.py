"""CenterNet targets and decoding: geometry, exact centres, yaw bins, round trips."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import get_config
from mfjax.encodings.centernet import (
    bin_to_yaw,
    decode_detections,
    draw_centernet_targets,
    gaussian_radius,
    yaw_to_bin,
)

PAPER_LIDAR = get_config("paper").lidar  # 256 cells at 8 px/m: 32 m ahead, +-16 m


def _numpy_radius(h, w, o=0.1):
  r1 = ((h + w) + math.sqrt((h + w) ** 2 - 4 * w * h * (1 - o) / (1 + o))) / 2
  r2 = (2 * (h + w) + math.sqrt(4 * (h + w) ** 2 - 16 * (1 - o) * w * h)) / 2
  b3 = -2 * o * (h + w)
  r3 = (b3 + math.sqrt(b3**2 - 16 * o * (o - 1) * w * h)) / 2
  return max(2, int(min(r1, r2, r3)))


def test_gaussian_radius_matches_formula():
  sizes = [(2.0, 1.0), (9.0, 4.0), (30.0, 12.0), (60.0, 25.0), (0.0, 0.0)]
  got = np.asarray(gaussian_radius(jnp.array([s[0] for s in sizes]), jnp.array([s[1] for s in sizes])))
  assert list(got) == [_numpy_radius(*s) for s in sizes]
  assert got[-1] == 2 and got[3] > 2


def test_yaw_bins_round_trip():
  yaw = jnp.asarray(np.random.default_rng(0).uniform(-math.pi, math.pi, 1000), jnp.float32)
  bins, residual = yaw_to_bin(yaw, 12)
  assert bool(jnp.all((bins >= 0) & (bins < 12)))
  assert float(jnp.max(jnp.abs(residual))) <= math.pi / 12 + 1e-6
  back = bin_to_yaw(bins, residual, 12)
  diff = jnp.abs(jnp.mod(back - yaw + math.pi, 2 * math.pi) - math.pi)
  assert float(jnp.max(diff)) < 1e-5
  # Bin b is centred on b * 30 deg: 0 and +-14 deg are bin 0, 90 deg is bin 3, -90 deg bin 9.
  b, r = yaw_to_bin(jnp.radians(jnp.array([0.0, 14.0, -14.0, 90.0, -90.0, 16.0])), 12)
  assert list(np.asarray(b)) == [0, 0, 0, 3, 9, 1]
  np.testing.assert_allclose(r[:5], np.radians([0.0, 14.0, -14.0, 0.0, 0.0]), atol=1e-6)


def test_box_ten_metres_ahead_lands_in_the_right_cell():
  # 64-cell label grid over 32 m: 0.5 m cells; x = 10 m -> row (32 - 10) / 0.5 = 44.
  boxes = jnp.array([[10.0, -0.2, 4.5, 2.0, 0.0], [10.0, 0.2, 4.5, 2.0, 0.0]])
  for box, col in zip(boxes, (32, 31)):  # y < 0 (right) is the higher column
    t = draw_centernet_targets(box[None], jnp.array([True]), PAPER_LIDAR, 64)
    assert np.unravel_index(int(jnp.argmax(t.heatmap)), (64, 64)) == (44, col)
    assert float(t.heatmap[44, col]) == 1.0
    assert float(t.center_mask.sum()) == 1.0 and float(t.center_mask[44, col]) == 1.0


def _scene():
  boxes = jnp.array([
      [10.0, 3.0, 4.5, 2.0, 0.3],
      [20.3, -5.1, 5.0, 2.2, -2.9],
      [5.7, -10.2, 4.0, 1.8, 1.7],
      [25.0, 10.0, 4.0, 2.0, 3.1],  # invalid row: ignored
      [40.0, 0.0, 4.0, 2.0, 0.0],  # beyond 32 m: ignored
  ])
  valid = jnp.array([True, True, True, False, True])
  return boxes, valid


def test_targets_peaks_and_masks():
  boxes, valid = _scene()
  t = jax.jit(draw_centernet_targets, static_argnums=(2, 3, 4))(boxes, valid, PAPER_LIDAR, 64, 12)
  assert float(t.center_mask.sum()) == 3.0
  assert float(jnp.sum(t.heatmap >= 1.0)) == 3.0  # exactly 1 only at the 3 centres
  assert float(jnp.max(t.heatmap)) == 1.0 and float(jnp.min(t.heatmap)) == 0.0
  np.testing.assert_array_equal(np.asarray(t.heatmap >= 1.0), np.asarray(t.center_mask > 0))
  rows, cols = np.nonzero(np.asarray(t.center_mask))
  offsets = np.asarray(t.box_regression[rows, cols, 2:4])
  assert np.all((offsets >= 0) & (offsets < 1))
  # Empty scene: all zeros, finite.
  empty = draw_centernet_targets(jnp.zeros((0, 5)), jnp.zeros((0,), bool), PAPER_LIDAR, 64)
  assert float(empty.heatmap.sum()) == 0.0 and empty.yaw_class.dtype == jnp.int32


def test_decode_recovers_drawn_boxes():
  boxes, valid = _scene()
  draw = jax.vmap(lambda b, v: draw_centernet_targets(b, v, PAPER_LIDAR, 64, 12))
  t = draw(jnp.stack([boxes, boxes]), jnp.stack([valid, valid.at[0].set(False)]))
  logits = jnp.log(jnp.clip(t.heatmap, 1e-6, 1 - 1e-6)) - jnp.log1p(-jnp.clip(t.heatmap, 1e-6, 1 - 1e-6))
  yaw_logits = 10.0 * jax.nn.one_hot(t.yaw_class, 12)
  decode = jax.jit(jax.vmap(lambda h, y, r: decode_detections(h, y, r, PAPER_LIDAR, k=8, threshold=0.3)))
  found, scores, ok = decode(logits, yaw_logits, t.box_regression)
  assert list(np.asarray(ok.sum(axis=1))) == [3, 2]
  for frame, expected in enumerate((np.asarray(boxes[:3]), np.asarray(boxes[1:3]))):
    got = np.asarray(found[frame])[np.asarray(ok[frame])]
    for box in expected:
      match = got[np.argmin(np.linalg.norm(got[:, :2] - box[:2], axis=1))]
      np.testing.assert_allclose(match[:4], box[:4], atol=1e-4)  # position, size (m)
      yaw_error = abs((match[4] - box[4] + math.pi) % (2 * math.pi) - math.pi)
      assert yaw_error < 1e-4
