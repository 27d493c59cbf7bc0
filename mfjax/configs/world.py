"""`WorldConfig`: every size, constant and rate of the driving world (`mfjax.sim`), as data.

It is the `world` section of the run config (`Config.world`), so a dotted
override reaches every field (`world.traffic.num_vehicles=32`,
`world.expert.cruise_speed=6.0`); `get_config(..., world='tiny')` (the
`--world NAME` flag of every command) swaps in a whole preset. This module
imports nothing but the standard library and `mfjax.exceptions`, so
configs stay cheap to import.

Presets (`WORLD_PRESETS`):
  * `paper`: 8 towns of 5 x 5 junctions (about 420 m square), 64 vehicles and
    32 pedestrians per town (dense traffic), routes up to 2 km;
  * `cpu`: 8 smaller towns (4 x 4 junctions), 32 vehicles, 16 pedestrians;
  * `tiny`: 2 towns of 3 x 3 junctions, 6 vehicles, 4 pedestrians, for tests.

The last `num_eval_towns` towns of a preset are held out for evaluation; the
others are the training towns. A `WorldConfig` is frozen and hashable, so it
can be a static argument of `jax.jit` and a cache key of the town builder.

Units: metres, seconds, radians in code; fields ending in `_deg` are degrees.
"""

from __future__ import annotations

import dataclasses
import math

from mfjax.exceptions import WorldConfigError


def _check(condition: bool, message: str) -> None:
  if not condition:
    raise WorldConfigError(message)


@dataclasses.dataclass(frozen=True)
class EgoConfig:
  """The ego car: a kinematic bicycle (see `dynamics.py`), CARLA-Lincoln-sized."""

  wheelbase_m: float = 2.85  # rear axle to front axle
  max_steer_deg: float = 35.0  # front-wheel angle at |steer| = 1
  length_m: float = 4.9  # bounding box
  width_m: float = 2.1
  rear_axle_to_center_m: float = 1.4  # box centre lies this far ahead of the rear axle
  throttle_accel: float = 6.0  # m/s^2 at throttle 1, before drag
  brake_decel: float = 8.0  # m/s^2 at brake 1
  drag: float = 0.25  # 1/s, linear drag: top speed = throttle_accel / drag = 24 m/s

  def validate(self) -> None:
    _check(self.wheelbase_m > 0 and self.length_m > self.wheelbase_m, "ego: need 0 < wheelbase_m < length_m")
    _check(0.0 < self.max_steer_deg < 80.0, f"ego.max_steer_deg must be in (0, 80), got {self.max_steer_deg}")
    _check(self.drag > 0 and self.throttle_accel > 0 and self.brake_decel > 0, "ego: accelerations and drag must be > 0")


