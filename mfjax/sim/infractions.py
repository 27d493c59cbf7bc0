"""Per-step infraction checks, as the CARLA leaderboard 1.0 defines them (REFERENCE.md).

  * Collisions: the ego's oriented box overlaps a vehicle's, a pedestrian's
    or a static obstacle's box (separating-axis test). A collision with an
    actor is registered when the boxes overlap and the last registered
    collision with that actor is at least `collision_repeat_s` old (the
    leaderboard's repeat rule); static layout counts as one actor.
  * Red light: the ego's tail point, p_tail = c - 0.8 (l / 2) u (c box
    centre, u heading; the leaderboard tests a segment at the car's tail),
    crosses a stop line while its light is red: its signed distance along
    the light's driving direction goes from < 0 to >= 0 within the line's
    half width (+ 0.25 m).
  * Outside route lanes: the step's driven distance counts as outside when
    the rear axle's lateral offset from the route leaves the route lanes'
    band (same-direction neighbour lanes are inside; opposite lanes and
    off-road are outside).
  * Route deviation: farther than `deviation_m` from the route ends it.
  * Blocked: `blocked_s` s below `blocked_speed` end it.
  * Timeout: time > timeout_s_per_m * length + timeout_base_s ends it.
  * Route completion RC = 100 s_progress / length, set to 100 when above
    `completion_snap` and within `completion_snap_m` of the end; reaching it
    ends the route.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import geometry, lights as lights_lib
from mfjax.sim.config import WorldConfig
from mfjax.sim.town import Town

NEAR_STATIC = 16  # static boxes checked per step (the nearest by centre distance minus radius)
NEVER = -1e9  # s, "no collision registered yet"

RUNNING, COMPLETED, DEVIATED, BLOCKED, TIMED_OUT = 0, 1, 2, 3, 4


@flax.struct.dataclass
class InfractionState:
  """Bookkeeping for the repeat rule and the accumulated counts of one route."""

  last_vehicle_hit: jax.Array  # [N] s, time of the last registered collision per vehicle
  last_pedestrian_hit: jax.Array  # [M] s
  last_static_hit: jax.Array  # [] s
  stopped_s: jax.Array  # [] s continuously below blocked_speed
  driven_m: jax.Array  # [] m driven so far
  outside_m: jax.Array  # [] m driven outside the route lanes
  collisions_vehicle: jax.Array  # [] int32 registered so far
  collisions_pedestrian: jax.Array  # [] int32
  collisions_static: jax.Array  # [] int32
  red_lights: jax.Array  # [] int32
  status: jax.Array  # [] int32: RUNNING, COMPLETED, DEVIATED, BLOCKED, TIMED_OUT
  end_time: jax.Array  # [] s at which the route ended (0 while running)


def initial_infractions(num_vehicles: int, num_pedestrians: int) -> InfractionState:
  zero, izero = jnp.zeros(()), jnp.zeros((), jnp.int32)
  return InfractionState(
      last_vehicle_hit=jnp.full(num_vehicles, NEVER), last_pedestrian_hit=jnp.full(num_pedestrians, NEVER),
      last_static_hit=jnp.asarray(NEVER), stopped_s=zero, driven_m=zero, outside_m=zero,
      collisions_vehicle=izero, collisions_pedestrian=izero, collisions_static=izero, red_lights=izero, status=izero, end_time=zero)


def static_overlaps(towns: Town, k: jax.Array, center: jax.Array, yaw: jax.Array, half: jax.Array) -> jax.Array:
  """Whether a box (center [2], yaw [], half [2]) overlaps any static obstacle of town k: [] bool."""
  statics = towns.statics
  reach = jnp.linalg.norm(statics.center[k] - center[None], axis=-1) - jnp.linalg.norm(statics.half_extent[k], axis=-1)
  reach = jnp.where(statics.valid[k], reach, jnp.inf)
  count = min(NEAR_STATIC, reach.shape[0])
  _, near = jax.lax.top_k(-reach, count)
  hit = geometry.boxes_overlap(center, yaw, half, statics.center[k, near], statics.yaw[k, near], statics.half_extent[k, near])
  return jnp.any(hit & statics.valid[k, near])


def register(overlap: jax.Array, last_hit: jax.Array, time: jax.Array, repeat_s: float):
  """Repeat rule: (registered [same shape] bool, updated last-hit times)."""
  registered = overlap & (time - last_hit >= repeat_s)
  return registered, jnp.where(registered, time, last_hit)


def tail_point(center: jax.Array, yaw: jax.Array, config: WorldConfig) -> jax.Array:
  """[2] m, the point whose stop-line crossing defines red-light running."""
  return center - 0.8 * 0.5 * config.ego.length_m * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])


def crossed_red_light(towns: Town, k: jax.Array, clock: jax.Array, tail_before: jax.Array, tail_after: jax.Array,
                      config: WorldConfig) -> jax.Array:
  """[] bool: the tail point went across the stop line of a red light this step."""
  lights = towns.lights
  direction = jnp.stack([jnp.cos(lights.direction[k]), jnp.sin(lights.direction[k])], -1)  # [G, 2]
  normal = jnp.stack([-direction[:, 1], direction[:, 0]], -1)
  before = jnp.sum((tail_before[None] - lights.position[k]) * direction, -1)  # [G]
  after = jnp.sum((tail_after[None] - lights.position[k]) * direction, -1)
  lateral = jnp.abs(jnp.sum((tail_after[None] - lights.position[k]) * normal, -1))
  red = lights_lib.light_state(towns, k, clock, config) == lights_lib.RED
  crossed = (before < 0) & (after >= 0) & (lateral <= lights.half_width[k] + 0.25)
  return jnp.any(crossed & red & lights.valid[k])


def route_completion(progress_m: jax.Array, length: jax.Array, config: WorldConfig) -> jax.Array:
  """RC in percent, snapped to 100 near the end (leaderboard rule)."""
  fraction = jnp.clip(progress_m / jnp.maximum(length, 1e-6), 0.0, 1.0)
  snap = (fraction > config.infractions.completion_snap) & (length - progress_m < config.infractions.completion_snap_m)
  return jnp.where(snap, 100.0, 100.0 * fraction)


def update_infractions(state: InfractionState, *, time, hit_vehicle, hit_pedestrian, hit_static, red_light, step_m,
                       outside, speed, distance_to_route, completion, route_length, config: WorldConfig):
  """Applies one step's observations; returns (new state, per-step events dict of float32 scalars).

  Args:
    time: [] s after the step. hit_*: overlaps this step ([N], [M], []).
    red_light: [] bool. step_m: [] m driven this step. outside: [] bool.
    speed: [] m/s. distance_to_route: [] m. completion: [] percent.
  """
  inf = config.infractions
  vehicle_events, last_v = register(hit_vehicle, state.last_vehicle_hit, time, inf.collision_repeat_s)
  pedestrian_events, last_p = register(hit_pedestrian, state.last_pedestrian_hit, time, inf.collision_repeat_s)
  static_event, last_s = register(hit_static, state.last_static_hit, time, inf.collision_repeat_s)
  stopped = jnp.where(speed < inf.blocked_speed, state.stopped_s + config.dt, 0.0)
  running = state.status == RUNNING
  status = jnp.where(completion >= 100.0, COMPLETED,
                     jnp.where(distance_to_route > inf.deviation_m, DEVIATED,
                               jnp.where(stopped >= inf.blocked_s, BLOCKED,
                                         jnp.where(time > inf.timeout_s_per_m * route_length + inf.timeout_base_s, TIMED_OUT, RUNNING))))
  status = jnp.where(running, status, state.status).astype(jnp.int32)
  n_vehicle = jnp.sum(vehicle_events).astype(jnp.int32)
  n_pedestrian = jnp.sum(pedestrian_events).astype(jnp.int32)
  n_static = static_event.astype(jnp.int32)
  n_red = red_light.astype(jnp.int32)
  outside_m = jnp.where(outside, step_m, 0.0)
  new = InfractionState(
      last_vehicle_hit=last_v, last_pedestrian_hit=last_p, last_static_hit=last_s, stopped_s=stopped,
      driven_m=state.driven_m + step_m, outside_m=state.outside_m + outside_m,
      collisions_vehicle=state.collisions_vehicle + n_vehicle, collisions_pedestrian=state.collisions_pedestrian + n_pedestrian,
      collisions_static=state.collisions_static + n_static, red_lights=state.red_lights + n_red, status=status,
      end_time=jnp.where(running & (status != RUNNING), time, state.end_time))
  events = {
      "collision_vehicle": n_vehicle.astype(jnp.float32),
      "collision_pedestrian": n_pedestrian.astype(jnp.float32),
      "collision_static": n_static.astype(jnp.float32),
      "red_light": n_red.astype(jnp.float32),
      "outside_lanes_m": outside_m,
      "driven_m": step_m,
      "route_deviation": (running & (status == DEVIATED)).astype(jnp.float32),
      "blocked": (running & (status == BLOCKED)).astype(jnp.float32),
      "timeout": (running & (status == TIMED_OUT)).astype(jnp.float32),
      "completed": (running & (status == COMPLETED)).astype(jnp.float32),
  }
  return new, events
