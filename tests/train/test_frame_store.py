"""Compact replay storage: dtypes, exact round trips where the values allow it, bounded error elsewhere."""

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.synthetic import random_batch
from mfjax.train.frame_store import compact_frames, expand_frames


def _nbytes(tree):
  return sum(np.asarray(x).nbytes for x in jax.tree.leaves(tree))


@pytest.fixture(scope="module")
def frames():
  return random_batch(jax.random.key(0), get_config("tiny"), 3)


def test_compact_frames_round_trip(frames):
  inputs, labels = frames
  counts = jax.random.randint(jax.random.key(1), inputs.lidar_bev.shape, 0, 6)
  inputs = inputs.replace(lidar_bev=counts / 5.0)  # the TransFuser histogram: count / max_count, max_count 5
  heatmap = labels.heatmap.at[:, 0, 0].set(1.0).at[:, 0, 1].set(0.0)  # centres are exactly 1
  labels = labels.replace(heatmap=heatmap)

  stored_inputs, stored_labels = jax.jit(compact_frames)((inputs, labels))
  assert stored_inputs.image.dtype == np.uint8 and stored_inputs.lidar_bev.dtype == np.uint8
  assert stored_labels.depth.dtype == np.uint16 and stored_labels.heatmap.dtype == np.uint16
  assert {stored_labels.semantics.dtype, stored_labels.bev.dtype, stored_labels.yaw_class.dtype,
          stored_labels.center_mask.dtype} == {np.dtype(np.uint8)}
  assert _nbytes((stored_inputs, stored_labels)) < 0.4 * _nbytes((inputs, labels))

  out_inputs, out_labels = jax.jit(expand_frames)((stored_inputs, stored_labels))
  for name in ("image", "lidar_bev", "target_point"):
    assert getattr(out_inputs, name).dtype == getattr(inputs, name).dtype, name
  for name in ("waypoints", "depth", "semantics", "bev", "heatmap", "yaw_class", "box_regression", "center_mask"):
    assert getattr(out_labels, name).dtype == getattr(labels, name).dtype, name
  # Exact: the histogram, class ids, masks and the metric fields.
  np.testing.assert_array_equal(out_inputs.lidar_bev, inputs.lidar_bev)
  np.testing.assert_array_equal(out_inputs.target_point, inputs.target_point)
  for name in ("waypoints", "semantics", "bev", "yaw_class", "box_regression", "center_mask"):
    np.testing.assert_array_equal(getattr(out_labels, name), getattr(labels, name), err_msg=name)
  assert np.all(np.asarray(out_labels.heatmap[:, 0, 0]) == 1.0) and np.all(np.asarray(out_labels.heatmap[:, 0, 1]) == 0.0)
  # Bounded: half a quantisation step.
  assert np.max(np.abs(np.asarray(out_inputs.image) - np.asarray(inputs.image))) <= 0.5 / 255 + 1e-7
  for name in ("depth", "heatmap"):
    assert np.max(np.abs(np.asarray(getattr(out_labels, name)) - np.asarray(getattr(labels, name)))) <= 0.5 / 65535 + 1e-7


def test_unlabelled_frames_keep_their_labels_as_none(frames):
  stored = jax.jit(compact_frames)((frames[0], None))
  assert stored[1] is None and stored[0].image.dtype == np.uint8
  assert expand_frames(stored)[1] is None
