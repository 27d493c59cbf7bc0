"""Routes: long lane trails (numpy, at town build time) and route following in JAX.

A route is a lane sequence road, connector, road, ... found by random trails
on the lane graph that never reuse a road; the `routes_per_town` longest of
`route_candidates` trails are kept, longest first (LongSet6 keeps the longest
routes of each town). Each route is stored three ways:
  * `lanes`: the lane sequence;
  * dense points every `route_spacing_m` (Delta) along the concatenated lane
    centrelines: point i lies at arc length s_i = i Delta (the last gap may be
    shorter), with the speed limit, the lateral band that counts as "in the
    route's lanes" and a junction flag per point;
  * sparse GPS-like points, as the leaderboard's `downsample_route` gives
    them to agents: every `sparse_spacing_m` and at each junction entry and
    exit, each with the CARLA road option (command) starting there.

JAX side: the ego's progress is the index of the closest dense point,
searched in a window ahead of the previous index and never decreasing; the
target point is TransFuser's RoutePlanner(7.5, 50) over the sparse points.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim import geometry
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import LANEFOLLOW, LaneGraph, Routes, Town

PROGRESS_WINDOW = 48  # dense points searched ahead of the current progress index
PLANNER_WINDOW = 8  # sparse points the route planner looks ahead


def _trails(config: WorldConfig, lanes: LaneGraph, lane_edge: np.ndarray, rng: np.random.Generator) -> list[list[int]]:
  road = np.flatnonzero(lane_edge >= 0)
  max_length = (config.route_max_points - 2) * config.route_spacing_m
  found = {}
  for _ in range(config.route_candidates):
    sequence = [int(rng.choice(road))]
    used = {lane_edge[sequence[0]]}
    total = float(lanes.length[sequence[0]])
    while True:
      options = []
      for connector in lanes.successors[sequence[-1]][: lanes.num_successors[sequence[-1]]]:
        nxt = lanes.successors[connector][0]
        if lane_edge[nxt] not in used:
          options.append((connector, nxt))
      if not options:
        break
      connector, nxt = options[rng.integers(len(options))]
      extra = float(lanes.length[connector] + lanes.length[nxt])
      if total + extra > max_length:
        break
      sequence += [int(connector), int(nxt)]
      used.add(lane_edge[nxt])
      total += extra
    found[tuple(sequence)] = total
  ranked = sorted(found, key=lambda seq: -found[seq])
  return [list(seq) for seq in ranked[: config.routes_per_town]]


def build_routes(config: WorldConfig, lanes: LaneGraph, lane_edge: np.ndarray, lane_k: np.ndarray, lane_n: np.ndarray,
                 rng: np.random.Generator) -> Routes:
  """The town's long routes as fixed-size arrays (numpy), longest first."""
  trails = _trails(config, lanes, lane_edge, rng)
  num_r, spacing, w = config.route_max_points, config.route_spacing_m, config.lane_width_m
  rows = []
  for sequence in trails:
    pts, lane_of = [], []
    for position, lane in enumerate(sequence):
      p = lanes.points[lane] if position == 0 else lanes.points[lane][1:]
      pts.append(p)
      lane_of += [position] * len(p)
    pts = np.concatenate(pts).astype(np.float64)
    lane_of = np.array(lane_of)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    # Arc length at which each route lane ends.
    lane_end = np.array([cum[np.flatnonzero(lane_of == i)[-1]] for i in range(len(sequence))])
    length = cum[-1]
    s = np.append(np.arange(0.0, length, spacing), length)
    if length - s[-2] < 0.25 * spacing:
      s = np.delete(s, -2)
    dense = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], 1)
    which = np.minimum(np.searchsorted(lane_end, s - 1e-6), len(sequence) - 1)  # route lane under each point
    lane_ids = np.array(sequence)[which]
    junction = np.asarray(lanes.is_junction)[lane_ids]
    k, n = lane_k[lane_ids], lane_n[lane_ids]
    left = np.where(junction, 0.5 * w + 1.0, 0.5 * w + k * w)
    right = -np.where(junction, 0.5 * w + 1.0, 0.5 * w + (n - 1 - k) * w)
    stops = [(lane_end[i], lanes.light[lane]) for i, lane in enumerate(sequence) if lanes.light[lane] >= 0]
    # Sparse points: every sparse_spacing_m, plus the entry and exit of every junction connector.
    marks = set(np.round(np.arange(0.0, length, config.sparse_spacing_m) / spacing).astype(int).tolist())
    commands = {}
    for i, lane in enumerate(sequence):
      if lanes.is_junction[lane]:
        entry = int(np.argmin(np.abs(s - lane_end[i - 1])))
        marks |= {entry, int(np.argmin(np.abs(s - lane_end[i])))}
        commands[entry] = int(lanes.turn[lane])
    marks.add(len(s) - 1)
    marks = sorted(marks)
    rows.append(dict(
        points=dense, length=length, speed_limit=np.asarray(lanes.speed_limit)[lane_ids],
        lateral_bounds=np.stack([right, left], 1), in_junction=junction, lane_index=lane_ids, stops=stops,
        sparse=dense[marks], command=[commands.get(m, LANEFOLLOW) for m in marks], lanes=sequence,
    ))
  num_n = len(rows)
  max_k = max(1, max(len(r["stops"]) for r in rows))
  max_u = max(len(r["sparse"]) for r in rows)
  max_m = max(len(r["lanes"]) for r in rows)
  out = dict(
      points=np.zeros((num_n, num_r, 2), np.float32), num_points=np.zeros(num_n, np.int32),
      length=np.zeros(num_n, np.float32), speed_limit=np.zeros((num_n, num_r), np.float32),
      lateral_bounds=np.zeros((num_n, num_r, 2), np.float32), in_junction=np.zeros((num_n, num_r), bool),
      lane_index=np.zeros((num_n, num_r), np.int32),
      stop_s=np.full((num_n, max_k), 1e9, np.float32), stop_light=-np.ones((num_n, max_k), np.int32),
      sparse_points=np.zeros((num_n, max_u, 2), np.float32), sparse_command=np.full((num_n, max_u), LANEFOLLOW, np.int32),
      num_sparse=np.zeros(num_n, np.int32), lanes=-np.ones((num_n, max_m), np.int32), num_lanes=np.zeros(num_n, np.int32),
      valid=np.ones(num_n, bool),
  )
  for i, r in enumerate(rows):
    count = len(r["points"])
    out["points"][i, :count] = r["points"]
    out["points"][i, count:] = r["points"][-1]  # padding repeats the end point
    out["num_points"][i] = count
    out["length"][i] = r["length"]
    out["speed_limit"][i, :count] = r["speed_limit"]
    out["lateral_bounds"][i, :count] = r["lateral_bounds"]
    out["in_junction"][i, :count] = r["in_junction"]
    out["lane_index"][i, :count] = r["lane_index"]
    out["lane_index"][i, count:] = r["lane_index"][-1]
    for j, (stop, light) in enumerate(r["stops"]):
      out["stop_s"][i, j], out["stop_light"][i, j] = stop, light
    out["sparse_points"][i, :len(r["sparse"])] = r["sparse"]
    out["sparse_points"][i, len(r["sparse"]):] = r["sparse"][-1]
    out["sparse_command"][i, :len(r["command"])] = r["command"]
    out["num_sparse"][i] = len(r["sparse"])
    out["lanes"][i, :len(r["lanes"])] = r["lanes"]
    out["num_lanes"][i] = len(r["lanes"])
  return Routes(**out)


