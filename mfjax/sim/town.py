"""The town pytree: lane graph, traffic lights, static obstacles, sidewalks, routes, ground map.

A single town's fields have the shapes in the comments below. `stack_towns`
pads several towns to common sizes and stacks them, so every field of the
stacked `Town` gains a leading town axis [T, ...]. Inside jitted code the
stacked town is indexed with the env's town index and the rows it needs
(`towns.lanes.points[k, lane]`), never copied whole per env.

Letters: L lanes, P points per polyline, S successors per lane, G traffic
lights (one per incoming lane of a signalised junction), O static obstacles,
W sidewalks, Q spawn points, N routes per town, R dense route points, K stop
lines per route, U sparse (GPS-like) route points, M lanes per route, H x X
ground-map cells.

Ground map classes (`GROUND_*`): 0 other, 1 road, 2 sidewalk, 3 lane
marking. `raster[i, j]` is the cell whose centre is
origin + ((j + 0.5) res, (i + 0.5) res): rows go with y, columns with x.

Road options follow CARLA's RoadOption values: LEFT 1, RIGHT 2, STRAIGHT 3,
LANEFOLLOW 4 (on a lane, it is the manoeuvre that lane performs).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

GROUND_OTHER, GROUND_ROAD, GROUND_SIDEWALK, GROUND_MARKING = 0, 1, 2, 3
LEFT, RIGHT, STRAIGHT, LANEFOLLOW = 1, 2, 3, 4
BUILDING, WALL = 0, 1


@flax.struct.dataclass
class LaneGraph:
  """Driving lanes: road lanes between junctions and connectors inside them."""

  points: jax.Array  # [L, P, 2] m, centreline, uniformly spaced by arc length, in driving direction
  cumlen: jax.Array  # [L, P] m, cumulative arc length, cumlen[:, 0] = 0
  length: jax.Array  # [L] m
  successors: jax.Array  # [L, S] int32 lane indices, -1 = none
  num_successors: jax.Array  # [L] int32, >= 1 for valid lanes
  speed_limit: jax.Array  # [L] m/s (curvature-limited on curves and turns)
  is_junction: jax.Array  # [L] bool, connector lanes inside a junction
  turn: jax.Array  # [L] int32 road option of the lane (LANEFOLLOW on roads)
  light: jax.Array  # [L] int32 light at the lane's end, -1 = none
  node: jax.Array  # [L] int32 junction node the lane ends at (connectors: their junction)
  approach: jax.Array  # [L] int32 which road of that junction the lane (or the connector's source) arrives on
  valid: jax.Array  # [L] bool


@flax.struct.dataclass
class TrafficLights:
  """One light per incoming lane of a signalised junction; its stop line is the lane's end."""

  position: jax.Array  # [G, 2] m, centre of the stop line
  direction: jax.Array  # [G] rad, driving direction across the line
  half_width: jax.Array  # [G] m, half the stop line's length (half a lane)
  slot: jax.Array  # [G] int32, the approach's phase slot in its junction
  num_slots: jax.Array  # [G] int32, approaches of the junction (slots per cycle)
  offset: jax.Array  # [G] s, the junction's phase offset
  valid: jax.Array  # [G] bool


@flax.struct.dataclass
class StaticObstacles:
  """Buildings and walls as oriented boxes."""

  center: jax.Array  # [O, 2] m
  yaw: jax.Array  # [O] rad
  half_extent: jax.Array  # [O, 2] m, half length (along yaw) and half width
  kind: jax.Array  # [O] int32, BUILDING or WALL
  valid: jax.Array  # [O] bool


@flax.struct.dataclass
class Sidewalks:
  """Sidewalk centre polylines, in pairs on the two sides of each road."""

  points: jax.Array  # [W, P, 2] m; a pair shares its point parametrisation (point i faces point i)
  partner: jax.Array  # [W] int32, the sidewalk across the road
  valid: jax.Array  # [W] bool


@flax.struct.dataclass
class SpawnPoints:
  """Where NPC vehicles may start: road lanes at `spawn_spacing_m`."""

  lane: jax.Array  # [Q] int32
  s: jax.Array  # [Q] m along the lane
  valid: jax.Array  # [Q] bool


