"""Per-step infraction checks, as the CARLA leaderboard 1.0 detects them.

Each rule follows one criterion of scenario_runner, branch leaderboard-1.0,
`srunner/scenariomanager/scenarioatomics/atomic_criteria.py`, and is
evaluated after every step at the ego's box centre c (CARLA's actor
location), u its heading, l its length:

  * Collisions (`CollisionTest`, `collisions.py`): the ego's oriented box
    overlaps a vehicle's or a pedestrian's box, or the ego was stopped by a
    static obstacle; the repeat rule (last actor id for 5 s, 3 m / 5 m
    remembered locations) decides which contacts register.
  * Red light (`RunningRedLightTest`): the tail segment from
    c - 0.8 (l / 2) u to c - (l / 2 + 1 m) u intersects a stop line
    (its centre +- 0.4 lane widths across the lane) of a light that is red
    (not yellow), within 15 m of c, whose lane direction has a positive dot
    product with u; the light last registered is not counted again.
  * Outside route lanes (`OutsideRouteLanesTest`, `outside_lanes.py`): route
    metres passed while outside the driving lanes or in a wrong lane.
  * Route deviation (`InRouteTest`): the closest of the 6 dense route points
    from the current one on (point distance from c, ties to the later one);
    the route ends when that distance is >= `deviation_m` (30 m), or when the
    route metres passed while not in the "safe" band (the last distance
    below 30 m was >= deviation_m / 2 = 15 m) exceed 30 % of the route.
  * Blocked (`ActorSpeedAboveThresholdTest`): `blocked_s` s below
    `blocked_speed` end the route.
  * Timeout: time > timeout_s_per_m * length + timeout_base_s ends it.
  * Route completion RC = 100 s_progress / length, set to 100 when above
    `completion_snap` and within `completion_snap_m` of the end; reaching it
    ends the route.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import collisions as collisions_lib, lights as lights_lib, outside_lanes as lanes_lib
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import Town

RUNNING, COMPLETED, DEVIATED, BLOCKED, TIMED_OUT = 0, 1, 2, 3, 4

RED_LIGHT_DISTANCE_M = 15.0  # RunningRedLightTest.DISTANCE_LIGHT: lights farther than this from c are skipped
STOP_LINE_HALF_LANES = 0.4  # the stop line spans +- this many lane widths around the lane centre
TAIL_CLOSE_HALF_LENGTHS = 0.8  # the tail segment starts this many half-lengths behind c ...
TAIL_FAR_EXTRA_M = 1.0  # ... and ends one half-length plus this behind c
IN_ROUTE_WINDOW = 5  # InRouteTest.WINDOWS_SIZE: points checked after the current one
MAX_ROUTE_PERCENTAGE = 30.0  # InRouteTest: % of the route passed off the safe band that ends it


@flax.struct.dataclass
class InRouteState:
  """`InRouteTest`'s state: the closest route point so far and the metres passed off the safe band."""

  index: jax.Array  # [] int32 dense route point
  distance: jax.Array  # [] m from the box centre to that point
  off_route_m: jax.Array  # [] m of route passed while not in the safe band
  in_safe_route: jax.Array  # [] bool, the last distance below deviation_m was below deviation_m / 2


@flax.struct.dataclass
class InfractionState:
  """The leaderboard criteria's state and the accumulated counts of one route."""

  collision_memory: collisions_lib.CollisionMemory
  lanes: lanes_lib.OutsideLanesState
  in_route: InRouteState
  last_red_light: jax.Array  # [] int32 light index last registered (-1 none)
  stopped_s: jax.Array  # [] s continuously below blocked_speed
  driven_m: jax.Array  # [] m driven so far (odometer, for reporting only)
  collisions_vehicle: jax.Array  # [] int32 registered so far
  collisions_pedestrian: jax.Array  # [] int32
  collisions_static: jax.Array  # [] int32 (layout)
  red_lights: jax.Array  # [] int32
  status: jax.Array  # [] int32: RUNNING, COMPLETED, DEVIATED, BLOCKED, TIMED_OUT
  end_time: jax.Array  # [] s at which the route ended (0 while running)

  @property
  def outside_pct(self) -> jax.Array:
    """[...] % of the route passed outside the lanes or in a wrong lane (`OutsideRouteLanesTest`)."""
    return lanes_lib.outside_pct(self.lanes.wrong_m, self.lanes.passed_m)


