"""Outside route lanes: the CARLA leaderboard 1.0 `OutsideRouteLanesTest`, with fixed shapes.

The rule is scenario_runner `OutsideRouteLanesTest` (branch leaderboard-1.0,
`srunner/scenariomanager/scenarioatomics/atomic_criteria.py`), evaluated at
the ego's box centre c (CARLA's actor location) after every step:

  * nearest driving lane (`nearest_driving_lane`): the lane centreline of the
    town (road lanes and junction connectors; mfjax has no parking lanes)
    closest to c, with its heading there and its junction flag (CARLA's
    `map.get_waypoint(c, project_to_road=True, lane_type=Driving)`);
  * outside (`_is_outside_driving_lanes`): that distance is greater than
    lane_width / 2 + `ALLOWED_OUT_DISTANCE_M` (1.3 m). Cutting a junction
    corner on paved road stays near some connector, so it is not outside;
  * wrong lane (`_is_at_wrong_lane`), updated only when the nearest lane
    changes: inside a junction it is off; entering a lane from a junction, it
    is on when the ego's heading is >= `MAX_ALLOWED_VEHICLE_ANGLE_DEG` (120)
    off the lane's; otherwise, when the new lane's heading differs from the
    previous nearest lane's by 150 to 210 deg (a lane of the opposite
    direction) it toggles (going into the opposite lane, or back out of it),
    and else it is off;
  * route metres passed: route point i counts as passed once
    (c - p_i) . t_i > 0 (t_i the route direction at p_i), trying the
    `WINDOW` = 3 points after the last passed one in order; each newly passed
    point adds its distance to the previously passed one to the total, and to
    the wrong sum while the ego is outside or in a wrong lane.

pct = 100 * wrong_m / passed_m, the share of the completed route (not of the
odometer) driven outside the lanes or in a wrong lane.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import geometry
from mfjax.sim.town import Town

ALLOWED_OUT_DISTANCE_M = 1.3  # outside when farther than lane_width / 2 + this from every driving lane centre
MAX_ALLOWED_VEHICLE_ANGLE_DEG = 120.0  # leaving a junction: ego heading this far off the lane is a wrong lane
MAX_ALLOWED_WAYPOINT_ANGLE_DEG = 150.0  # a lane change by this much (to 360 - this) toggles the wrong lane
WINDOW = 3  # route points tried after the last passed one, per step


@flax.struct.dataclass
class NearestLane:
  """The town's driving lane centreline closest to a point."""

  distance: jax.Array  # [] m from the point to the centreline
  lane: jax.Array  # [] int32 lane index
  yaw: jax.Array  # [] rad, world frame, the lane's driving direction at the closest point
  in_junction: jax.Array  # [] bool, the lane is a junction connector


@flax.struct.dataclass
class OutsideLanesState:
  """`OutsideRouteLanesTest`'s state on one route."""

  index: jax.Array  # [] int32, last passed dense route point
  passed_m: jax.Array  # [] m of route passed
  wrong_m: jax.Array  # [] m of route passed while outside the driving lanes or in a wrong lane
  wrong_lane: jax.Array  # [] bool, in a wrong lane (kept between lane changes)
  last_lane: jax.Array  # [] int32 nearest lane at the previous step (-1 before the first)
  last_yaw: jax.Array  # [] rad, its heading
  last_junction: jax.Array  # [] bool, it was a junction connector


def nearest_driving_lane(towns: Town, k: jax.Array, point: jax.Array) -> NearestLane:
  """The driving lane of town k whose centreline passes closest to `point` [2] m (world frame).

  Every valid lane's polyline segment is checked (exact, L x (P - 1) segments).
  """
  lanes = towns.lanes
  a, b = lanes.points[k, :, :-1], lanes.points[k, :, 1:]  # [L, P-1, 2]
  distance, _ = geometry.point_segment_distance(point[None, None], a, b)  # [L, P-1]
  distance = jnp.where(lanes.valid[k][:, None], distance, jnp.inf)
  flat = jnp.argmin(distance)
  lane, segment = jnp.divmod(flat, distance.shape[1])
  d = b[lane, segment] - a[lane, segment]
  return NearestLane(distance=distance[lane, segment], lane=lane.astype(jnp.int32), yaw=jnp.arctan2(d[1], d[0]),
                     in_junction=lanes.is_junction[k, lane])