@flax.struct.dataclass
class Routes:
  """Long routes, longest first: lane sequences, dense points and sparse GPS-like points."""

  points: jax.Array  # [N, R, 2] m, dense, route_spacing_m apart (last gap shorter)
  num_points: jax.Array  # [N] int32
  length: jax.Array  # [N] m
  speed_limit: jax.Array  # [N, R] m/s of the lane under each point (curvature-limited)
  lateral_bounds: jax.Array  # [N, R, 2] m, (right <= 0, left >= 0) lateral offsets that stay in route lanes
  in_junction: jax.Array  # [N, R] bool
  lane_index: jax.Array  # [N, R] int32 lane under each dense point
  stop_s: jax.Array  # [N, K] m along the route of each stop line it crosses
  stop_light: jax.Array  # [N, K] int32 light of that stop line, -1 = padding
  sparse_points: jax.Array  # [N, U, 2] m, GPS-like target points
  sparse_command: jax.Array  # [N, U] int32 road option at each sparse point
  num_sparse: jax.Array  # [N] int32
  lanes: jax.Array  # [N, M] int32 the route's lane sequence, -1 padded
  num_lanes: jax.Array  # [N] int32
  valid: jax.Array  # [N] bool


@flax.struct.dataclass
class Town:
  """One procedural town (or T stacked towns, every field with a leading [T])."""

  lanes: LaneGraph
  lights: TrafficLights
  statics: StaticObstacles
  sidewalks: Sidewalks
  spawns: SpawnPoints
  routes: Routes
  raster: jax.Array  # [H, X] uint8 ground classes, 1 cell = raster_resolution_m
  origin: jax.Array  # [2] m, world position of the raster's lower-left corner
  bounds: jax.Array  # [4] m, (xmin, ymin, xmax, ymax) inside the perimeter walls

  @property
  def num_towns(self) -> int:
    return int(self.raster.shape[0]) if self.raster.ndim == 3 else 1

  def validate(self) -> "Town":
    """Checks shapes and the invariants the env relies on (host-side, numpy)."""
    lanes = self.lanes
    stacked = self.raster.ndim == 3
    lead = (self.raster.shape[0],) if stacked else ()
    num_l, num_p = lanes.points.shape[-3], lanes.points.shape[-2]
    assert lanes.points.shape == (*lead, num_l, num_p, 2), lanes.points.shape
    assert lanes.successors.shape[:-1] == (*lead, num_l)
    valid = np.asarray(lanes.valid)
    assert np.all(np.asarray(lanes.num_successors)[valid] >= 1), "every valid lane needs a successor"
    succ = np.asarray(lanes.successors)
    assert np.all(succ < num_l), "successor index out of range"
    assert np.all(np.diff(np.asarray(lanes.cumlen), axis=-1)[valid] > 0), "lane arc length must increase"
    routes_valid = np.asarray(self.routes.valid)
    assert np.all(np.asarray(self.routes.num_points)[routes_valid] >= 2)
    assert np.all(np.isfinite(np.asarray(self.routes.points)))
    return self


def _pad_to(array: np.ndarray, size: int, axis: int, fill) -> np.ndarray:
  pad = size - array.shape[axis]
  assert pad >= 0, (array.shape, size, axis)
  widths = [(0, 0)] * array.ndim
  widths[axis] = (0, pad)
  return np.pad(array, widths, constant_values=fill)


# Padding value per field: indices pad with -1, masks with False, the rest with 0.
_FILL = {"successors": -1, "light": -1, "stop_light": -1, "lanes": -1, "partner": 0}


def stack_towns(towns: Sequence[Town]) -> Town:
  """Pads every variable-size axis to its maximum over `towns` and stacks them: [T, ...].

  The padded axis of a field is its first axis, except for the per-route
  fields, which pad axis 1 (K, U, M); dense route arrays (R) have the
  config's fixed size already. Padding rows are invalid (valid = False,
  indices -1).
  """
  towns = [jax.tree.map(np.asarray, t) for t in towns]
  sub_names = ("lanes", "lights", "statics", "sidewalks", "spawns", "routes")
  stacked = {}
  for sub in sub_names:
    parts = [getattr(t, sub) for t in towns]
    fields = {}
    for name in parts[0].__dataclass_fields__:
      arrays = [getattr(p, name) for p in parts]
      axis = 1 if (sub == "routes" and name in ("stop_s", "stop_light", "sparse_points", "sparse_command", "lanes")) else 0
      if sub == "lanes" and name == "successors":
        arrays = [_pad_to(a, max(x.shape[1] for x in arrays), 1, -1) for a in arrays]
      size = max(a.shape[axis] for a in arrays)
      fill = _FILL.get(name, False if arrays[0].dtype == bool else 0)
      fields[name] = jnp.asarray(np.stack([_pad_to(a, size, axis, fill) for a in arrays]))
    stacked[sub] = type(parts[0])(**fields)
  return Town(
      **stacked,
      raster=jnp.asarray(np.stack([t.raster for t in towns])),
      origin=jnp.asarray(np.stack([t.origin for t in towns])),
      bounds=jnp.asarray(np.stack([t.bounds for t in towns])),
  )


def take_town(towns: Town, index: int) -> Town:
  """Host-side: one town of a stacked `Town` as numpy arrays (for rendering and tests)."""
  return jax.tree.map(lambda x: np.asarray(x[index]), towns)