def initial_infractions(start_lane: lanes_lib.NearestLane, start_distance: jax.Array) -> InfractionState:
  """The state at a route's start: `start_lane` nearest to the ego's box centre, `start_distance` [] m to route point 0."""
  zero, izero = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
  in_route = InRouteState(index=izero, distance=jnp.asarray(start_distance, jnp.float32), off_route_m=zero,
                          in_safe_route=jnp.ones((), bool))
  return InfractionState(
      collision_memory=collisions_lib.initial_memory(), lanes=lanes_lib.initial_outside_lanes(start_lane),
      in_route=in_route, last_red_light=jnp.asarray(-1, jnp.int32), stopped_s=zero, driven_m=zero,
      collisions_vehicle=izero, collisions_pedestrian=izero, collisions_static=izero, red_lights=izero, status=izero,
      end_time=zero)


def tail_segment(center: jax.Array, yaw: jax.Array, config: WorldConfig) -> tuple[jax.Array, jax.Array]:
  """([2], [2]) m: the close and far ends of the segment whose stop-line crossing is red-light running."""
  half_length = 0.5 * config.ego.length_m
  forward = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
  return (center - TAIL_CLOSE_HALF_LENGTHS * half_length * forward,
          center - (half_length + TAIL_FAR_EXTRA_M) * forward)


def red_lights_crossed(towns: Town, k: jax.Array, clock: jax.Array, center: jax.Array, yaw: jax.Array,
                       config: WorldConfig) -> jax.Array:
  """[G] bool: the tail segment intersects the stop line of each light that is red and affects the ego.

  A light's stop line is centred at its `position`, across its `direction`,
  +- 0.4 lane widths long. Touching counts (a closed-segment intersection).
  """
  lights = towns.lights
  close, far = tail_segment(center, yaw, config)
  direction = jnp.stack([jnp.cos(lights.direction[k]), jnp.sin(lights.direction[k])], -1)  # [G, 2]
  normal = jnp.stack([-direction[:, 1], direction[:, 0]], -1)
  along_close = jnp.sum((close[None] - lights.position[k]) * direction, -1)  # [G] m
  along_far = jnp.sum((far[None] - lights.position[k]) * direction, -1)
  straddles = (jnp.minimum(along_close, along_far) <= 0) & (jnp.maximum(along_close, along_far) >= 0)
  t = along_close / jnp.where(along_close == along_far, 1.0, along_close - along_far)  # where the segment meets the line
  crossing = close[None] + t[:, None] * (far - close)[None]
  lateral = jnp.abs(jnp.sum((crossing - lights.position[k]) * normal, -1))
  on_line = straddles & (along_close != along_far) & (lateral <= STOP_LINE_HALF_LANES * config.lane_width_m)
  forward = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
  same_way = jnp.sum(direction * forward[None], -1) > 0
  near = jnp.linalg.norm(lights.position[k] - center[None], axis=-1) <= RED_LIGHT_DISTANCE_M
  red = lights_lib.light_state(towns, k, clock, config) == lights_lib.RED
  return on_line & same_way & near & red & lights.valid[k]


