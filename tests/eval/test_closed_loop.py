"""Closed loop on the tiny world: a perfect route, exact collision penalties, the route-ending infractions, and the
slot pool (per-episode results and recordings independent of the slot count and order, one compile with refills)."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.eval import ExpertAgent, ScriptedAgent, ScriptedPlan, Suite, evaluate
from mfjax.eval.closed_loop import eval_env
from mfjax.eval.metrics import PENALTIES
from mfjax.sim import get_world_config

WORLD = get_world_config("tiny")
ONE_SHORT = Suite("test_short", 1, routes_per_town=1, route_length_cap_m=30.0)
ONE_LONG = Suite("test_long", 1, routes_per_town=1, route_length_cap_m=300.0)  # timeout 245 s > blocked 180 s
POOL = Suite("test_pool", 1, routes_per_town=2, route_length_cap_m=30.0)  # x 3 repeats = 6 episodes


def _empty_roads_with_parked_car(state):
  """Only NPC car 0, parked on the route's first lane 8 m ahead of the ego's box; no pedestrians."""
  towns = eval_env(WORLD, True).towns
  world = state.pipeline_state
  v = world.vehicles
  v = v.replace(valid=jnp.zeros_like(v.valid).at[0].set(True),
                lane=v.lane.at[0].set(towns.routes.lanes[world.town, world.route, 0]),
                s=v.s.at[0].set(8.0 + WORLD.ego.length_m), speed=jnp.zeros_like(v.speed),
                speed_factor=jnp.zeros_like(v.speed))
  peds = world.pedestrians.replace(valid=jnp.zeros_like(world.pedestrians.valid))
  return state.replace(pipeline_state=world.replace(vehicles=v, pedestrians=peds))


class _Records(logging.Handler):
  def __init__(self):
    super().__init__(logging.WARNING)
    self.messages = []

  def emit(self, record):
    self.messages.append(record.getMessage())


@pytest.fixture(scope="module")
def one_slot():
  """ONE_SHORT twice and POOL (6 episodes) twice, all in one slot (B = 1); and the jit names compiled meanwhile."""
  handler, logger = _Records(), logging.getLogger("jax")
  level = logger.level
  logger.addHandler(handler)
  logger.setLevel(logging.WARNING)
  try:
    with jax.log_compiles():
      runs = [evaluate(ExpertAgent(), suite, [0.0], repeats, WORLD, slots=1)
              for suite, repeats in ((ONE_SHORT, 1), (ONE_SHORT, 1), (POOL, 3), (POOL, 3))]
  finally:
    logger.removeHandler(handler)
    logger.setLevel(level)
  return runs, [m.split(" with ")[0] for m in handler.messages if m.startswith("Compiling jit(")]


def test_one_compile_for_every_run_and_refill(one_slot):
  runs, compiled = one_slot
  # Two suites, 2 + 6 episodes through one slot, 5 refills per POOL run: `run` and `refill` compile once each.
  assert compiled.count("Compiling jit(_run)") == 1, compiled
  assert compiled.count("Compiling jit(_refill)") == 1, compiled
  assert runs[2]["timing"]["refills"] == 5 and runs[2]["timing"]["slots"] == 1
  assert all(r["timing"]["compile_s"] == 0.0 for r in runs[1:])


def test_expert_drives_a_short_route_perfectly(one_slot):
  (result, again, _, _), _ = one_slot
  assert again["routes"] == result["routes"]  # deterministic
  assert again["timing"]["compile_s"] == 0.0 and again["routes"] == result["routes"]  # and deterministic
  route = result["routes"][0]
  assert route["status"] == "completed"
  assert route["rc"] == 100.0 and route["penalty"] == 1.0 and route["ds"] == 100.0
  assert all(count == 0 for count in route["infractions"].values())
  assert result["summary"]["0.0"]["ds"] == 100.0
  assert result["suite"]["tag"] == "test_short@v1" and route["suite"] == "test_short@v1"
  assert 0.0 < route["end_time_s"] < 0.8 * 30.0 + 5.0
  assert route["driven_km"] == pytest.approx(0.030, abs=0.003)


def test_driving_through_a_parked_car_costs_exactly_one_vehicle_penalty():
  plan = ScriptedPlan.make(steer=None, throttle=0.5, brake=0.0)  # the expert's steering, never braking
  result = evaluate(ScriptedAgent(), ONE_SHORT, 0.0, 1, WORLD, params=plan, initial_state_fn=_empty_roads_with_parked_car)
  route = result["routes"][0]
  assert route["infractions"]["collisions_vehicle"] == 1
  assert sum(route["infractions"].values()) == 1
  assert route["status"] == "completed" and route["rc"] == 100.0 and route["outside_pct"] == 0.0
  assert route["penalty"] == pytest.approx(PENALTIES["collisions_vehicle"])
  assert route["ds"] == pytest.approx(100.0 * PENALTIES["collisions_vehicle"])
  assert result["summary"]["0.0"]["infractions_per_km"]["collisions_vehicle"] == pytest.approx(1 / 0.030, rel=1e-3)


def test_leaving_the_route_ends_it_as_deviated():
  # Straight ahead at full throttle: the tiny world's route 0 bends away within 10 s.
  result = evaluate(ScriptedAgent(), ONE_LONG, 0.0, 1, WORLD, params=ScriptedPlan.make(0.0, 1.0, 0.0))
  route = result["routes"][0]
  assert route["status"] == "deviated" and route["infractions"]["route_dev"] == 1
  assert route["rc"] < 100.0 and route["end_time_s"] < 20.0
  # Deviation carries no penalty factor: the penalty is that of the other events and the outside share alone.
  expected = 1.0 - route["outside_pct"] / 100.0
  for name, count in route["infractions"].items():
    if name != "route_dev":
      expected *= PENALTIES[name] ** count
  assert route["penalty"] == pytest.approx(expected, rel=1e-5)
  assert route["ds"] == pytest.approx(route["rc"] * route["penalty"], rel=1e-5)


@pytest.mark.slow(seconds=70)
def test_braking_forever_ends_the_route_as_blocked():
  result = evaluate(ScriptedAgent(), ONE_LONG, 0.0, 1, WORLD, params=ScriptedPlan.make(0.0, 0.0, 1.0))
  route = result["routes"][0]
  assert route["status"] == "blocked" and route["infractions"]["vehicle_blocked"] == 1
  assert route["end_time_s"] == pytest.approx(WORLD.infractions.blocked_s, abs=0.1)
  assert route["rc"] == 0.0 and route["penalty"] == 1.0 and route["ds"] == 0.0


def test_slot_pool_results_do_not_depend_on_the_slot_count_or_order(one_slot):
  (_, _, one, again), _ = one_slot
  record = (4, 1)
  every = evaluate(ExpertAgent(), POOL, [0.0], 3, WORLD, slots=None, record=record)  # B = 6, no refills
  two = evaluate(ExpertAgent(), POOL, [0.0], 3, WORLD, slots=2, record=record)  # B = 2, queue 4, 1, 0, 2, 3, 5
  # A pool of 6 with nothing pending: once 3 or fewer are live, they are gathered into 3 slots (not below the 2
  # recorded ones). Chunks of 1 s, so that the episodes end in different chunks.
  compacted = evaluate(ExpertAgent(), POOL, [0.0], 3, WORLD, slots=6, record=record, compact_min_slots=2, chunk_s=1.0)
  end_times = [r["end_time_s"] for r in every["routes"]]
  assert len(set(end_times)) > 1 and all(r["status"] == "completed" for r in every["routes"])  # the pool has work
  assert [r["repeat"] for r in every["routes"]] == [0, 0, 1, 1, 2, 2]  # episode order
  assert every["routes"] == two["routes"] == one["routes"] == again["routes"] == compacted["routes"]
  assert every["timing"]["refills"] == 0 and two["timing"]["refills"] == 4 and two["timing"]["slots"] == 2
  assert every["timing"]["widths"] == [6] and two["timing"]["widths"] == [2] and compacted["timing"]["widths"] == [6, 3]
  # The dead share of the network's work: slot-seconds run - the episodes' own time, over slot-seconds run.
  for result in (every, two, one, compacted):
    t = result["timing"]
    assert t["dead_fraction"] == pytest.approx(1.0 - sum(end_times) / t["slot_sim_s"])
  assert every["timing"]["slot_sim_s"] == pytest.approx(6 * every["timing"]["sim_s"])
  assert compacted["timing"]["slot_sim_s"] < every["timing"]["slot_sim_s"]
  # Recordings follow the episode, not the slot: the same frames up to each episode's end.
  for k, episode in enumerate(record):
    a, b, c = (jax.tree.map(lambda x: x[:, k], r["recordings"]["world"]) for r in (every, two, compacted))
    frames = int(np.argmax(np.asarray(a.infractions.status) != 0)) + 1
    assert frames > 1 and min(x.time.shape[0] for x in (a, b, c)) >= frames
    jax.tree.map(lambda x, y, z: (np.testing.assert_array_equal(x[:frames], y[:frames]),
                                  np.testing.assert_array_equal(x[:frames], z[:frames])), a, b, c)
    assert float(a.time[frames - 2]) < every["routes"][episode]["end_time_s"] <= float(a.time[frames - 1])
  assert every["recordings"]["batch_index"] == two["recordings"]["batch_index"] == list(record)