@dataclasses.dataclass(frozen=True)
class TrafficConfig:
  """NPC vehicles (IDM on lanes), pedestrians and traffic-light timing."""

  num_vehicles: int = 64  # per env, padded with invalid slots if a town has fewer spawn points
  num_pedestrians: int = 32
  spawn_spacing_m: float = 14.0  # spawn points along road lanes
  spawn_clearance_m: float = 25.0  # no NPC spawns this close to the ego's start
  # IDM (Treiber 2000): a = a_max [1 - (v/v0)^4 - (s*/gap)^2], s* = s0 + v T + v dv / (2 sqrt(a_max b)).
  idm_max_accel: float = 1.5  # m/s^2
  idm_comfort_decel: float = 2.5  # m/s^2
  idm_max_decel: float = 9.0  # m/s^2, clip of the IDM output (emergency braking)
  idm_time_headway_s: float = 1.2
  idm_min_gap_m: float = 2.5
  speed_factor_range: tuple[float, float] = (0.75, 1.0)  # fraction of the speed limit each driver keeps
  # Pedestrians: walk along sidewalks, cross the road at random places.
  pedestrian_speed_range: tuple[float, float] = (1.0, 1.6)  # m/s
  pedestrian_cross_rate: float = 1.0 / 40.0  # 1/s, hazard of starting a crossing
  pedestrian_size_m: float = 0.6  # side of the square box
  # Traffic lights: protected phases, one approach at a time.
  green_s: float = 10.0
  yellow_s: float = 3.0
  all_red_s: float = 1.5

  def validate(self) -> None:
    _check(self.num_vehicles >= 1 and self.num_pedestrians >= 1, "traffic: need at least one vehicle and pedestrian slot")
    _check(self.green_s > 0 and self.yellow_s > 0 and self.all_red_s >= 0, "traffic: light durations must be > 0")
    lo, hi = self.speed_factor_range
    _check(0 < lo <= hi <= 1.5, f"traffic.speed_factor_range must be increasing in (0, 1.5], got {self.speed_factor_range}")


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
  """The privileged autopilot (`expert.py`). TransFuser uses 4 / 3 m/s; mfjax drives faster."""

  cruise_speed: float = 8.0  # m/s on roads (capped by the lane speed limit)
  junction_speed: float = 5.0  # m/s on junction connectors
  lateral_accel: float = 2.0  # m/s^2, caps the speed on curves: v <= sqrt(a_lat / kappa)
  comfort_decel: float = 3.0  # m/s^2, plans every stop with this deceleration
  max_decel_yellow: float = 5.0  # m/s^2, stops for yellow only if this suffices
  accel: float = 2.0  # m/s^2, planned acceleration of the waypoint speed profile
  speed_gain: float = 2.0  # 1/s, a_cmd = gain (v_des - v)
  forecast_steps: int = 12  # forecast horizon = forecast_steps * forecast_dt
  forecast_dt: float = 0.25  # s
  forecast_min_speed: float = 3.0  # m/s, the ego is forecast at least this fast (its "no-brake" motion)
  forecast_margin_m: float = 0.6  # ego box grown by this much on every side in the forecast
  stop_margin_m: float = 1.5  # stops this far before a forecast conflict or a stop line
  lookahead_m: float = 4.0  # pure pursuit: max(lookahead_m, lookahead_s * v)
  lookahead_s: float = 0.6
  waypoint_count: int = 4
  waypoint_dt: float = 0.5  # s between waypoints

  def validate(self) -> None:
    _check(0 < self.junction_speed <= self.cruise_speed, "expert: need 0 < junction_speed <= cruise_speed")
    _check(self.forecast_steps >= 1 and self.forecast_dt > 0, "expert: forecast horizon must be > 0")
    _check(self.waypoint_count >= 2, "expert.waypoint_count must be >= 2")


@dataclasses.dataclass(frozen=True)
class InfractionConfig:
  """CARLA leaderboard 1.0 thresholds (scenario_runner, branch leaderboard-1.0, `atomic_criteria.py`).

  The collision repeat rule's constants are in `collisions.py`.
  """

  deviation_m: float = 30.0  # InRouteTest offroad_max: this far (>=) from the route ends it; half of it is "unsafe"
  blocked_speed: float = 0.1  # m/s
  blocked_s: float = 180.0  # s below blocked_speed ends the route
  timeout_s_per_m: float = 0.8
  timeout_base_s: float = 5.0
  completion_snap: float = 0.99  # RC = 100 when above this fraction and ...
  completion_snap_m: float = 10.0  # ... within this distance of the route's end

  def validate(self) -> None:
    _check(self.deviation_m > 0 and self.blocked_s > 0, "infractions: thresholds must be > 0")


