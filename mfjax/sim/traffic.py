"""NPC vehicles: lane followers with IDM car-following, red-light stops and random turns.

Each vehicle sits on a lane at arc length s (its box centre) and carries its
next two lanes (`route`), drawn at random among successors, so it chooses a
turn before reaching a junction. Per step (dt):

  1. the gap to the nearest obstacle ahead is the minimum of
     * vehicles on its own lane ahead and on its next two lanes (arc length
       along the path minus half lengths),
     * at a merge (two connectors into one lane), the vehicle nearer the
       merge point that is already on its connector,
     * any vehicle (not oncoming, not behind in a merge), the ego, or a
       pedestrian inside the corridor ahead: 0 < x_rel < 25 m (pedestrians:
       l_i / 2 < x_rel), |y_rel| < (w_i + w_j) / 2 + margin in the vehicle's
       frame,
     * the stop line at the end of its lane when that light is red, or yellow
       with room to stop (distance > v^2 / (2 * 1.5 b)), or while a vehicle
       from another approach (or the ego) is still inside the junction;
  2. IDM (Treiber et al. 2000), with desired speed v0 = factor * limit, the
     limit looking ahead to the next lane: v0 <= sqrt(v_next^2 + 2 b d_end):

        a = a_max [1 - (v / v0)^4 - (s* / gap)^2],
        s* = s0 + v T + v (v - v_leader) / (2 sqrt(a_max b)),

     clipped to [-idm_max_decel, a_max];
  3. v' = max(v + a dt, 0), s' = s + (v + v') dt / 2; past the lane end the
     vehicle moves onto its next lane and draws a new lane for its route.

Vehicles are fixed-size arrays with a validity mask; invalid slots never
move and are ignored by every check.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import geometry, lights as lights_lib
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import Town

CORRIDOR_M = 25.0  # look-ahead of the geometric corridor
LATERAL_MARGIN_M = 0.4


@flax.struct.dataclass
class Vehicles:
  """NPC vehicles of one env (N slots)."""

  lane: jax.Array  # [N] int32 current lane
  s: jax.Array  # [N] m, arc length of the box centre along the lane
  speed: jax.Array  # [N] m/s
  route: jax.Array  # [N, 2] int32, the next two lanes
  length: jax.Array  # [N] m
  width: jax.Array  # [N] m
  speed_factor: jax.Array  # [N] fraction of the speed limit the driver keeps
  valid: jax.Array  # [N] bool
  position: jax.Array  # [N, 2] m, box centre, world frame
  yaw: jax.Array  # [N] rad

  @property
  def half_extent(self) -> jax.Array:
    return 0.5 * jnp.stack([self.length, self.width], -1)  # [N, 2]


def lane_pose(towns: Town, k: jax.Array, lane: jax.Array, s: jax.Array):
  """Position [..., 2] and heading [...] at arc length s on `lane` (any shape) of town k."""
  points = towns.lanes.points[k, lane]  # [..., P, 2]
  cum = towns.lanes.cumlen[k, lane]  # [..., P]
  flat_p = points.reshape(-1, *points.shape[-2:])
  flat_c = cum.reshape(-1, cum.shape[-1])
  xy, heading = jax.vmap(geometry.polyline_point)(flat_p, flat_c, s.reshape(-1))
  return xy.reshape(*s.shape, 2), heading.reshape(s.shape)


def random_successor(towns: Town, k: jax.Array, lane: jax.Array, rng: jax.Array) -> jax.Array:
  """A uniformly drawn successor of each lane [...] (int32)."""
  count = jnp.maximum(towns.lanes.num_successors[k, lane], 1)
  pick = jnp.floor(jax.random.uniform(rng, lane.shape) * count).astype(jnp.int32)
  return towns.lanes.successors[k, lane, jnp.minimum(pick, count - 1)]


def spawn_vehicles(towns: Town, k: jax.Array, rng: jax.Array, keep_clear: jax.Array, config: WorldConfig) -> Vehicles:
  """Random spawn points of town k, none within `spawn_clearance_m` of `keep_clear` [2] m."""
  n = config.traffic.num_vehicles
  rng_pick, rng_route1, rng_route2, rng_size, rng_factor, rng_speed = jax.random.split(rng, 6)
  lanes, s = towns.spawns.lane[k], towns.spawns.s[k]  # [Q]
  xy, _ = lane_pose(towns, k, lanes, s)
  far = jnp.linalg.norm(xy - keep_clear[None], axis=-1) > config.traffic.spawn_clearance_m
  score = jnp.where(towns.spawns.valid[k] & far, jax.random.uniform(rng_pick, s.shape), -1.0)
  if score.shape[0] < n:
    score = jnp.pad(score, (0, n - score.shape[0]), constant_values=-1.0)
    lanes = jnp.pad(lanes, (0, n - lanes.shape[0]))
    s = jnp.pad(s, (0, n - s.shape[0]))
  best, pick = jax.lax.top_k(score, n)
  valid = best >= 0.0
  lane, s0 = lanes[pick], s[pick]
  first = random_successor(towns, k, lane, rng_route1)
  second = random_successor(towns, k, first, rng_route2)
  size = jax.random.uniform(rng_size, (n, 2))
  length = 4.2 + 1.0 * size[:, 0]
  width = 1.8 + 0.3 * size[:, 1]
  lo, hi = config.traffic.speed_factor_range
  factor = jax.random.uniform(rng_factor, (n,), minval=lo, maxval=hi)
  speed = jnp.where(valid, jax.random.uniform(rng_speed, (n,), maxval=4.0), 0.0)
  position, yaw = lane_pose(towns, k, lane, s0)
  return Vehicles(lane=lane, s=s0, speed=speed, route=jnp.stack([first, second], -1), length=length, width=width,
                  speed_factor=factor, valid=valid, position=position, yaw=yaw)


def corridor_gap(origin, yaw, half_length, half_width, other_xy, other_half_length, other_half_width, other_valid,
                 beyond_bumper: bool = False):
  """Bumper gap to objects inside the corridor ahead of each vehicle, +inf elsewhere.

  Args:
    origin: [N, 2] m, yaw: [N], half_length / half_width: [N].
    other_*: [J, ...] the objects; other_valid [J] bool.

    beyond_bumper: only objects whose centre is past the front bumper
      (x_rel > half_length) count; used for pedestrians, so one standing beside
      a car's nose does not stop it (and cannot then wait for it forever).

  Returns:
    [N, J] m, x_rel - half lengths for objects with 0 < x_rel < CORRIDOR_M and
    |y_rel| < half widths + margin.
  """
  rel = jax.vmap(lambda o, y: geometry.to_local(other_xy, o, y))(origin, yaw)  # [N, J, 2]
  nearest = half_length[:, None] if beyond_bumper else 0.0
  inside = (rel[..., 0] > nearest) & (rel[..., 0] < CORRIDOR_M)
  inside &= jnp.abs(rel[..., 1]) < half_width[:, None] + other_half_width[None] + LATERAL_MARGIN_M
  gap = rel[..., 0] - half_length[:, None] - other_half_length[None]
  return jnp.where(inside & other_valid[None], gap, jnp.inf)


def step_vehicles(vehicles: Vehicles, towns: Town, k: jax.Array, clock: jax.Array, obstacles: dict, ego_lane: jax.Array,
                  rng: jax.Array, config: WorldConfig) -> Vehicles:
  """Advances the NPC vehicles one step.

  Args:
    vehicles: the N vehicles. towns, k: stacked towns and this env's town.
    clock: [] s, light clock (time + offset).
    obstacles: extra objects vehicles yield to, each a dict with `position`
      [J, 2], `half_length` [J], `half_width` [J], `speed` [J], `valid` [J]
      and optionally `beyond_bumper` (see `corridor_gap`): the ego and the
      pedestrians.
    ego_lane: [] int32 lane the ego drives on (-1 when off its route), for junction occupancy.
    rng: key for route choices.
  """
  v = vehicles
  tr, dt = config.traffic, config.dt
  n = v.lane.shape[0]
  lane_len = towns.lanes.length[k, v.lane]  # [N]
  next_len = towns.lanes.length[k, v.route[:, 0]]
  eye = jnp.eye(n, dtype=bool)
  pair_valid = v.valid[:, None] & v.valid[None, :] & ~eye

  # 1a. Vehicles ahead along the path (own lane, next two lanes).
  ds = jnp.where(v.lane[None, :] == v.lane[:, None], v.s[None, :] - v.s[:, None], jnp.inf)
  ds = jnp.where(ds > 0, ds, jnp.inf)
  ds = jnp.minimum(ds, jnp.where(v.lane[None, :] == v.route[:, :1], (lane_len - v.s)[:, None] + v.s[None, :], jnp.inf))
  ds = jnp.minimum(ds, jnp.where(v.lane[None, :] == v.route[:, 1:], (lane_len - v.s + next_len)[:, None] + v.s[None, :], jnp.inf))
  gap_path = jnp.where(pair_valid, ds - 0.5 * (v.length[:, None] + v.length[None, :]), jnp.inf)  # [N, N]
  # 1b. Merges: vehicles whose paths join the same road lane through different connectors go in
  # the order of their distance D to it; j already on its connector and nearer leads i.
  lanes = towns.lanes
  on_connector = lanes.is_junction[k, v.lane]
  merge_lane = jnp.where(on_connector, v.route[:, 0], v.route[:, 1])
  via = jnp.where(on_connector, v.lane, v.route[:, 0])
  to_merge = jnp.where(on_connector, lane_len - v.s, lane_len - v.s + next_len)
  merging = pair_valid & (merge_lane[None, :] == merge_lane[:, None]) & (via[None, :] != via[:, None])
  merge_leader = merging & on_connector[None, :] & (to_merge[None, :] < to_merge[:, None])
  gap_merge = jnp.where(merge_leader, to_merge[:, None] - to_merge[None, :] - 0.5 * (v.length[:, None] + v.length[None, :]), jnp.inf)
  merge_follower = merging & (to_merge[None, :] > to_merge[:, None])
  # 1c. The corridor ahead: other vehicles that are not oncoming and not behind in a merge.
  hl, hw = 0.5 * v.length, 0.5 * v.width
  gap_corr = corridor_gap(v.position, v.yaw, hl, hw, v.position, hl, hw, v.valid)
  not_oncoming = jnp.cos(v.yaw[None, :] - v.yaw[:, None]) > -0.5
  gap_vehicles = jnp.minimum(gap_path, jnp.where(pair_valid & not_oncoming & ~merge_follower, gap_corr, jnp.inf))
  gap_vehicles = jnp.minimum(gap_vehicles, gap_merge)
  gaps = [gap_vehicles]
  speeds = [jnp.broadcast_to(v.speed[None, :], (n, n))]
  for obstacle in obstacles.values():
    gaps.append(corridor_gap(v.position, v.yaw, hl, hw, obstacle["position"], obstacle["half_length"],
                             obstacle["half_width"], obstacle["valid"], obstacle.get("beyond_bumper", False)))
    speeds.append(jnp.broadcast_to(obstacle["speed"][None, :], gaps[-1].shape))
  # 1d. The stop line at the end of the lane.
  light = towns.lanes.light[k, v.lane]
  state = lights_lib.light_state(towns, k, clock, config, light)
  to_line = lane_len - v.s - hl - 0.5
  can_stop = to_line > v.speed**2 / (2.0 * 1.5 * tr.idm_comfort_decel)
  # A junction is occupied while a vehicle from another approach (or the ego) is on one of its connectors.
  node, approach = lanes.node[k, v.lane], lanes.approach[k, v.lane]
  on_connector = lanes.is_junction[k, v.lane] & v.valid
  other = on_connector[None, :] & (node[None, :] == node[:, None]) & (approach[None, :] != approach[:, None])
  safe_ego = jnp.maximum(ego_lane, 0)
  ego_inside = (ego_lane >= 0) & lanes.is_junction[k, safe_ego]
  ego_other = ego_inside & (lanes.node[k, safe_ego] == node) & (lanes.approach[k, safe_ego] != approach)
  occupied = (jnp.any(other, axis=1) | ego_other) & ~lanes.is_junction[k, v.lane]
  can_brake = to_line > v.speed**2 / (2.0 * 0.8 * tr.idm_max_decel)
  stop = (state == lights_lib.RED) | ((state == lights_lib.YELLOW) & can_stop) | (occupied & can_brake)
  gaps.append(jnp.where(stop & (light >= 0), to_line, jnp.inf)[:, None])
  speeds.append(jnp.zeros((n, 1)))
  all_gaps = jnp.concatenate(gaps, axis=1)  # [N, C]
  all_speeds = jnp.concatenate(speeds, axis=1)
  leader = jnp.argmin(all_gaps, axis=1)
  gap = jnp.take_along_axis(all_gaps, leader[:, None], 1)[:, 0]
  leader_speed = jnp.take_along_axis(all_speeds, leader[:, None], 1)[:, 0]

  # 2. IDM.
  limit = towns.lanes.speed_limit[k, v.lane]
  next_limit = towns.lanes.speed_limit[k, v.route[:, 0]]
  v0 = v.speed_factor * jnp.minimum(limit, jnp.sqrt(next_limit**2 + 2.0 * tr.idm_comfort_decel * jnp.maximum(lane_len - v.s, 0.0)))
  v0 = jnp.maximum(v0, 1.0)
  s_star = tr.idm_min_gap_m + v.speed * tr.idm_time_headway_s + v.speed * (v.speed - leader_speed) / (
      2.0 * jnp.sqrt(tr.idm_max_accel * tr.idm_comfort_decel))
  s_star = jnp.maximum(s_star, tr.idm_min_gap_m)
  interaction = jnp.where(jnp.isfinite(gap), (s_star / jnp.maximum(gap, 0.05)) ** 2, 0.0)
  accel = tr.idm_max_accel * (1.0 - (v.speed / v0) ** 4 - interaction)
  accel = jnp.clip(accel, -tr.idm_max_decel, tr.idm_max_accel)

  # 3. Integrate, move across lane ends.
  speed = jnp.where(v.valid, jnp.maximum(v.speed + accel * dt, 0.0), 0.0)
  s = v.s + 0.5 * (v.speed + speed) * dt
  over = s >= lane_len
  new_route_lane = random_successor(towns, k, v.route[:, 1], rng)
  lane = jnp.where(over, v.route[:, 0], v.lane)
  route = jnp.where(over[:, None], jnp.stack([v.route[:, 1], new_route_lane], -1), v.route)
  s = jnp.where(over, jnp.minimum(s - lane_len, next_len), s)
  position, yaw = lane_pose(towns, k, lane, s)
  return v.replace(lane=lane, s=s, speed=speed, route=route, position=position, yaw=yaw)
