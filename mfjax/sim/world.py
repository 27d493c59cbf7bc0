"""The world state of one env and its pure reset / step.

`WorldState` is everything that changes during an episode; the towns (static
data) are passed alongside it and indexed with `state.town`. Step order:

  1. the ego moves (exact bicycle step, `dynamics.py`); a static obstacle
     stops it: if the new box overlaps a building or wall, the ego keeps its
     old pose with speed 0 (walls are solid, so nothing leaves the map);
  2. NPC vehicles (IDM, yielding to the ego and pedestrians) and pedestrians
     (yielding to moving vehicles) move;
  3. time advances by dt; the route progress, the target point (route
     planner) and the infractions are updated (progress and infractions
     stop counting once the route has ended).

All shapes are static: N = traffic.num_vehicles, M = traffic.num_pedestrians.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import (collisions as collisions_lib, dynamics, geometry, infractions as inf_lib, outside_lanes,
                       pedestrians as peds_lib, routes as routes_lib, traffic)
from mfjax.configs.world import WorldConfig
from mfjax.sim.dynamics import EgoState
from mfjax.sim.town import Town


@flax.struct.dataclass
class RouteProgress:
  """Where the ego is along its route."""

  index: jax.Array  # [] int32, closest dense route point so far (never decreases)
  plan_index: jax.Array  # [] int32, route planner's first remaining sparse point
  progress_m: jax.Array  # [] m along the route
  completion: jax.Array  # [] percent, route completion RC
  distance: jax.Array  # [] m from the rear axle to the route
  lateral: jax.Array  # [] m signed offset from the route, left > 0
  target_point: jax.Array  # [2] m, world frame, the route planner's next point
  command: jax.Array  # [] int32 road option at the target point


@flax.struct.dataclass
class WorldState:
  """The state of one driving episode."""

  town: jax.Array  # [] int32 index into the stacked towns
  route: jax.Array  # [] int32 route index within the town
  time: jax.Array  # [] s since reset
  clock_offset: jax.Array  # [] s added to time for the traffic lights
  step: jax.Array  # [] int32
  ego: EgoState
  vehicles: traffic.Vehicles
  pedestrians: peds_lib.Pedestrians
  progress: RouteProgress
  infractions: inf_lib.InfractionState
  rng: jax.Array  # [2] uint32 key
  # [] m, the length that route completion, the 'completed' end and the timeout use: the route's full length,
  # or less when reset with a cap (`reset_world(..., route_length_m=...)`); the route's geometry is unchanged.
  route_length: jax.Array

  @property
  def clock(self) -> jax.Array:
    return self.time + self.clock_offset


def ego_obstacle(ego: EgoState, config: WorldConfig) -> dict:
  """The ego as an obstacle record for NPC and pedestrian logic (J = 1)."""
  return {
      "position": ego.box_center(config)[None], "yaw": ego.yaw[None],
      "half_length": jnp.full(1, 0.5 * config.ego.length_m), "half_width": jnp.full(1, 0.5 * config.ego.width_m),
      "half_extent": dynamics.ego_half_extent(config)[None], "speed": ego.speed[None], "valid": jnp.ones(1, bool),
  }


def _progress(towns: Town, k, r, index, plan_index, ego: EgoState, route_length, config: WorldConfig) -> RouteProgress:
  index, distance, lateral = routes_lib.update_progress(towns, k, r, index, ego.position)
  progress_m = jnp.minimum(routes_lib.route_arc(towns, k, r, index, config.route_spacing_m), route_length)
  completion = inf_lib.route_completion(progress_m, route_length, config)
  plan_index, target, command = routes_lib.plan_target(towns, k, r, plan_index, ego.position,
                                                        config.planner_min_distance_m, config.planner_max_distance_m)
  return RouteProgress(index=index, plan_index=plan_index, progress_m=progress_m, completion=completion,
                       distance=distance, lateral=lateral, target_point=target, command=command)


def reset_world(towns: Town, rng: jax.Array, config: WorldConfig, town_choices: jax.Array,
                town: jax.Array | None = None, route: jax.Array | None = None,
                route_length_m: jax.Array | float | None = None) -> WorldState:
  """A fresh episode: a town from `town_choices` [C] int32 (or `town`), a route (or `route`), new traffic.

  The ego starts at rest on the route's first point, facing along it.
  `route_length_m` ([] m, or None for the full route) caps the length that
  counts: the route is completed (RC 100) after min(cap, length) m, and its
  timeout is timeout_s_per_m * min(cap, length) + timeout_base_s. The
  route's points, the route planner's targets and the expert are unchanged,
  so a capped route is the first min(cap, length) m of the full route.
  """
  rng, rng_town, rng_route, rng_clock, rng_cars, rng_peds = jax.random.split(rng, 6)
  if town is None:
    town = town_choices[jax.random.randint(rng_town, (), 0, town_choices.shape[0])]
  k = jnp.asarray(town, jnp.int32)
  if route is None:
    score = jnp.where(towns.routes.valid[k], 0.0, -jnp.inf)
    route = jax.random.categorical(rng_route, score)
  r = jnp.asarray(route, jnp.int32)
  start = towns.routes.points[k, r, 0]
  direction = towns.routes.points[k, r, 1] - start
  ego = EgoState(position=start, yaw=jnp.arctan2(direction[1], direction[0]), speed=jnp.zeros(()))
  vehicles = traffic.spawn_vehicles(towns, k, rng_cars, ego.box_center(config), config)
  pedestrians = peds_lib.spawn_pedestrians(towns, k, rng_peds, config)
  zero_i = jnp.zeros((), jnp.int32)
  route_length = towns.routes.length[k, r]
  if route_length_m is not None:
    route_length = jnp.minimum(route_length, jnp.asarray(route_length_m, route_length.dtype))
  progress = _progress(towns, k, r, zero_i, zero_i, ego, route_length, config)
  center = ego.box_center(config)
  cycle = 4 * (config.traffic.green_s + config.traffic.yellow_s + config.traffic.all_red_s)
  return WorldState(
      town=k, route=r, time=jnp.zeros(()), clock_offset=jax.random.uniform(rng_clock, (), maxval=cycle), step=zero_i,
      ego=ego, vehicles=vehicles, pedestrians=pedestrians, progress=progress,
      infractions=inf_lib.initial_infractions(outside_lanes.nearest_driving_lane(towns, k, center),
                                              jnp.linalg.norm(center - start)),
      rng=rng, route_length=route_length)


def step_world(towns: Town, state: WorldState, action: jax.Array, config: WorldConfig) -> tuple[WorldState, dict]:
  """Advances the world one dt under the ego `action` [3] (steer, throttle, brake).

  Returns:
    (new state, events): per-step infraction events and progress (see
    `infractions.update_infractions`) plus `progress_m` (gained this step).
  """
  k, r = state.town, state.route
  rng, rng_cars, rng_peds = jax.random.split(state.rng, 3)
  half = dynamics.ego_half_extent(config)

  # 1. Ego, blocked by static obstacles.
  moved = dynamics.step_ego(state.ego, action, config)
  blocked = collisions_lib.static_overlaps(towns, k, moved.box_center(config), moved.yaw, half)
  ego = jax.tree.map(lambda old, new: jnp.where(blocked, old, new), state.ego, moved)
  ego = ego.replace(speed=jnp.where(blocked, 0.0, ego.speed))
  step_m = jnp.linalg.norm(ego.position - state.ego.position)

  # 2. Traffic.
  me = ego_obstacle(ego, config)
  peds = state.pedestrians
  ped_half = jnp.full(peds.valid.shape, 0.5 * config.traffic.pedestrian_size_m)
  ped_obstacle = {"position": peds.position, "half_length": ped_half, "half_width": ped_half,
                  "speed": jnp.zeros_like(ped_half), "valid": peds.valid, "beyond_bumper": True}
  on_route = state.progress.distance < 0.5 * config.lane_width_m
  ego_lane = jnp.where(on_route, towns.routes.lane_index[k, r, state.progress.index], -1)
  vehicles = traffic.step_vehicles(state.vehicles, towns, k, state.clock, {"ego": me, "pedestrians": ped_obstacle},
                                   ego_lane, rng_cars, config)
  movers = {
      "position": jnp.concatenate([me["position"], vehicles.position]),
      "yaw": jnp.concatenate([me["yaw"], vehicles.yaw]),
      "half_extent": jnp.concatenate([me["half_extent"], vehicles.half_extent]),
      "speed": jnp.concatenate([me["speed"], vehicles.speed]),
      "valid": jnp.concatenate([me["valid"], vehicles.valid]),
  }
  pedestrians = peds_lib.step_pedestrians(peds, towns, k, movers, rng_peds, config)

  # 3. Time, progress, infractions.
  time = state.time + config.dt
  running = state.infractions.status == inf_lib.RUNNING
  progress = _progress(towns, k, r, state.progress.index, state.progress.plan_index, ego, state.route_length, config)
  # Once the route has ended (completed, deviated, blocked, timed out) its progress is frozen.
  progress = jax.tree.map(lambda new, old: jnp.where(running, new, old), progress, state.progress)
  center = ego.box_center(config)
  hit_vehicle = geometry.boxes_overlap(center, ego.yaw, half, vehicles.position, vehicles.yaw, vehicles.half_extent) & vehicles.valid
  ped_half2 = jnp.stack([ped_half, ped_half], -1)
  hit_pedestrian = geometry.boxes_overlap(center, ego.yaw, half, pedestrians.position, pedestrians.yaw, ped_half2) & pedestrians.valid
  infractions, events = inf_lib.update_infractions(
      state.infractions, towns, k, r, time=time, clock=state.clock + config.dt, center=center, yaw=ego.yaw,
      hit_vehicle=hit_vehicle, hit_pedestrian=hit_pedestrian, hit_static=blocked, step_m=step_m, speed=ego.speed,
      completion=progress.completion, route_length=state.route_length, config=config)
  events["progress_m"] = progress.progress_m - state.progress.progress_m
  new_state = state.replace(time=time, step=state.step + 1, ego=ego, vehicles=vehicles, pedestrians=pedestrians,
                            progress=progress, infractions=infractions, rng=rng)
  return new_state, events