# ----------------------------------------------------------------------------- JAX


def route_arc(towns: Town, k: jax.Array, r: jax.Array, index: jax.Array, spacing: float) -> jax.Array:
  """Arc length s_i = min(i Delta, length) of dense point `index` of route r of town k, m (exact but for the last)."""
  return jnp.minimum(index * spacing, towns.routes.length[k, r])


def route_pose_at(towns: Town, k: jax.Array, r: jax.Array, s: jax.Array, spacing: float) -> tuple[jax.Array, jax.Array]:
  """Position [..., 2] and heading [...] at arc lengths s [...] (m) along route r of town k."""
  n = towns.routes.num_points[k, r]
  length = towns.routes.length[k, r]
  s = jnp.clip(s, 0.0, length)
  i = jnp.clip(jnp.floor(s / spacing).astype(jnp.int32), 0, n - 2)
  p0 = towns.routes.points[k, r, i]
  p1 = towns.routes.points[k, r, i + 1]
  seg = jnp.maximum(jnp.where(i == n - 2, length - i * spacing, spacing), 1e-6)  # the last gap is in (0.25, 1.25] Delta
  f = jnp.clip((s - i * spacing) / seg, 0.0, 1.0)[..., None]
  d = p1 - p0
  return p0 + f * d, jnp.arctan2(d[..., 1], d[..., 0])


