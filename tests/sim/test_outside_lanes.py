"""Outside route lanes = scenario_runner OutsideRouteLanesTest, on a hand-built road and on a generated town."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.sim import outside_lanes
from synthetic_road import LANE_WIDTH, path, synthetic_town

STEPS = 1024  # every scripted drive is padded to this length (the last pose repeated): one compile


@pytest.fixture(scope="module")
def drive():
  """drive(positions [T, 2], yaw [T] or scalar) -> (final OutsideLanesState, per-step events)."""
  town = synthetic_town()
  k = r = jnp.int32(0)

  @jax.jit
  def run(positions, yaws):
    start = outside_lanes.nearest_driving_lane(town, k, positions[0])

    def body(state, x):
      return outside_lanes.update_outside_lanes(state, town, k, r, x[0], x[1], LANE_WIDTH, jnp.asarray(True))
    return jax.lax.scan(body, outside_lanes.initial_outside_lanes(start), (positions, yaws))

  def call(positions, yaw=0.0):
    assert len(positions) <= STEPS
    yaws = np.broadcast_to(np.asarray(yaw, np.float32), (len(positions),))
    pad = STEPS - len(positions)
    positions = np.concatenate([positions, np.repeat(positions[-1:], pad, 0)])
    yaws = np.concatenate([yaws, np.repeat(yaws[-1:], pad)])
    return run(jnp.asarray(positions, jnp.float32), jnp.asarray(yaws, jnp.float32))

  return call


def reference_passed(positions, bad):
  """OutsideRouteLanesTest's metre counting on the straight route (points (i, 0), direction +x), plain Python."""
  current, total, wrong = 0, 0.0, 0.0
  for (x, _), is_bad in zip(positions, bad):
    for index in range(current + 1, min(current + 4, 401)):
      if x - index > 0:
        total += index - current
        wrong += (index - current) if is_bad else 0.0
        current = index
  return total, wrong


def test_kerb_offset_half_lane_plus_1_0_m_is_inside_and_plus_1_5_m_outside():
  town = synthetic_town()
  nearest = jax.jit(lambda p: outside_lanes.nearest_driving_lane(town, jnp.int32(0), p))
  threshold = 0.5 * LANE_WIDTH + outside_lanes.ALLOWED_OUT_DISTANCE_M  # 3.05 m
  for offset, outside in ((0.5 * LANE_WIDTH + 1.0, False), (0.5 * LANE_WIDTH + 1.5, True)):
    lane = nearest(jnp.asarray([100.0, -offset]))
    assert int(lane.lane) == 0 and float(lane.distance) == pytest.approx(offset, abs=1e-5)
    assert bool(lane.distance > threshold) == outside
  # Beyond the opposite lane's outer edge, the same rule from lane 1.
  lane = nearest(jnp.asarray([100.0, 3.5 + 3.25]))
  assert int(lane.lane) == 1 and float(lane.distance) > threshold


def test_pct_is_of_route_metres_passed_not_of_the_odometer(drive):
  kerb = -(0.5 * LANE_WIDTH + 1.5)
  # 100 m on the lane, 50 m outside it (with 10 weaves across the verge, 55 m more odometer), 50 m back on it.
  weave = [(120.0, kerb - 2.75 * (i % 2)) for i in range(1, 21)]
  positions = path((0.5, 0.0), (100.0, 0.0), (100.0, kerb), (120.0, kerb), *weave, (150.0, kerb), (150.0, 0.0),
                   (200.0, 0.0))
  final, events = drive(positions)
  outside = np.asarray(events["outside"])[:len(positions)]
  expected_total, expected_wrong = reference_passed(positions, outside)
  assert float(final.passed_m) == pytest.approx(expected_total, abs=1e-3)
  assert float(final.wrong_m) == pytest.approx(expected_wrong, abs=1e-3)
  assert expected_wrong == pytest.approx(50.0, abs=1.0) and expected_total == pytest.approx(199.0, abs=1.0)
  pct = float(outside_lanes.outside_pct(final.wrong_m, final.passed_m))
  assert pct == pytest.approx(100.0 * expected_wrong / expected_total, rel=1e-5)
  odometer = float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1)))
  assert odometer > expected_total + 50.0  # an odometer share would be much smaller


def test_opposite_lane_counts_as_wrong_lane_and_back_clears_it(drive):
  positions = path((0.5, 0.0), (100.0, 0.0), (100.0, 3.5), (150.0, 3.5), (150.0, 0.0), (199.0, 0.0))
  final, events = drive(positions)
  wrong = np.asarray(events["wrong_lane"])[:len(positions)]
  on_opposite = positions[:, 1] > 0.5 * LANE_WIDTH
  np.testing.assert_array_equal(wrong, on_opposite)  # toggled on entering lane 1 (180 deg), off on leaving it
  assert not np.any(np.asarray(events["outside"]))
  total, expected_wrong = reference_passed(positions, wrong)
  assert float(final.wrong_m) == pytest.approx(expected_wrong, abs=1e-3) and expected_wrong == pytest.approx(50.0, abs=1.0)


def test_no_wrong_lane_in_a_junction_and_opposite_lane_after_it(drive):
  # Through the junction connector (x 200..220), into the westbound lane 4 heading east: wrong after the junction.
  positions = path((190.0, 0.0), (205.0, 0.0), (210.0, 3.5), (260.0, 3.5))
  _, events = drive(positions)
  wrong = np.asarray(events["wrong_lane"])[:len(positions)]
  # At y = 3.5 the connector (3.5 m away) is nearest until lane 4's end (220, 3.5) comes closer, at x > 216.5.
  nearest_is_connector = (positions[:, 0] > 200.0) & (positions[:, 0] < 216.5)
  assert not np.any(wrong[nearest_is_connector])
  assert np.all(wrong[positions[:, 0] > 216.5])  # entered from a junction heading 180 deg off the lane (>= 120)


def test_cutting_across_a_junction_on_paved_road_is_not_outside(drive):
  # 1.5 lanes off the connector line inside the junction is still within 3.05 m of lane 2 or lane 1/4's ends.
  positions = path((195.0, 0.0), (210.0, -2.9), (230.0, 0.0))
  _, events = drive(positions)
  assert not np.any(np.asarray(events["outside"]))


def test_nearest_lane_agrees_with_numpy_on_a_generated_town(env):
  towns = env.towns
  pts = np.asarray(towns.lanes.points[0], np.float64)
  valid = np.asarray(towns.lanes.valid[0])
  bounds = np.asarray(towns.bounds[0])
  rng = np.random.default_rng(0)
  queries = rng.uniform(bounds[:2], bounds[2:], (64, 2))
  got = jax.jit(jax.vmap(lambda p: outside_lanes.nearest_driving_lane(towns, jnp.int32(0), p)))(jnp.asarray(queries, jnp.float32))
  a, b = pts[None, :, :-1], pts[None, :, 1:]  # [1, L, P-1, 2]
  q = queries[:, None, None]  # [Q, 1, 1, 2]
  ab = b - a
  t = np.clip(np.sum((q - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
  d = np.linalg.norm(q - (a + t[..., None] * ab), axis=-1).min(axis=2)  # [Q, L]
  d[:, ~valid] = np.inf
  np.testing.assert_allclose(np.asarray(got.distance), d.min(axis=1), atol=1e-3)
  np.testing.assert_allclose(d[np.arange(len(queries)), np.asarray(got.lane)], d.min(axis=1), atol=1e-3)