def initial_outside_lanes(start: NearestLane) -> OutsideLanesState:
  """The state at the route's start; `start` is the nearest lane to the ego's start (the test's first waypoint)."""
  zero = jnp.zeros((), jnp.float32)
  return OutsideLanesState(index=jnp.zeros((), jnp.int32), passed_m=zero, wrong_m=zero, wrong_lane=jnp.zeros((), bool),
                           last_lane=jnp.asarray(-1, jnp.int32), last_yaw=jnp.asarray(start.yaw, jnp.float32),
                           last_junction=jnp.asarray(start.in_junction, bool))


def _angle_deg(a: jax.Array, b: jax.Array) -> jax.Array:
  """(a - b) mod 360, degrees in [0, 360)."""
  return jnp.mod(jnp.degrees(a - b), 360.0)


def wrong_lane_update(state: OutsideLanesState, nearest: NearestLane, ego_yaw: jax.Array) -> jax.Array:
  """[] bool, `_is_at_wrong_lane` after this step (see the module docstring)."""
  vehicle_angle = _angle_deg(nearest.yaw, ego_yaw)
  from_junction = ~((vehicle_angle < MAX_ALLOWED_VEHICLE_ANGLE_DEG) | (vehicle_angle > 360.0 - MAX_ALLOWED_VEHICLE_ANGLE_DEG))
  waypoint_angle = _angle_deg(state.last_yaw, nearest.yaw)
  opposite = (waypoint_angle >= MAX_ALLOWED_WAYPOINT_ANGLE_DEG) & (waypoint_angle <= 360.0 - MAX_ALLOWED_WAYPOINT_ANGLE_DEG)
  changed = jnp.where(state.last_junction, from_junction, jnp.where(opposite, ~state.wrong_lane, False))
  return jnp.where(nearest.in_junction, False, jnp.where(nearest.lane != state.last_lane, changed, state.wrong_lane))


def update_outside_lanes(state: OutsideLanesState, towns: Town, k: jax.Array, r: jax.Array, center: jax.Array,
                         yaw: jax.Array, lane_width: float, running: jax.Array) -> tuple[OutsideLanesState, dict]:
  """One step of `OutsideRouteLanesTest` at the ego's box centre.

  Args:
    center: [2] m, world frame, the ego's box centre after the step.
    yaw: [] rad, the ego's heading.
    lane_width: m, the width of every lane.
    running: [] bool; once the route has ended nothing more is counted.

  Returns:
    (state, {"outside": [] bool, "wrong_lane": [] bool, "passed_m": [] m and
    "wrong_m": [] m added this step}).
  """
  nearest = nearest_driving_lane(towns, k, center)
  outside = nearest.distance > 0.5 * lane_width + ALLOWED_OUT_DISTANCE_M
  wrong_lane = wrong_lane_update(state, nearest, yaw)
  bad = outside | wrong_lane
  points = towns.routes.points[k, r]
  n = towns.routes.num_points[k, r]
  index, passed = state.index, jnp.zeros((), jnp.float32)
  start = state.index
  for offset in range(1, WINDOW + 1):  # range(current + 1, current + WINDOW + 1), the current index moving on
    i = start + offset
    p = points[jnp.clip(i, 0, n - 1)]
    ahead = points[jnp.clip(i + 1, 0, n - 1)] - p
    behind = p - points[jnp.clip(i - 1, 0, n - 1)]
    direction = jnp.where(i + 1 < n, ahead, behind)
    hit = (i < n) & (jnp.sum((center - p) * direction) > 0)
    passed = passed + jnp.where(hit, jnp.linalg.norm(p - points[index]), 0.0)
    index = jnp.where(hit, i, index)
  index = jnp.where(running, index, state.index)
  passed = jnp.where(running, passed, 0.0)
  wrong = jnp.where(bad, passed, 0.0)
  new = OutsideLanesState(index=index.astype(jnp.int32), passed_m=state.passed_m + passed, wrong_m=state.wrong_m + wrong,
                          wrong_lane=wrong_lane, last_lane=nearest.lane, last_yaw=nearest.yaw.astype(jnp.float32),
                          last_junction=nearest.in_junction)
  return new, {"outside": outside, "wrong_lane": wrong_lane, "passed_m": passed, "wrong_m": wrong}


def outside_pct(wrong_m, passed_m):
  """% of the route passed outside the lanes or in a wrong lane (0 when nothing was passed); numpy or jax."""
  return 100.0 * wrong_m / (passed_m + (passed_m <= 0)) * (wrong_m > 0)

