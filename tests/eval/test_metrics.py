"""Leaderboard scoring on hand-built infraction records: penalties, outside lanes, RC snap, DS clamp, aggregation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.eval import LEADERBOARD_PENALTIES, PENALTIES, aggregate, route_score


def test_penalty_table():
  assert PENALTIES["collisions_pedestrian"] == 0.50
  assert PENALTIES["collisions_vehicle"] == 0.60
  assert PENALTIES["collisions_layout"] == 0.65
  assert PENALTIES["red_light"] == 0.70
  assert PENALTIES["stop_infraction"] == 1.0 and LEADERBOARD_PENALTIES["stop_infraction"] == 0.80
  for name in ("route_dev", "vehicle_blocked", "route_timeout"):
    assert PENALTIES[name] == 1.0


def test_clean_route_scores_its_completion():
  out = route_score(100.0, {}, 0.0)
  assert (float(out["rc"]), float(out["penalty"]), float(out["ds"])) == (100.0, 1.0, 100.0)
  out = route_score(62.5, {"route_dev": 1, "route_timeout": 0, "vehicle_blocked": 1, "stop_infraction": 3}, 0.0)
  assert float(out["penalty"]) == 1.0 and float(out["ds"]) == 62.5


def test_penalty_is_the_product_over_events():
  infractions = {"collisions_pedestrian": 1, "collisions_vehicle": 2, "collisions_layout": 1, "red_light": 3}
  out = route_score(80.0, infractions, 0.0)
  expected = 0.5 * 0.6**2 * 0.65 * 0.7**3  # 0.0401310
  assert float(out["penalty"]) == pytest.approx(expected, rel=1e-12)
  assert float(out["ds"]) == pytest.approx(80.0 * expected, rel=1e-12)
  # One scripted collision costs exactly its penalty.
  assert float(route_score(100.0, {"collisions_vehicle": 1})["ds"]) == pytest.approx(60.0)


def test_outside_lanes_multiplies_the_penalty():
  out = route_score(90.0, {"red_light": 1}, outside_lanes_pct=12.0)
  assert float(out["penalty"]) == pytest.approx(0.7 * 0.88, rel=1e-12)
  assert float(out["ds"]) == pytest.approx(90.0 * 0.7 * 0.88, rel=1e-12)


def test_route_completion_snaps_to_100_near_the_end():
  assert float(route_score(99.5, {}, 0.0, distance_to_end_m=4.0)["rc"]) == 100.0
  assert float(route_score(99.5, {}, 0.0, distance_to_end_m=12.0)["rc"]) == 99.5  # too far from the end
  assert float(route_score(98.9, {}, 0.0, distance_to_end_m=1.0)["rc"]) == 98.9  # not > 99 %
  assert float(route_score(99.5, {}, 0.0)["rc"]) == 99.5  # no distance given: no snap
  snapped = route_score(99.5, {"collisions_layout": 1}, 0.0, distance_to_end_m=4.0)
  assert float(snapped["ds"]) == pytest.approx(65.0)


def test_driving_score_is_clamped_at_zero():
  out = route_score(50.0, {}, outside_lanes_pct=120.0)  # a malformed pct makes the penalty negative
  assert float(out["penalty"]) == pytest.approx(-0.2)
  assert float(out["ds"]) == 0.0


def test_unknown_infraction_name_raises():
  with pytest.raises(KeyError, match="collision_ped"):
    route_score(50.0, {"collision_ped": 1}, 0.0)


def test_numpy_in_numpy_out_and_jit_vmap_with_array_counts():
  out = route_score(np.float64(70.0), {"red_light": np.int64(1)}, 0.0)
  assert isinstance(out["ds"], (np.ndarray, np.generic)) and not isinstance(out["ds"], jax.Array)
  assert float(out["ds"]) == pytest.approx(49.0)

  @jax.jit
  def score(rc, pedestrians, vehicles, pct, distance):
    return route_score(rc, {"collisions_pedestrian": pedestrians, "collisions_vehicle": vehicles}, pct, distance)

  rc = jnp.array([100.0, 99.5, 40.0, 10.0])
  pedestrians = jnp.array([0, 1, 0, 2], jnp.int32)
  vehicles = jnp.array([0, 0, 2, 1], jnp.int32)
  pct = jnp.array([0.0, 0.0, 25.0, 0.0])
  distance = jnp.array([0.0, 3.0, 500.0, 900.0])
  batched = score(rc, pedestrians, vehicles, pct, distance)
  assert batched["ds"].shape == (4,)
  expected_ds = [100.0, 100.0 * 0.5, 40.0 * 0.36 * 0.75, 10.0 * 0.25 * 0.6]
  np.testing.assert_allclose(batched["ds"], expected_ds, rtol=1e-6)
  per_route = jax.vmap(lambda *a: score(*a)["ds"])(rc, pedestrians, vehicles, pct, distance)
  np.testing.assert_allclose(per_route, expected_ds, rtol=1e-6)


def _record(rc, length_m, **infractions):
  out = route_score(rc, infractions, 0.0)
  return {**out, "length_m": length_m, "infractions": infractions}


def test_aggregate_mean_std_and_per_km():
  # Two routes, two evaluations.
  evaluation_a = [_record(100.0, 2000.0, collisions_vehicle=1), _record(50.0, 1000.0, red_light=2)]
  evaluation_b = [_record(80.0, 2000.0), _record(100.0, 1000.0, collisions_vehicle=1, red_light=1)]
  out = aggregate(evaluation_a + evaluation_b, repeats=2)
  assert (out["num_routes"], out["repeats"]) == (2, 2)
  # Per-evaluation DS: a = (60 + 50 * 0.49) / 2 = 42.25, b = (80 + 100 * 0.42) / 2 = 61.
  assert out["ds"] == pytest.approx((42.25 + 61.0) / 2)
  assert out["ds_std"] == pytest.approx(abs(61.0 - 42.25) / 2)  # population std of two values
  assert out["rc"] == pytest.approx((75.0 + 90.0) / 2)
  assert out["rc_std"] == pytest.approx(7.5)
  assert out["penalty"] == pytest.approx(((0.6 + 0.49) / 2 + (1.0 + 0.42) / 2) / 2)
  # km driven: a = 1.0 * 2 + 0.5 * 1 = 2.5 km, b = 0.8 * 2 + 1.0 * 1 = 2.6 km.
  assert out["km_driven"] == pytest.approx(2.55)
  # Per km pooled over routes and evaluations (result_parser.py): 2 vehicles and 3 red lights over 5.1 km.
  assert out["infractions_per_km"]["collisions_vehicle"] == pytest.approx(2 / 5.1)
  assert out["infractions_per_km"]["red_light"] == pytest.approx(3 / 5.1)
  assert out["evaluations"][0]["infractions_per_km"]["red_light"] == pytest.approx(2 / 2.5)
  assert out["infractions_per_km_std"]["red_light"] == pytest.approx(abs(2 / 2.5 - 1 / 2.6) / 2)
  assert out["infractions_per_km"]["collisions_pedestrian"] == 0.0
  assert out["infractions"]["red_light"] == pytest.approx(1.5)


def test_outside_route_lanes_pct_is_pooled_over_completed_km():
  # result_parser: 100 * sum of metres passed outside / sum of completed metres, over every route and repeat.
  a = {**_record(100.0, 2000.0), "outside_m": 100.0}
  b = {**_record(50.0, 1000.0), "outside_m": 0.0}
  c = {**_record(80.0, 2000.0), "outside_m": 40.0}
  d = {**_record(100.0, 1000.0)}  # no outside_m: counts 0
  out = aggregate([a, b, c, d], repeats=2)
  assert out["outside_route_lanes_pct"] == pytest.approx(100.0 * 140.0 / 5100.0)
  assert out["evaluations"][0]["outside_route_lanes_pct"] == pytest.approx(100.0 * 100.0 / 2500.0)
  assert out["evaluations"][1]["outside_route_lanes_pct"] == pytest.approx(100.0 * 40.0 / 2600.0)


def test_route_completion_snap_boundaries_are_strict():
  # RouteCompletionTest: RC > 99 % and distance < 10 m; exactly 99 % or exactly 10 m does not snap.
  assert float(route_score(99.0, {}, 0.0, distance_to_end_m=1.0)["rc"]) == 99.0
  assert float(route_score(99.5, {}, 0.0, distance_to_end_m=10.0)["rc"]) == 99.5
  assert float(route_score(99.01, {}, 0.0, distance_to_end_m=9.99)["rc"]) == 100.0


def test_aggregate_single_evaluation_and_jax_values():
  records = [_record(jnp.float32(100.0), 1500.0, collisions_layout=1), _record(jnp.float32(0.0), 500.0)]
  out = aggregate(records)
  assert out["ds"] == pytest.approx(32.5) and out["ds_std"] == 0.0
  assert out["infractions_per_km"]["collisions_layout"] == pytest.approx(1 / 1.5)
  with pytest.raises(ValueError):
    aggregate(records, repeats=3)
