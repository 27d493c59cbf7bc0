"""Collision repeat rule = scenario_runner CollisionTest: scripted contacts against a plain-Python port of the rule."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.sim import collisions

DT = 0.05
NUM_VEHICLES, NUM_PEDESTRIANS = 3, 2
STEPS = 800  # every scripted sequence is padded to this length (no contacts): one compile


class ReferenceCollisionTest:
  """CollisionTest's rule in plain Python: callbacks of a tick, then update()."""

  def __init__(self):
    self.registered, self.last_id, self.collision_time = [], None, None
    self.counts = {"pedestrian": 0, "vehicle": 0, "layout": 0}

  def event(self, kind, actor_id, location, time):
    if self.last_id is not None and self.last_id == actor_id:
      return
    if any(math.dist(location, site) <= 3.0 for site in self.registered):
      return
    self.counts[kind] += 1
    self.collision_time = time
    self.registered.append(tuple(location))
    if kind != "layout":
      self.last_id = actor_id

  def update(self, location, time):
    self.registered = [site for site in self.registered if math.dist(location, site) <= 5.0]
    if self.last_id is not None and time - self.collision_time > 5.0:
      self.last_id = None

  def tick(self, time, location, vehicles, pedestrians, layout):
    for j in np.flatnonzero(pedestrians):
      self.event("pedestrian", NUM_VEHICLES + int(j), location, time)
    for i in np.flatnonzero(vehicles):
      self.event("vehicle", int(i), location, time)
    if layout:
      self.event("layout", "layout", location, time)
    self.update(location, time)


@pytest.fixture(scope="module")
def run_contacts():
  """run(locations [T, 2], vehicles [T, N], pedestrians [T, M], layout [T]) -> per-step counts {kind: [T]}."""

  @jax.jit
  def run(locations, vehicles, pedestrians, layout):
    def body(memory, x):
      time, location, v, p, s = x
      memory, counts = collisions.register_collisions(memory, time=time, location=location, hit_vehicle=v,
                                                      hit_pedestrian=p, hit_layout=s)
      return memory, counts
    times = DT * (1 + jnp.arange(locations.shape[0], dtype=jnp.float32))
    return jax.lax.scan(body, collisions.initial_memory(), (times, locations, vehicles, pedestrians, layout))[1]

  def call(locations, vehicles=None, pedestrians=None, layout=None):
    steps = len(locations)
    vehicles = np.zeros((steps, NUM_VEHICLES), bool) if vehicles is None else vehicles
    pedestrians = np.zeros((steps, NUM_PEDESTRIANS), bool) if pedestrians is None else pedestrians
    layout = np.zeros(steps, bool) if layout is None else layout
    assert steps <= STEPS
    pad = lambda a, value: np.concatenate([a, np.repeat(value, STEPS - steps, 0)])  # noqa: E731  one compile
    out = run(jnp.asarray(pad(locations, locations[-1:]), jnp.float32), jnp.asarray(pad(vehicles, vehicles[:1] & False)),
              jnp.asarray(pad(pedestrians, pedestrians[:1] & False)), jnp.asarray(pad(layout, layout[:1] & False)))
    reference = ReferenceCollisionTest()
    for t in range(steps):
      reference.tick(DT * (t + 1), np.asarray(locations[t], np.float64), vehicles[t], pedestrians[t], layout[t])
    totals = {kind: int(np.sum(v)) for kind, v in out.items()}
    assert totals == reference.counts
    return totals

  return call


def test_pinned_against_a_wall_for_40_s_counts_one_layout_collision(run_contacts):
  steps = int(40.0 / DT)
  locations = np.tile([[10.0, 5.0]], (steps, 1))
  assert run_contacts(locations, layout=np.ones(steps, bool)) == {"pedestrian": 0, "vehicle": 0, "layout": 1}


def test_a_vehicle_in_contact_for_10_s_at_one_spot_counts_once(run_contacts):
  # The id is cleared after 5 s, but the location (within 3 m) still drops the contact.
  steps = int(10.0 / DT)
  vehicles = np.zeros((steps, NUM_VEHICLES), bool)
  vehicles[:, 0] = True
  totals = run_contacts(np.tile([[0.0, 0.0]], (steps, 1)), vehicles=vehicles)
  assert totals["vehicle"] == 1