def register_red_lights(crossed: jax.Array, last_red_light: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(count [] int32, new last light [] int32): crossings of lights other than the last registered one."""
  new = crossed & (jnp.arange(crossed.shape[0]) != last_red_light)
  last = jnp.where(jnp.any(new), crossed.shape[0] - 1 - jnp.argmax(new[::-1]), last_red_light)
  return jnp.sum(new).astype(jnp.int32), last.astype(jnp.int32)


def update_in_route(state: InRouteState, towns: Town, k: jax.Array, r: jax.Array, center: jax.Array,
                    route_length: jax.Array, config: WorldConfig) -> tuple[InRouteState, jax.Array]:
  """One step of `InRouteTest`; returns (state, deviated [] bool).

  `route_length` [] m is the counted length (the 30 % share is of it); the
  arc length of point i is min(i route_spacing_m, length).
  """
  n = towns.routes.num_points[k, r]
  window = jnp.clip(state.index + jnp.arange(IN_ROUTE_WINDOW + 1), 0, n - 1)  # [6]
  distance = jnp.linalg.norm(towns.routes.points[k, r, window] - center[None], axis=-1)
  last = IN_ROUTE_WINDOW - jnp.argmin(distance[::-1])  # ties go to the later point
  closest, shortest = window[last], distance[last]
  max_m = config.infractions.deviation_m
  off_route = shortest >= max_m
  in_safe = jnp.where(off_route, state.in_safe_route, shortest < 0.5 * max_m)
  spacing = config.route_spacing_m
  gained = jnp.minimum(closest * spacing, route_length) - jnp.minimum(state.index * spacing, route_length)
  add = (closest != state.index) & ~in_safe
  off_route_m = state.off_route_m + jnp.where(add, gained, 0.0)
  off_route = off_route | (add & (100.0 * off_route_m / jnp.maximum(route_length, 1e-6) > MAX_ROUTE_PERCENTAGE))
  new = InRouteState(index=closest.astype(jnp.int32), distance=shortest, off_route_m=off_route_m, in_safe_route=in_safe)
  return new, off_route


def route_completion(progress_m: jax.Array, length: jax.Array, config: WorldConfig) -> jax.Array:
  """RC in percent, snapped to 100 when above 99 % and within 10 m of the end (`RouteCompletionTest`)."""
  fraction = jnp.clip(progress_m / jnp.maximum(length, 1e-6), 0.0, 1.0)
  snap = (fraction > config.infractions.completion_snap) & (length - progress_m < config.infractions.completion_snap_m)
  return jnp.where(snap, 100.0, 100.0 * fraction)


def update_infractions(state: InfractionState, towns: Town, k: jax.Array, r: jax.Array, *, time, clock, center, yaw,
                       hit_vehicle, hit_pedestrian, hit_static, step_m, speed, completion, route_length,
                       config: WorldConfig):
  """Applies one step's observations; returns (new state, per-step events dict of float32 scalars).

  Args:
    towns, k, r: the stacked towns, the town and route index.
    time: [] s after the step. clock: [] s, the lights' clock after the step.
    center: [2] m, world frame, the ego's box centre after the step. yaw: [] rad.
    hit_*: contacts this step ([N], [M], [] bool). step_m: [] m driven.
    speed: [] m/s. completion: [] percent.
    route_length: [] m, the counted length.
  """
  inf = config.infractions
  running = state.status == RUNNING
  memory, counts = collisions_lib.register_collisions(
      state.collision_memory, time=time, location=center, hit_vehicle=hit_vehicle & running,
      hit_pedestrian=hit_pedestrian & running, hit_layout=hit_static & running)
  n_red, last_red = register_red_lights(red_lights_crossed(towns, k, clock, center, yaw, config) & running,
                                        state.last_red_light)
  lanes, lane_events = lanes_lib.update_outside_lanes(state.lanes, towns, k, r, center, yaw, config.lane_width_m, running)
  in_route, deviated = update_in_route(state.in_route, towns, k, r, center, route_length, config)
  in_route = jax.tree.map(lambda new, old: jnp.where(running, new, old), in_route, state.in_route)
  stopped = jnp.where(speed < inf.blocked_speed, state.stopped_s + config.dt, 0.0)
  status = jnp.where(completion >= 100.0, COMPLETED,
                     jnp.where(deviated, DEVIATED,
                               jnp.where(stopped >= inf.blocked_s, BLOCKED,
                                         jnp.where(time > inf.timeout_s_per_m * route_length + inf.timeout_base_s, TIMED_OUT, RUNNING))))
  status = jnp.where(running, status, state.status).astype(jnp.int32)
  step_m = jnp.where(running, step_m, 0.0)
  new = InfractionState(
      collision_memory=memory, lanes=lanes, in_route=in_route, last_red_light=last_red, stopped_s=stopped,
      driven_m=state.driven_m + step_m,
      collisions_vehicle=state.collisions_vehicle + counts["vehicle"],
      collisions_pedestrian=state.collisions_pedestrian + counts["pedestrian"],
      collisions_static=state.collisions_static + counts["layout"], red_lights=state.red_lights + n_red, status=status,
      end_time=jnp.where(running & (status != RUNNING), time, state.end_time))
  events = {
      "collision_vehicle": counts["vehicle"].astype(jnp.float32),
      "collision_pedestrian": counts["pedestrian"].astype(jnp.float32),
      "collision_static": counts["layout"].astype(jnp.float32),
      "red_light": n_red.astype(jnp.float32),
      "outside_lanes_m": lane_events["wrong_m"],
      "route_passed_m": lane_events["passed_m"],
      "driven_m": step_m,
      "route_deviation": (running & (status == DEVIATED)).astype(jnp.float32),
      "blocked": (running & (status == BLOCKED)).astype(jnp.float32),
      "timeout": (running & (status == TIMED_OUT)).astype(jnp.float32),
      "completed": (running & (status == COMPLETED)).astype(jnp.float32),
  }
  return new, events