@dataclasses.dataclass(frozen=True)
class WorldConfig:
  """The whole driving world: towns, routes, ego, traffic, expert, infractions."""

  name: str = "paper"
  dt: float = 0.05  # s, 20 Hz
  # Towns (procedural; see `town_gen.py`).
  num_towns: int = 8
  num_eval_towns: int = 2  # the last ones are held out
  seed: int = 0
  grid_size: tuple[int, int] = (5, 5)  # junction nodes along x and y
  block_m: float = 90.0  # mean distance between neighbouring junctions
  jitter_fraction: float = 0.12  # node positions jitter by this fraction of block_m
  edge_drop_probability: float = 0.15  # removed grid edges make T junctions and bends
  two_lane_probability: float = 0.3  # roads with 2 lanes each way
  curved_probability: float = 0.35  # roads bent into a quadratic Bezier
  bulge_fraction: float = 0.12  # control-point offset of a curved road / its length
  lane_width_m: float = 3.5
  sidewalk_width_m: float = 3.0
  map_margin_m: float = 25.0  # ground around the outermost junctions, inside the perimeter wall
  raster_resolution_m: float = 0.25  # semantic ground map cell side
  lane_points: int = 20  # points per lane / sidewalk polyline
  road_speed_limit: float = 10.0  # m/s, single-lane roads
  wide_road_speed_limit: float = 12.0  # m/s, two-lane roads
  turn_lateral_accel: float = 2.5  # m/s^2, sets the speed limit of curved lanes
  # Routes (see `routes.py`).
  routes_per_town: int = 16  # the longest random trails found, longest first
  route_candidates: int = 400  # random trails tried per town
  route_spacing_m: float = 1.0  # dense route point spacing
  route_max_points: int = 2048  # so routes are at most (route_max_points - 1) m
  sparse_spacing_m: float = 50.0  # GPS-like target points (leaderboard downsample_route)
  planner_min_distance_m: float = 7.5  # TransFuser RoutePlanner(7.5, 50)
  planner_max_distance_m: float = 50.0
  ego: EgoConfig = EgoConfig()
  traffic: TrafficConfig = TrafficConfig()
  expert: ExpertConfig = ExpertConfig()
  infractions: InfractionConfig = InfractionConfig()

  @property
  def num_train_towns(self) -> int:
    return self.num_towns - self.num_eval_towns

  @property
  def max_steer_rad(self) -> float:
    return math.radians(self.ego.max_steer_deg)

  def validate(self) -> "WorldConfig":
    """Checks every field; returns self."""
    _check(self.dt > 0, f"world.dt must be > 0, got {self.dt}")
    _check(1 <= self.num_eval_towns < self.num_towns, "world: need 1 <= num_eval_towns < num_towns")
    _check(min(self.grid_size) >= 2, f"world.grid_size must be at least 2 x 2, got {self.grid_size}")
    _check(self.block_m >= 40.0, f"world.block_m must be >= 40 m (junctions need room), got {self.block_m}")
    _check(0 <= self.jitter_fraction <= 0.2, "world.jitter_fraction must be in [0, 0.2]")
    _check(0 <= self.bulge_fraction <= 0.2, "world.bulge_fraction must be in [0, 0.2]")
    _check(0 < self.raster_resolution_m <= 0.5, "world.raster_resolution_m must be in (0, 0.5]")
    _check(self.lane_points >= 4, "world.lane_points must be >= 4")
    _check(self.route_max_points >= 64, "world.route_max_points must be >= 64")
    _check(self.routes_per_town >= 1 and self.route_candidates >= self.routes_per_town, "world: need route_candidates >= routes_per_town >= 1")
    _check(0 < self.planner_min_distance_m < self.planner_max_distance_m, "world: planner distances must be increasing")
    self.ego.validate()
    self.traffic.validate()
    self.expert.validate()
    self.infractions.validate()
    return self


PAPER = WorldConfig(name="paper", route_max_points=1600)

CPU = WorldConfig(
    name="cpu",
    grid_size=(4, 4),
    block_m=80.0,
    routes_per_town=8,
    route_candidates=300,
    route_max_points=1536,
    traffic=TrafficConfig(num_vehicles=32, num_pedestrians=16),
)

TINY = WorldConfig(
    name="tiny",
    num_towns=2,
    num_eval_towns=1,
    grid_size=(3, 3),
    block_m=60.0,
    raster_resolution_m=0.5,
    lane_points=12,
    routes_per_town=4,
    route_candidates=60,
    route_max_points=512,
    traffic=TrafficConfig(num_vehicles=6, num_pedestrians=4),
)

WORLD_PRESETS: dict[str, WorldConfig] = {"paper": PAPER, "cpu": CPU, "tiny": TINY}


def get_world_config(name: str = "paper", **changes) -> WorldConfig:
  """Returns the validated preset `name`, with top-level fields replaced by `changes`."""
  if name not in WORLD_PRESETS:
    raise WorldConfigError(f"unknown world config {name!r}; choose one of {sorted(WORLD_PRESETS)}")
  return dataclasses.replace(WORLD_PRESETS[name], **changes).validate()
