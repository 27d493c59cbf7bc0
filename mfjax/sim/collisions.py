"""Collision registration: the CARLA leaderboard 1.0 repeat rule, with fixed shapes.

The rule is scenario_runner `CollisionTest` (branch leaderboard-1.0,
`srunner/scenariomanager/scenarioatomics/atomic_criteria.py`). CARLA's
collision sensor fires on every tick in contact; `CollisionTest` drops an
event when

  (a) the other actor is `last_id`, the actor of the last registered
      collision with a vehicle or pedestrian (never set by static layout,
      CARLA's actor id 0), which is cleared once more than
      `MAX_ID_TIME` = 5 s passed since the last registered collision of any
      kind; or
  (b) the ego is within `MIN_AREA_OF_COLLISION` = 3 m (<=) of a remembered
      location of a registered collision; a location is forgotten once the
      ego is more than `MAX_AREA_OF_COLLISION` = 5 m from it, whatever the
      time.

So a car pinned against a wall counts one layout collision however long it
pushes; leaving the spot by more than 5 m and hitting again counts a second;
two actors hit within 3 m of each other count once. Distances are in the
ground plane, from the ego's box centre (CARLA's actor location).

One step (`register_collisions`), in the leaderboard's order: the sensor
events of the tick first (with the memory left by the previous step), then
`CollisionTest.update` (forget far locations, clear `last_id`). Within a tick
CARLA delivers events in no defined order; here pedestrians come first, then
vehicles (lowest index first), then layout. The first event that survives
(a) and (b) is registered and stores the ego's location, so every later event
of the same tick is dropped by (b): at most one collision per step.

Remembered locations live in a ring of `NUM_SITES` slots. They are pairwise
more than 3 m apart (each was stored more than 3 m from all others) and lie
within 5 m + one step of the ego, so discs of radius 1.5 m around them are
disjoint inside a disc of radius about 6.5 m: at most (6.5 / 1.5)^2 < 19 of
them. With 20 slots the ring never overwrites a location still remembered.

Actor ids: -1 none, 0..N-1 vehicles, N..N+M-1 pedestrians.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import geometry
from mfjax.sim.town import Town

MIN_AREA_OF_COLLISION_M = 3.0  # an event this close (<=) to a remembered location is dropped
MAX_AREA_OF_COLLISION_M = 5.0  # a location farther than this from the ego is forgotten
MAX_ID_TIME_S = 5.0  # last_id is cleared once more than this passed since the last registered collision
NUM_SITES = 20  # ring of remembered locations (see the module docstring for why this suffices)
NO_ACTOR = -1
NEVER = -1e9  # s, "no collision registered yet"
NEAR_STATIC = 16  # static boxes checked per step (the nearest by centre distance minus radius)

PEDESTRIAN, VEHICLE, LAYOUT = 0, 1, 2


@flax.struct.dataclass
class CollisionMemory:
  """`CollisionTest`'s memory: the last actor id, its time, and the remembered locations."""

  last_id: jax.Array  # [] int32 actor id (NO_ACTOR, vehicle i, or N + pedestrian j)
  last_time: jax.Array  # [] s of the last registered collision of any kind (NEVER if none)
  sites: jax.Array  # [NUM_SITES, 2] m, world frame, ego box centres at registered collisions
  site_valid: jax.Array  # [NUM_SITES] bool, still remembered
  next_site: jax.Array  # [] int32 ring slot the next registration writes


def initial_memory() -> CollisionMemory:
  return CollisionMemory(
      last_id=jnp.asarray(NO_ACTOR, jnp.int32), last_time=jnp.asarray(NEVER, jnp.float32),
      sites=jnp.zeros((NUM_SITES, 2), jnp.float32), site_valid=jnp.zeros(NUM_SITES, bool),
      next_site=jnp.zeros((), jnp.int32))


