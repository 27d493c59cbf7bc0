"""The privileged expert: a rule-based autopilot that sees the whole world state.

From any state (so its labels stay valid while a learner drives, DAgger) it:

  1. projects the rear axle on the route: s0 m;
  2. steers by pure pursuit on the route: aim point at s0 + l_d,
     l_d = max(lookahead_m, lookahead_s v); with the aim at (x_a, y_a) in the
     ego frame, the arc through it has curvature kappa = 2 y_a / (x_a^2 + y_a^2)
     and steer = atan(L kappa) / delta_max;
  3. caps the speed by the route ahead: v <= min_i sqrt(v_i^2 + 2 b (s_i - s)),
     v_i = min(lane limit (curvature-limited), cruise, junction speed in
     junctions) over the next route points, b = comfort_decel;
  4. stops for red lights, and for yellow ones when v^2 / (2 d) <= max_decel_yellow,
     d the distance from its front bumper to the stop line;
  5. forecasts, as TransFuser's expert does: its own no-brake motion along the
     route at v_f = max(v, forecast_min_speed) and every actor but its direct
     followers (behind it, in line, same heading) and actors already touching
     it, for forecast_steps x forecast_dt s (vehicles along their lanes at
     constant speed, pedestrians at constant velocity); the first forecast time
     at which the grown ego box overlaps an actor gives a conflict distance d_c,
     and the ego plans to stop stop_margin_m before the last safe forecast
     point: v <= sqrt(2 b max(d_c - stop_margin_m, 0));
  6. tracks the resulting desired speed: a = speed_gain (v_des - v), limited
     so that it stops before the nearest hazard, turned into throttle / brake
     by inverting the longitudinal model.

Its planned waypoints (the imitation label) are the route positions reached
after 0.5, 1.0, 1.5, 2.0 s by integrating the same speed plan forward, in the
ego frame (x forward, y left, origin at the rear axle).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import dynamics, geometry, lights as lights_lib, routes as routes_lib, traffic
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import Town
from mfjax.sim.world import WorldState

SPEED_WINDOW = 48  # dense route points (m) over which speed limits are anticipated


@flax.struct.dataclass
class ExpertOutput:
  """The expert's decision at one state."""

  action: jax.Array  # [3] steer [-1, 1], throttle [0, 1], brake [0, 1]
  waypoints: jax.Array  # [T, 2] m, ego frame, waypoint_dt apart
  desired_speed: jax.Array  # [] m/s
  hazard_m: jax.Array  # [] m, rear-axle distance to the nearest planned stop (inf if none)
  light_stop: jax.Array  # [] bool, stopping for a light
  actor_stop: jax.Array  # [] bool, stopping for a forecast conflict


def _forecast_lane_pose(towns: Town, k, lane, route, s):
  """Pose of vehicles on lane -> route[0] -> route[1] at arc lengths s [N, F] past their lane start."""
  l0 = towns.lanes.length[k, lane][:, None]
  l1 = towns.lanes.length[k, route[:, 0]][:, None]
  on0, on1 = s < l0, s < l0 + l1
  which = jnp.where(on0, lane[:, None], jnp.where(on1, route[:, :1], route[:, 1:]))
  local_s = jnp.where(on0, s, jnp.where(on1, s - l0, s - l0 - l1))
  return traffic.lane_pose(towns, k, which, local_s)


def speed_cap(s_points, v_points, s, decel):
  """max speed at arc length s [...] that can still slow to v_points [W] at s_points [W] (ahead of s)."""
  ahead = s_points[None] >= s[..., None] - 0.5
  cap = jnp.sqrt(v_points[None] ** 2 + 2.0 * decel * jnp.maximum(s_points[None] - s[..., None], 0.0))
  return jnp.min(jnp.where(ahead, cap, jnp.inf), axis=-1)