def test_leaving_more_than_5_m_and_hitting_again_counts_twice(run_contacts):
  # Wall contact at x = 0 for 1 s, drive 6 m away at 3 m/s (no contact), contact again for 1 s.
  x = np.concatenate([np.zeros(20), np.linspace(0.15, 6.0, 40), np.full(20, 6.0)])
  locations = np.stack([x, np.zeros_like(x)], 1)
  layout = np.concatenate([np.ones(20, bool), np.zeros(40, bool), np.ones(20, bool)])
  assert run_contacts(locations, layout=layout)["layout"] == 2
  # The same at 4 m: within 5 m the first location is still remembered, but 4 m > 3 m, so it counts too.
  x4 = np.concatenate([np.zeros(20), np.linspace(0.1, 4.0, 40), np.full(20, 4.0)])
  assert run_contacts(np.stack([x4, np.zeros_like(x4)], 1), layout=layout)["layout"] == 2
  # At 2.5 m it is dropped (within 3 m of the remembered location).
  x2 = np.concatenate([np.zeros(20), np.linspace(0.1, 2.5, 40), np.full(20, 2.5)])
  assert run_contacts(np.stack([x2, np.zeros_like(x2)], 1), layout=layout)["layout"] == 1


def test_two_actors_hit_within_3_m_count_once(run_contacts):
  # Vehicle 0 at x = 0, then 1 s later vehicle 1 at x = 2 m: one registered collision; a pedestrian at
  # 2.9 m is dropped too, one at 3.2 m is not.
  steps = 80
  x = np.concatenate([np.zeros(20), np.linspace(0.1, 2.0, 20), np.linspace(2.05, 3.2, 40)])
  vehicles = np.zeros((steps, NUM_VEHICLES), bool)
  pedestrians = np.zeros((steps, NUM_PEDESTRIANS), bool)
  vehicles[0:5, 0] = True
  vehicles[38:40, 1] = True
  pedestrians[np.argmin(np.abs(x - 2.9)), 0] = True
  pedestrians[-1, 1] = True
  totals = run_contacts(np.stack([x, np.zeros_like(x)], 1), vehicles=vehicles, pedestrians=pedestrians)
  assert totals == {"pedestrian": 1, "vehicle": 1, "layout": 0}


def test_same_vehicle_again_after_5_s_counts_only_away_from_the_first_spot(run_contacts):
  # Vehicle 0 touches at t = 0.05 s; the ego creeps on at 0.5 m/s, touching vehicle 0 all along. The id is
  # cleared after 5 s, but the ego is then only 2.5 m from the first spot: dropped until it is > 3 m away.
  steps = int(8.0 / DT)
  x = 0.5 * DT * np.arange(steps)
  vehicles = np.zeros((steps, NUM_VEHICLES), bool)
  vehicles[:, 0] = True
  totals = run_contacts(np.stack([x, np.zeros_like(x)], 1), vehicles=vehicles)
  assert totals["vehicle"] == 2  # the second one at x just above 3 m, t about 6 s


def test_random_contact_sequences_match_the_reference(run_contacts):
  rng = np.random.default_rng(0)
  for _ in range(3):
    steps = 400
    heading = np.cumsum(rng.normal(0.0, 0.2, steps))
    speed = rng.uniform(0.0, 4.0, steps) * (rng.random(steps) > 0.3)
    locations = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * (speed * DT)[:, None], 0)
    vehicles = rng.random((steps, NUM_VEHICLES)) < 0.05
    pedestrians = rng.random((steps, NUM_PEDESTRIANS)) < 0.02
    layout = rng.random(steps) < 0.05
    run_contacts(locations, vehicles=vehicles, pedestrians=pedestrians, layout=layout)  # asserts agreement


def test_ring_holds_every_remembered_location():
  # Locations pairwise > 3 m apart within 5 m of the ego: fewer than NUM_SITES fit (greedy packing check).
  rng = np.random.default_rng(1)
  best = 0
  for _ in range(200):
    points = []
    for p in rng.uniform(-5.0, 5.0, (400, 2)):
      if np.linalg.norm(p) <= 5.0 and all(np.linalg.norm(p - q) > 3.0 for q in points):
        points.append(p)
    best = max(best, len(points))
  assert best < collisions.NUM_SITES
