"""BEV labels are aligned with the ego pose: ground strips land in the right rows, vehicles at the right cells."""

import jax
import numpy as np

from mfjax.configs import get_config
from mfjax.geometry.bev import cell_centers, metres_to_cells
from mfjax.sensors import bev_semantic_map, vehicle_targets
from mfjax.sensors.scene import (BEV_LANE_MARKING, BEV_OTHER, BEV_ROAD, GROUND_MARKING, GROUND_ROAD, make_ground_map,
                                 make_scene)

EGO = (50.0, 30.0)  # world position of the rear axle; the ego faces +y (north)
EGO_YAW = 0.5 * np.pi


def _strip_ground():
  """World raster: road for y in [38, 46], a marking strip at y in [41.75, 42.25], other elsewhere."""
  res, size = 0.25, 120.0
  cells = int(size / res)
  y = (np.arange(cells) + 0.5) * res  # origin (0, 0): rows go with y
  column = np.where((y >= 38.0) & (y <= 46.0), GROUND_ROAD, 0)
  column = np.where(np.abs(y - 42.0) <= 0.25, GROUND_MARKING, column).astype(np.uint8)
  classes = np.broadcast_to(column[:, None], (cells, cells))[None]
  return make_ground_map(classes, np.zeros((1, 2), np.float32), res)


def test_bev_map_rows_follow_the_ego_pose():
  cpu = get_config("cpu")
  lidar, size = cpu.lidar, cpu.model.bev_label_size
  scene = make_scene(ego_position=EGO, ego_yaw=EGO_YAW)
  bev = np.asarray(jax.jit(lambda s, g: bev_semantic_map(s, g, lidar, size))(scene, _strip_ground()))
  x, _ = cell_centers(lidar, size)  # [s, s] m ahead of the LiDAR
  ahead = x[:, 0] + lidar.position[0]  # [s] m ahead of the rear axle = world y - 30
  world_y = EGO[1] + ahead
  road_rows = (world_y > 38.6) & (world_y < 45.4)
  other_rows = (world_y < 37.4) | (world_y > 46.6)
  assert np.all(bev[road_rows] >= BEV_ROAD)  # road or the marking strip
  assert np.all(bev[other_rows] == BEV_OTHER)
  marking_rows = np.flatnonzero(np.all(bev == BEV_LANE_MARKING, axis=1))
  assert len(marking_rows) == 1 and abs(world_y[marking_rows[0]] - 42.0) <= 0.5 * lidar.range_m / size + 1e-6
  # The same strip seen from an ego facing south lies behind it: no road in the grid.
  behind = np.asarray(bev_semantic_map(make_scene(ego_position=EGO, ego_yaw=-EGO_YAW), _strip_ground(), lidar, size))
  assert np.all(behind == BEV_OTHER)


def test_vehicle_targets_peak_at_the_vehicle_cell():
  cpu = get_config("cpu")
  lidar, size = cpu.lidar, cpu.model.bev_label_size
  vehicle = (lidar.position[0] + 10.3, 4.2, 4.6, 2.0, 0.3)  # ego frame
  targets = jax.tree.map(np.asarray, vehicle_targets(make_scene(vehicles=[vehicle]), lidar, size))
  row, col = metres_to_cells(lidar, np.array(10.3), np.array(4.2), size)
  assert targets.heatmap[int(row), int(col)] == 1.0 and targets.center_mask.sum() == 1
  assert targets.center_mask[int(row), int(col)] == 1.0
  np.testing.assert_allclose(targets.box_regression[int(row), int(col), :2], [4.6, 2.0], rtol=1e-6)