def register_collisions(memory: CollisionMemory, *, time: jax.Array, location: jax.Array, hit_vehicle: jax.Array,
                        hit_pedestrian: jax.Array, hit_layout: jax.Array) -> tuple[CollisionMemory, dict]:
  """One step of `CollisionTest`: which of this step's contacts register, and the updated memory.

  Args:
    memory: the state after the previous step.
    time: [] s, the simulation time of this step.
    location: [2] m, world frame, the ego's box centre after the step.
    hit_vehicle: [N] bool, the ego's box overlaps vehicle i this step.
    hit_pedestrian: [M] bool, overlaps pedestrian j.
    hit_layout: [] bool, the ego touched static layout (a wall or building).

  Returns:
    (memory, counts) with counts {"pedestrian", "vehicle", "layout"}: [] int32,
    at most one of them 1.
  """
  num_vehicles = hit_vehicle.shape[0]
  vehicle_ids = jnp.arange(num_vehicles, dtype=jnp.int32)
  pedestrian_ids = num_vehicles + jnp.arange(hit_pedestrian.shape[0], dtype=jnp.int32)
  # (a) the same actor as last time; (b) too close to a remembered location.
  pedestrian_ok = hit_pedestrian & (pedestrian_ids != memory.last_id)
  vehicle_ok = hit_vehicle & (vehicle_ids != memory.last_id)
  distance = jnp.linalg.norm(memory.sites - location[None], axis=-1)  # [NUM_SITES]
  near = jnp.any(memory.site_valid & (distance <= MIN_AREA_OF_COLLISION_M))
  any_pedestrian, any_vehicle = jnp.any(pedestrian_ok), jnp.any(vehicle_ok)
  registered = ~near & (any_pedestrian | any_vehicle | hit_layout)
  kind = jnp.where(any_pedestrian, PEDESTRIAN, jnp.where(any_vehicle, VEHICLE, LAYOUT))
  actor = jnp.where(any_pedestrian, pedestrian_ids[jnp.argmax(pedestrian_ok)] if pedestrian_ids.shape[0] else NO_ACTOR,
                    jnp.where(any_vehicle, vehicle_ids[jnp.argmax(vehicle_ok)] if num_vehicles else NO_ACTOR, NO_ACTOR))
  slot = memory.next_site
  sites = jnp.where(registered, memory.sites.at[slot].set(location), memory.sites)
  site_valid = jnp.where(registered, memory.site_valid.at[slot].set(True), memory.site_valid)
  last_time = jnp.where(registered, time, memory.last_time)
  last_id = jnp.where(registered & (kind != LAYOUT), actor, memory.last_id)
  next_site = jnp.where(registered, (slot + 1) % NUM_SITES, slot)
  # CollisionTest.update: forget far locations, clear last_id after MAX_ID_TIME_S.
  site_valid = site_valid & (jnp.linalg.norm(sites - location[None], axis=-1) <= MAX_AREA_OF_COLLISION_M)
  last_id = jnp.where((last_id != NO_ACTOR) & (time - last_time > MAX_ID_TIME_S), NO_ACTOR, last_id)
  new = CollisionMemory(last_id=last_id.astype(jnp.int32), last_time=last_time.astype(jnp.float32), sites=sites,
                        site_valid=site_valid, next_site=next_site.astype(jnp.int32))
  counts = {name: (registered & (kind == value)).astype(jnp.int32)
            for name, value in (("pedestrian", PEDESTRIAN), ("vehicle", VEHICLE), ("layout", LAYOUT))}
  return new, counts


def static_overlaps(towns: Town, k: jax.Array, center: jax.Array, yaw: jax.Array, half: jax.Array) -> jax.Array:
  """Whether a box (center [2] m, yaw [] rad, half [2] m) overlaps any static obstacle of town k: [] bool."""
  statics = towns.statics
  reach = jnp.linalg.norm(statics.center[k] - center[None], axis=-1) - jnp.linalg.norm(statics.half_extent[k], axis=-1)
  reach = jnp.where(statics.valid[k], reach, jnp.inf)
  count = min(NEAR_STATIC, reach.shape[0])
  _, near = jax.lax.top_k(-reach, count)
  hit = geometry.boxes_overlap(center, yaw, half, statics.center[k, near], statics.yaw[k, near], statics.half_extent[k, near])
  return jnp.any(hit & statics.valid[k, near])
