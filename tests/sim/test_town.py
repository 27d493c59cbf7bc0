"""Procedural towns: a connected lane graph, stackable fixed-size arrays, long routes, a ground map."""

import numpy as np
import pytest

from mfjax.sim import get_world_config, take_town
from mfjax.sim.town import GROUND_MARKING, GROUND_ROAD, GROUND_SIDEWALK, LANEFOLLOW, LEFT, RIGHT, STRAIGHT
from mfjax.sim.town_gen import build_town


def test_towns_stack_with_a_leading_town_axis(env):
  towns = env.towns
  assert towns.num_towns == env.config.num_towns
  assert towns.lanes.points.shape[0] == towns.raster.shape[0] == towns.routes.points.shape[0]
  assert towns.routes.points.shape[2] == env.config.route_max_points
  towns.validate()


def test_lanes_connect_end_to_start_and_stay_on_the_map(env):
  for k in range(env.towns.num_towns):
    town = take_town(env.towns, k)
    lanes = town.lanes
    for lane in np.flatnonzero(lanes.valid):
      for nxt in lanes.successors[lane][: lanes.num_successors[lane]]:
        np.testing.assert_allclose(lanes.points[lane, -1], lanes.points[nxt, 0], atol=1e-3)
    pts = lanes.points[lanes.valid]
    assert np.all((pts >= town.bounds[:2]) & (pts <= town.bounds[2:]))
    # Every manoeuvre type exists, and junction connectors carry them.
    turns = set(lanes.turn[lanes.valid & lanes.is_junction].tolist())
    assert {LEFT, RIGHT, STRAIGHT} <= turns
    assert set(lanes.turn[lanes.valid & ~lanes.is_junction].tolist()) == {LANEFOLLOW}


def test_routes_follow_the_lane_graph_and_are_dense(env):
  config = env.config
  for k in range(env.towns.num_towns):
    routes = take_town(env.towns, k).routes
    lanes = take_town(env.towns, k).lanes
    lengths = routes.length[routes.valid]
    assert np.all(np.diff(lengths) <= 1e-3)  # longest first
    for r in np.flatnonzero(routes.valid):
      seq = routes.lanes[r, : routes.num_lanes[r]]
      for a, b in zip(seq[:-1], seq[1:]):
        assert b in lanes.successors[a][: lanes.num_successors[a]]
      n = routes.num_points[r]
      steps = np.linalg.norm(np.diff(routes.points[r, :n], axis=0), axis=1)
      assert np.all(steps[:-1] <= config.route_spacing_m + 1e-3) and np.all(steps > 0.2)
      assert steps[-1] <= 1.25 * config.route_spacing_m + 1e-3
      np.testing.assert_allclose(steps.sum(), routes.length[r], rtol=0.02)
      assert routes.num_sparse[r] >= 2


def test_ground_map_has_every_class_and_roads_under_lanes(env):
  town = take_town(env.towns, 0)
  counts = np.bincount(town.raster.ravel(), minlength=4)
  assert np.all(counts > 0)
  # Lane centrelines lie on road or marking cells.
  res = env.config.raster_resolution_m
  pts = town.lanes.points[town.lanes.valid].reshape(-1, 2)
  cells = np.floor((pts - town.origin) / res).astype(int)
  classes = town.raster[cells[:, 1], cells[:, 0]]
  assert np.mean(np.isin(classes, [GROUND_ROAD, GROUND_MARKING])) > 0.99
  # Sidewalk centrelines lie on sidewalk cells.
  side = town.sidewalks.points[town.sidewalks.valid].reshape(-1, 2)
  cells = np.floor((side - town.origin) / res).astype(int)
  assert np.mean(town.raster[cells[:, 1], cells[:, 0]] == GROUND_SIDEWALK) > 0.95


def test_generation_is_deterministic_in_the_seed():
  config = get_world_config("tiny")
  a, b = build_town(config, 0), build_town(config, 0)
  np.testing.assert_array_equal(a.lanes.points, b.lanes.points)
  c = build_town(config, 1)
  assert a.lanes.points.shape != c.lanes.points.shape or not np.allclose(a.lanes.points, c.lanes.points)


@pytest.mark.slow
def test_paper_eval_towns_have_long_routes():
  config = get_world_config("paper")
  for k in range(config.num_train_towns, config.num_towns):
    routes = build_town(config, k).routes
    assert routes.length[:6].min() >= 1000.0  # LongSet6-style: the longest routes, >= 1 km


def _reference_paint_band(raster, origin, res, points, half_width, value, dash=0.0):
  """The plain rule: every segment tests every cell of its box (a meshgrid), and paints the ones it covers."""
  cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
  for i in range(len(points) - 1):
    a, b = points[i], points[i + 1]
    c0, r0 = np.maximum(np.floor((np.minimum(a, b) - half_width - origin) / res).astype(int), 0)
    c1, r1 = np.minimum(np.ceil((np.maximum(a, b) + half_width - origin) / res).astype(int),
                        [raster.shape[1], raster.shape[0]])
    if c1 <= c0 or r1 <= r0:
      continue
    px, py = np.meshgrid(origin[0] + (np.arange(c0, c1) + 0.5) * res, origin[1] + (np.arange(r0, r1) + 0.5) * res)
    ab = b - a
    t = np.clip(((px - a[0]) * ab[0] + (py - a[1]) * ab[1]) / max(ab @ ab, 1e-9), 0.0, 1.0)
    mask = np.hypot(px - a[0] - t * ab[0], py - a[1] - t * ab[1]) <= half_width
    if dash > 0:
      mask &= ((cum[i] + t * np.linalg.norm(ab)) // dash) % 2 == 0
    raster[r0:r1, c0:c1][mask] = value


@pytest.mark.parametrize("dash", [0.0, 3.0])
def test_painted_bands_equal_the_per_segment_rule_cell_for_cell(dash):
  """`_paint_band` skips cells an earlier segment painted; the raster must equal testing every segment's box."""
  from mfjax.sim.town_gen import _paint_band

  rng = np.random.default_rng(3)
  origin, res = np.array([-4.0, -4.0]), 0.25
  for trial in range(6):
    base = rng.integers(0, 3, (160, 200)).astype(np.uint8)  # earlier classes under the band stay where not painted
    ours, reference = base.copy(), base.copy()
    # A wiggly polyline partly off the map (negative and too-large coordinates), with a repeated point.
    steps = rng.normal(0.0, 1.5, (25, 2)) + np.array([1.2, 0.4])
    points = np.cumsum(np.vstack([rng.uniform(-10.0, 30.0, (1, 2)), steps]), axis=0)
    points[7] = points[6]
    half_width = float(rng.uniform(0.1, 4.0))
    _paint_band(ours, origin, res, points, half_width, 7, dash=dash)
    _reference_paint_band(reference, origin, res, points, half_width, 7, dash=dash)
    np.testing.assert_array_equal(ours, reference, err_msg=f"trial {trial}")
    assert (ours == 7).sum() > 0