def update_progress(towns: Town, k: jax.Array, r: jax.Array, index: jax.Array, position: jax.Array):
  """Advances the progress index to the closest dense point in a window ahead.

  Args:
    index: [] int32, the current progress index (closest point so far).
    position: [2] m, the ego's reference point (rear axle), world frame.

  Returns:
    (new_index [] int32 >= index, distance [] m from position to the route
    polyline near new_index, lateral [] m signed offset, left > 0).
  """
  n = towns.routes.num_points[k, r]
  window = jnp.clip(index + jnp.arange(PROGRESS_WINDOW), 0, n - 1)  # [W]
  pts = towns.routes.points[k, r, window]  # [W, 2]
  dist = jnp.linalg.norm(pts - position[None], axis=-1)
  new_index = jnp.maximum(index, window[jnp.argmin(dist)])
  # Distance to the two segments around new_index.
  a = towns.routes.points[k, r, jnp.clip(jnp.stack([new_index - 1, new_index]), 0, n - 1)]  # [2, 2]
  b = towns.routes.points[k, r, jnp.clip(jnp.stack([new_index, new_index + 1]), 0, n - 1)]
  seg_dist, _ = geometry.point_segment_distance(position[None], a, b)
  best = jnp.argmin(seg_dist)
  d = b[best] - a[best]
  cross = d[0] * (position[1] - a[best][1]) - d[1] * (position[0] - a[best][0])
  lateral = jnp.sign(cross) * seg_dist[best]
  return new_index, seg_dist[best], lateral


def plan_target(towns: Town, k: jax.Array, r: jax.Array, plan_index: jax.Array, position: jax.Array,
                min_distance: float, max_distance: float):
  """TransFuser's RoutePlanner.run_step over the sparse points.

  With route = sparse[plan_index:], it pops the points up to the farthest
  point i >= 1 with ||route[i] - position|| <= min_distance among those
  reached before the cumulative distance along the route exceeds
  max_distance (never popping the last two), then returns route[1].

  Returns:
    (new_plan_index [] int32, target [2] m world frame, command [] int32).
  """
  u = towns.routes.num_sparse[k, r]
  idx = plan_index + jnp.arange(PLANNER_WINDOW + 1)  # [V+1]
  pts = towns.routes.sparse_points[k, r, jnp.clip(idx, 0, u - 1)]  # [V+1, 2]
  step = jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1)  # [V]
  cum_before = jnp.concatenate([jnp.zeros(1), jnp.cumsum(step)[:-1]])  # distance accumulated before point i
  dist = jnp.linalg.norm(pts[1:] - position[None], axis=-1)  # [V], for i = 1..V
  ok = (cum_before <= max_distance) & (dist <= min_distance) & (idx[1:] < u)
  score = jnp.where(ok, dist, -jnp.inf)
  to_pop = jnp.where(jnp.any(ok), jnp.argmax(score) + 1, 0)
  new_index = jnp.minimum(plan_index + to_pop, jnp.maximum(u - 2, 0))
  target_index = jnp.minimum(new_index + 1, u - 1)
  return new_index, towns.routes.sparse_points[k, r, target_index], towns.routes.sparse_command[k, r, target_index]
