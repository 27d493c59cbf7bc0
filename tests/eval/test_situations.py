"""Driving situations read from labels (`mfjax.eval.situations`): each rule on frames built to show it, in numpy."""

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.eval.situations import SITUATIONS, pick_situations, situation_scores
from mfjax.geometry.bev import metres_to_cells
from mfjax.sensors.scene import RED_LIGHT, ROAD
from mfjax.types import Labels

CONFIG = get_config("tiny")


def _labels(n: int) -> Labels:
  """n frames on an empty road, each driving 4 m straight ahead (waypoint y = 0)."""
  h, w, size = 16, 32, 16
  steps = np.linspace(0.5, 4.0, 4)
  return Labels(waypoints=np.stack([np.stack([steps, np.zeros(4)], -1)] * n).astype(np.float32),
                depth=np.zeros((n, h, w), np.float32), semantics=np.full((n, h, w), ROAD, np.int32),
                bev=np.zeros((n, size, size), np.int32), heatmap=np.zeros((n, size, size), np.float32),
                yaw_class=np.zeros((n, size, size), np.int32), box_regression=np.zeros((n, size, size, 5), np.float32),
                center_mask=np.zeros((n, size, size), np.float32))


def _car(labels: Labels, frame: int, x: float, y: float) -> None:
  """A vehicle centre at (x, y) m, LiDAR frame, in frame `frame`'s BEV labels."""
  row, col = metres_to_cells(CONFIG.lidar, np.float64(x), np.float64(y), labels.center_mask.shape[-1])
  labels.center_mask[frame, int(row), int(col)] = 1.0


def test_each_situation_is_read_from_the_labels_that_show_it():
  labels = _labels(8)
  labels.waypoints[1, :, 0] *= 2.0  # 8 m ahead, straight: the clearest straight frame (0 goes 4 m, too slow)
  labels.waypoints[2, -1, 1] = 3.0  # ends 3 m to the left
  labels.waypoints[3, -1, 1] = 5.0  # ... 5 m: the clearer left turn
  labels.waypoints[4, -1, 1] = -2.5  # a right turn
  labels.semantics[5, :2, :3] = RED_LIGHT  # 6 px of red light
  _car(labels, 6, 12.0, 0.5)  # a car 12 m ahead in the lane
  _car(labels, 7, 6.0, -1.0)  # ... 6 m ahead: the clearer one to follow
  _car(labels, 2, 10.0, 6.0)  # a car in the next lane is not followed
  labels.waypoints[6:, :, 0] *= 2.0  # frames 6, 7 would drive straight, were no car ahead
  scores = situation_scores(labels, CONFIG)
  assert set(scores) == set(SITUATIONS)
  assert np.flatnonzero(np.isfinite(scores["red light"])).tolist() == [5] and scores["red light"][5] == 6
  assert np.flatnonzero(np.isfinite(scores["following a car"])).tolist() == [6, 7]
  assert np.flatnonzero(np.isfinite(scores["turning left"])).tolist() == [2, 3]
  assert np.flatnonzero(np.isfinite(scores["turning right"])).tolist() == [4]
  # 0 and 5 drive too slowly (4 m), 6 and 7 follow a car, 5 waits at a red light
  assert np.flatnonzero(np.isfinite(scores["straight"])).tolist() == [1]
  assert pick_situations(labels, CONFIG) == [("turning right", 4), ("red light", 5), ("following a car", 7),
                                             ("straight", 1), ("turning left", 3)]


def test_a_frame_is_picked_once_and_a_situation_no_frame_shows_is_left_out():
  labels = _labels(2)
  labels.waypoints[:, -1, 1] = [3.0, 2.5]  # both turn left; nothing else is shown
  assert pick_situations(labels, CONFIG, ["turning left", "turning left", "red light"]) == [
      ("turning left", 0), ("turning left", 1)]
  with pytest.raises(ValueError, match="unknown situations \\['curve'\\]"):
    pick_situations(labels, CONFIG, ["curve"])
  with pytest.raises(ValueError, match="needs a batch of labels"):
    situation_scores(jax.tree.map(lambda x: x[0], labels), CONFIG)