def expert_plan(towns: Town, state: WorldState, config: WorldConfig) -> ExpertOutput:
  """The expert's control and waypoints for `state` (one env; vmap for batches)."""
  ex, ego_cfg = config.expert, config.ego
  k, r, ego = state.town, state.route, state.ego
  spacing = config.route_spacing_m
  v = ego.speed
  n_points = towns.routes.num_points[k, r]

  # 1. Rear-axle projection on the route.
  i0 = state.progress.index
  s_index = routes_lib.route_arc(towns, k, r, i0, spacing)
  p_index, h_index = routes_lib.route_pose_at(towns, k, r, s_index, spacing)
  along = jnp.sum((ego.position - p_index) * jnp.stack([jnp.cos(h_index), jnp.sin(h_index)]))
  s0 = jnp.clip(s_index + jnp.clip(along, -spacing, spacing), 0.0, towns.routes.length[k, r])

  # 2. Pure pursuit.
  lookahead = jnp.maximum(ex.lookahead_m, ex.lookahead_s * v)
  aim, _ = routes_lib.route_pose_at(towns, k, r, s0 + lookahead, spacing)
  local = geometry.to_local(aim, ego.position, ego.yaw)
  curvature = 2.0 * local[1] / jnp.maximum(jnp.sum(local**2), 1.0)
  steer = jnp.clip(jnp.arctan(ego_cfg.wheelbase_m * curvature) / config.max_steer_rad, -1.0, 1.0)

  # 3. Speed limits along the route ahead.
  window = jnp.clip(i0 + jnp.arange(SPEED_WINDOW), 0, n_points - 1)
  s_window = routes_lib.route_arc(towns, k, r, window, spacing)
  limit = jnp.minimum(towns.routes.speed_limit[k, r, window], ex.cruise_speed)
  limit = jnp.where(towns.routes.in_junction[k, r, window], jnp.minimum(limit, ex.junction_speed), limit)
  # 4. Lights on the route: stop-line distances from the front bumper.
  front = ego_cfg.rear_axle_to_center_m + 0.5 * ego_cfg.length_m
  stop_s = towns.routes.stop_s[k, r]  # [K]
  light_id = towns.routes.stop_light[k, r]
  light = lights_lib.light_state(towns, k, state.clock, config, light_id)
  d_line = stop_s - (s0 + front)
  # Stop for yellow when the stop fits in max_decel_yellow, or when slow (creeping must never cross on red).
  yellow_stop = (light == lights_lib.YELLOW) & ((v**2 <= 2.0 * ex.max_decel_yellow * jnp.maximum(d_line, 0.0)) | (v < 3.0))
  stopping = (light_id >= 0) & (d_line > -1.0) & ((light == lights_lib.RED) | yellow_stop)
  d_light = jnp.min(jnp.where(stopping, d_line - 0.5, jnp.inf))

  # 5. Forecast conflicts.
  times = jnp.arange(1, ex.forecast_steps + 1) * ex.forecast_dt  # [F]
  v_f = jnp.maximum(v, ex.forecast_min_speed)
  s_future = s0 + v_f * times  # [F] rear-axle arc length
  centers, headings = routes_lib.route_pose_at(towns, k, r, s_future + ego_cfg.rear_axle_to_center_m, spacing)
  ego_half = dynamics.ego_half_extent(config) + ex.forecast_margin_m
  now_center = ego.box_center(config)
  veh = state.vehicles
  veh_future_s = veh.s[:, None] + veh.speed[:, None] * times[None]  # [N, F]
  veh_xy, veh_yaw = _forecast_lane_pose(towns, k, veh.lane, veh.route, veh_future_s)
  ped = state.pedestrians
  ped_xy = ped.position[:, None] + ped.velocity[:, None] * times[None, :, None]  # [M, F, 2]
  ped_half = jnp.full(2, 0.5 * config.traffic.pedestrian_size_m)

  def conflicts(xy, yaw, half, valid, now_xy, now_yaw, now_half):
    # Every actor except direct followers (behind, same heading, in line) and those already touching.
    rel = geometry.to_local(now_xy, ego.position, ego.yaw)
    follower = (rel[:, 0] < 0.0) & (jnp.abs(rel[:, 1]) < 1.5) & (jnp.cos(now_yaw - ego.yaw) > 0.85)
    ahead = ~follower
    touching = geometry.boxes_overlap(now_center, ego.yaw, dynamics.ego_half_extent(config), now_xy, now_yaw, now_half)
    hit = geometry.boxes_overlap(centers[None], headings[None], ego_half, xy, yaw, half)  # [J, F]
    return hit & (valid & ahead & ~touching)[:, None]

  hit_v = conflicts(veh_xy, veh_yaw, veh.half_extent[:, None], veh.valid, veh.position, veh.yaw, veh.half_extent)
  hit_p = conflicts(ped_xy, ped.yaw[:, None], ped_half, ped.valid, ped.position, ped.yaw, ped_half[None])
  any_hit = jnp.any(hit_v, axis=0) | jnp.any(hit_p, axis=0)  # [F]
  first = jnp.argmax(any_hit)
  # Last safe forecast point: the sample before the first conflict (s0 + 0 for the first).
  safe_s = jnp.where(first > 0, s_future[jnp.maximum(first - 1, 0)], s0) - s0
  d_actor = jnp.where(jnp.any(any_hit), safe_s - ex.stop_margin_m, jnp.inf)

  # 6. Desired speed and control.
  d_hazard = jnp.minimum(d_light, d_actor)
  b = ex.comfort_decel

  def desired(s):
    cap_route = speed_cap(s_window, limit, s, b)
    cap_hazard = jnp.sqrt(2.0 * b * jnp.maximum(d_hazard - (s - s0), 0.0))
    return jnp.minimum(jnp.minimum(cap_route, cap_hazard), ex.cruise_speed)

  v_des = desired(s0[None])[0]
  accel = jnp.clip(ex.speed_gain * (v_des - v), -ego_cfg.brake_decel, ex.accel)
  required = -(v**2) / (2.0 * jnp.maximum(d_hazard, 0.1))  # stop before the hazard
  accel = jnp.where(jnp.isfinite(d_hazard) & (v_des < v), jnp.minimum(accel, required), accel)
  throttle, brake = dynamics.controls_for_acceleration(v, accel, config)
  hold = (v_des < 0.3) & (v < 0.5)
  throttle = jnp.where(hold, 0.0, throttle)
  brake = jnp.where(hold, 1.0, brake)
  action = jnp.stack([steer, throttle, brake])

  # Waypoints: integrate the speed plan (dt steps) and read route positions.
  steps_per_wp = int(round(ex.waypoint_dt / config.dt))

  def plan_step(carry, _):
    s, speed = carry
    target = desired(s[None])[0]
    a = jnp.clip(ex.speed_gain * (target - speed), -b * 1.5, ex.accel)
    new_speed = jnp.maximum(speed + a * config.dt, 0.0)
    s = s + 0.5 * (speed + new_speed) * config.dt
    return (s, new_speed), s

  _, s_plan = jax.lax.scan(plan_step, (s0, v), None, length=steps_per_wp * ex.waypoint_count)
  s_wp = s_plan[steps_per_wp - 1 :: steps_per_wp]  # [T]
  wp_world, _ = routes_lib.route_pose_at(towns, k, r, s_wp, spacing)
  waypoints = geometry.to_local(wp_world, ego.position, ego.yaw)
  return ExpertOutput(action=action, waypoints=waypoints, desired_speed=v_des, hazard_m=d_hazard,
                      light_stop=jnp.isfinite(d_light) & (d_light <= d_actor), actor_stop=jnp.isfinite(d_actor))
