"""Driving situations of held-out frames, read from their labels: the rows of the paper's attention figure.

    picks = pick_situations(frames.labels, config)     # [(situation, frame index)], one distinct frame each
    scores = situation_scores(frames.labels, config)   # {situation: [N] how clearly each frame shows it}

The paper's Fig. "vis_attention" shows the joint-token attention on a curve,
at a red light, following cars, driving straight and turning left. Here a
frame's situation is read from the labels the training labeller gives it
(`mfjax.types.Labels`, e.g. the open-loop frame set's), never from the
network, so every model is shown the same frames:

  red light        camera semantics: pixels of the 'red light' class
                   (scene.RED_LIGHT), at least MIN_RED_LIGHT_PX;
  following a car  a vehicle centre in the BEV labels (`center_mask`) in
                   the ego's lane ahead: |y| < LANE_HALF_WIDTH_M and
                   FOLLOW_RANGE_M[0] < x < FOLLOW_RANGE_M[1] (LiDAR frame,
                   x forward, y left, m); the nearer the clearer;
  turning left     the expert's last waypoint at least TURN_LATERAL_M to
                   the left (vehicle frame, y > 0 left); the further the
                   clearer;
  turning right    ... to the right (the figure's "curve");
  straight         the last waypoint within STRAIGHT_LATERAL_M of the
                   axis and at least STRAIGHT_AHEAD_M ahead (under way),
                   with neither a red light nor a car followed.

`pick_situations` takes the clearest frame of each situation in SITUATIONS
order, never one frame twice; a situation that no frame shows is left out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mfjax.configs import Config
from mfjax.geometry.bev import cell_centers
from mfjax.sensors.scene import RED_LIGHT
from mfjax.types import Labels

SITUATIONS = ("turning right", "red light", "following a car", "straight", "turning left")  # the paper's order
MIN_RED_LIGHT_PX = 3  # semantics-label pixels of a red light for a frame to count as stopped at one
LANE_HALF_WIDTH_M = 1.75  # |y| of a vehicle centre in the ego's lane
FOLLOW_RANGE_M = (2.0, 20.0)  # x of a followed vehicle's centre, m ahead of the LiDAR
TURN_LATERAL_M = 2.0  # |y| of the last waypoint of a turn
STRAIGHT_LATERAL_M = 0.3  # |y| of the last waypoint driving straight
STRAIGHT_AHEAD_M = 6.0  # x of the last waypoint driving straight (under way)


def situation_scores(labels: Labels, config: Config) -> dict[str, np.ndarray]:
  """{situation: [N] float}: how clearly each of N frames shows it (module docstring), -inf where it does not."""
  semantics = np.asarray(labels.semantics)  # [N, h, w]
  centres = np.asarray(labels.center_mask) > 0.5  # [N, s, s]
  last = np.asarray(labels.waypoints)[:, -1]  # [N, 2] m, vehicle frame
  if semantics.ndim != 3 or centres.ndim != 3 or last.shape != (len(semantics), 2):
    raise ValueError(f"situation_scores needs a batch of labels; got semantics {semantics.shape}, center_mask "
                     f"{centres.shape}, waypoints {np.asarray(labels.waypoints).shape}")
  red = (semantics == RED_LIGHT).sum(axis=(1, 2)).astype(np.float64)  # [N]
  x, y = cell_centers(config.lidar, centres.shape[-1])  # [s, s] m, LiDAR frame
  in_lane = (np.abs(y) < LANE_HALF_WIDTH_M) & (x > FOLLOW_RANGE_M[0]) & (x < FOLLOW_RANGE_M[1])  # [s, s]
  nearest = np.where(centres & in_lane, x, np.inf).min(axis=(1, 2))  # [N] m, inf: none
  red_light = np.where(red >= MIN_RED_LIGHT_PX, red, -np.inf)
  following = np.where(np.isfinite(nearest), -nearest, -np.inf)
  free = ~np.isfinite(red_light) & ~np.isfinite(following)
  straight = (np.abs(last[:, 1]) < STRAIGHT_LATERAL_M) & (last[:, 0] >= STRAIGHT_AHEAD_M) & free
  return {"turning right": np.where(last[:, 1] <= -TURN_LATERAL_M, -last[:, 1], -np.inf),
          "red light": red_light,
          "following a car": following,
          "straight": np.where(straight, last[:, 0], -np.inf),
          "turning left": np.where(last[:, 1] >= TURN_LATERAL_M, last[:, 1], -np.inf)}


def pick_situations(labels: Labels, config: Config,
                    situations: Sequence[str] = SITUATIONS) -> list[tuple[str, int]]:
  """[(situation, frame index)]: the clearest frame of each situation, in order, no frame twice; situations that
  no frame shows are left out. ValueError names an unknown situation."""
  unknown = [s for s in situations if s not in SITUATIONS]
  if unknown:
    raise ValueError(f"unknown situations {unknown}; choose from {list(SITUATIONS)}")
  scores = situation_scores(labels, config)
  taken: set[int] = set()
  picks = []
  for name in situations:
    score = scores[name].copy()
    score[list(taken)] = -np.inf
    best = int(np.argmax(score))
    if np.isfinite(score[best]):
      picks.append((name, best))
      taken.add(best)
  return picks
