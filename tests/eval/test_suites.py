"""Route suites: deterministic given their seed, eval towns only, conditions spread, caps applied."""

import dataclasses

import numpy as np
import pytest

from mfjax.eval import LONGSET6, LONGSET6_FULL, SMOKE, SuiteError, get_suite
from mfjax.eval.suites import NUM_DAYLIGHTS, Suite
from mfjax.sim import get_world_config


def test_longset6_uses_the_longest_routes_of_the_eval_towns_only():
  world = get_world_config("cpu")
  routes = LONGSET6.routes(world)
  assert len(routes) == 6 * world.num_eval_towns
  assert {r.town for r in routes} == set(range(world.num_train_towns, world.num_towns))
  for town in {r.town for r in routes}:
    assert sorted(r.route for r in routes if r.town == town) == list(range(6))  # routes are stored longest first
  assert all(r.length_m == min(r.full_length_m, LONGSET6.route_length_cap_m) for r in routes)
  full = LONGSET6_FULL.routes(world)
  assert [(r.town, r.route) for r in full] == [(r.town, r.route) for r in routes]
  assert all(r.length_m == r.full_length_m > 1000.0 for r in full)


def test_suites_are_deterministic_and_seeded():
  world = get_world_config("tiny")
  suite = Suite("probe", 1, routes_per_town=4, seed=3)
  assert suite.routes(world) == suite.routes(world)
  np.testing.assert_array_equal(np.asarray(suite.scenario_key(2, 1)), np.asarray(suite.scenario_key(2, 1)))
  assert not np.array_equal(np.asarray(suite.scenario_key(2, 0)), np.asarray(suite.scenario_key(2, 1)))
  other = dataclasses.replace(suite, seed=4)
  assert [suite.conditions_of(i) for i in range(36)] != [other.conditions_of(i) for i in range(36)]
  assert not np.array_equal(np.asarray(suite.scenario_key(0)), np.asarray(other.scenario_key(0)))


@pytest.mark.parametrize("seed", [0, 1])
def test_conditions_cover_every_weather_and_daylight(seed):
  suite = dataclasses.replace(LONGSET6, seed=seed)
  conditions = [suite.conditions_of(i) for i in range(36)]
  assert sorted(conditions) == list(range(36))  # 36 routes: every preset once
  for block in range(6):  # every block of 6 routes: each weather and each daylight once
    chunk = conditions[6 * block: 6 * block + 6]
    assert sorted(c // NUM_DAYLIGHTS for c in chunk) == list(range(6))
    assert sorted(c % NUM_DAYLIGHTS for c in chunk) == list(range(6))


def test_smoke_suite_is_two_short_routes_and_tags_are_versioned():
  routes = SMOKE.routes(get_world_config("tiny"))
  assert len(routes) == 2 and all(r.length_m == 40.0 for r in routes)
  assert SMOKE.tag == "smoke@v1" and LONGSET6.tag == "longset6@v1"
  assert SMOKE.describe(get_world_config("tiny"))["routes"][0]["weather"] in ("clear", "cloudy", "wet", "mid_rain",
                                                                               "hard_rain", "fog")


def test_bad_suites_raise_naming_the_problem():
  with pytest.raises(SuiteError, match="unknown suite 'nope'"):
    get_suite("nope")
  with pytest.raises(SuiteError, match="routes_per_town=6"):
    LONGSET6.routes(get_world_config("tiny"))  # the tiny world's eval town has only 4 routes
  with pytest.raises(SuiteError, match="route_length_cap_m"):
    Suite("bad", 1, routes_per_town=1, route_length_cap_m=-1.0).validate()
