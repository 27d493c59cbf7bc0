"""Procedural towns from a seed (numpy, at construction time).

A town starts as a jittered grid of junction nodes joined by road edges.
Some edges are dropped (keeping the graph connected and every node of degree
>= 2), which makes T junctions (degree 3) and bends (degree 2) among the
four-way junctions. Each edge is a two-way road with 1 or 2 lanes each way
(right-hand traffic); some edges are bent into a quadratic Bezier curve.

Geometry per edge, with w the lane width and n the lanes per direction:
  * the centreline runs node to node and is trimmed by the junction radius
    r = max(n w over the node's roads) + 4 m at both ends;
  * lane k of a direction (k = 0 next to the centreline) is the centreline
    offset to its right by (k + 1/2) w;
  * sidewalks are offset by n w + sidewalk_width / 2 on both sides, and a
    wall lines each block behind the sidewalk.
Inside a junction every incoming lane gets connector lanes (cubic Bezier
curves) to the roads it may turn into: straight keeps the lane index, left
turns leave from lane 0 into lane 0, right turns from the outermost lane into
the outermost lane. Junctions of degree >= 3 are signalised, one light per
incoming lane, stop line at the lane's end; the approaches of a junction get
green one at a time (protected phases).

`build_town(config, town_id)` returns one `Town` (numpy leaves) with routes;
`build_towns(config)` stacks all `config.num_towns` of them (cached).
"""

from __future__ import annotations

import functools

import numpy as np

from mfjax.sim import routes as routes_lib
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import (BUILDING, GROUND_MARKING, GROUND_ROAD, GROUND_SIDEWALK, LANEFOLLOW, LEFT, RIGHT, STRAIGHT, WALL,
                            LaneGraph, Sidewalks, SpawnPoints, StaticObstacles, Town, TrafficLights, stack_towns)


def resample(points: np.ndarray, num: int) -> np.ndarray:
  """Resamples a polyline [n, 2] to `num` points equally spaced in arc length."""
  seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
  cum = np.concatenate([[0.0], np.cumsum(seg)])
  targets = np.linspace(0.0, cum[-1], num)
  return np.stack([np.interp(targets, cum, points[:, 0]), np.interp(targets, cum, points[:, 1])], 1)


def cumulative_length(points: np.ndarray) -> np.ndarray:
  return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def left_normals(points: np.ndarray) -> np.ndarray:
  """Unit left normals [n, 2] of a polyline (central differences)."""
  d = np.gradient(points, axis=0)
  d /= np.linalg.norm(d, axis=1, keepdims=True)
  return np.stack([-d[:, 1], d[:, 0]], 1)


def max_curvature(points: np.ndarray) -> float:
  """Largest |heading change| / arc length over consecutive segments, 1/m."""
  d = np.diff(points, axis=0)
  heading = np.arctan2(d[:, 1], d[:, 0])
  turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
  seg = np.linalg.norm(d, axis=1)
  return float(np.max(turn / np.maximum(0.5 * (seg[1:] + seg[:-1]), 1e-6), initial=0.0))


def _bezier(control: np.ndarray, num: int = 200) -> np.ndarray:
  t = np.linspace(0.0, 1.0, num)[:, None]
  if len(control) == 3:
    return (1 - t) ** 2 * control[0] + 2 * (1 - t) * t * control[1] + t**2 * control[2]
  return (1 - t) ** 3 * control[0] + 3 * (1 - t) ** 2 * t * control[1] + 3 * (1 - t) * t**2 * control[2] + t**3 * control[3]


def _connected(num_nodes: int, edges: list[tuple[int, int]]) -> bool:
  adjacency = {n: [] for n in range(num_nodes)}
  for a, b in edges:
    adjacency[a].append(b)
    adjacency[b].append(a)
  seen, stack = {0}, [0]
  while stack:
    for m in adjacency[stack.pop()]:
      if m not in seen:
        seen.add(m)
        stack.append(m)
  return len(seen) == num_nodes


def _road_network(config: WorldConfig, rng: np.random.Generator):
  """Node positions [V, 2] and the kept edges [(a, b)] of the jittered grid."""
  nx, ny = config.grid_size
  offset = config.map_margin_m + config.jitter_fraction * config.block_m
  grid = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
  nodes = offset + grid * config.block_m + rng.uniform(-1, 1, grid.shape) * config.jitter_fraction * config.block_m
  edges = [(i * ny + j, (i + 1) * ny + j) for i in range(nx - 1) for j in range(ny)]
  edges += [(i * ny + j, i * ny + j + 1) for i in range(nx) for j in range(ny - 1)]
  for edge in [edges[i] for i in rng.permutation(len(edges))]:
    if rng.uniform() >= config.edge_drop_probability:
      continue
    kept = [e for e in edges if e != edge]
    degree = np.bincount(np.array(kept).ravel(), minlength=len(nodes))
    if degree.min() >= 2 and _connected(len(nodes), kept):
      edges = kept
  return nodes, edges


def _paint_band(raster: np.ndarray, origin: np.ndarray, res: float, points: np.ndarray, half_width: float, value: int,
                dash: float = 0.0) -> None:
  """Sets cells within `half_width` of the polyline to `value`; `dash` > 0 paints dash-long dashes and gaps.

  A cell (centre `origin + (index + 1/2) res`, metres, world frame) is
  painted when some segment's test says so: its distance to the segment is
  at most `half_width` (and, dashed, it lies in a dash along that segment).
  Segments are tested in order, each over the cells of its box that no
  earlier segment of this call painted: a painted cell stays painted
  whatever later segments say, so skipping it changes nothing, and every
  test that runs is the same arithmetic on the same numbers as testing the
  whole box. Consecutive segments' boxes overlap almost entirely, so most
  cells are tested once instead of once per overlapping segment.
  """
  a_all, b_all = points[:-1], points[1:]
  lo = np.maximum(np.floor((np.minimum(a_all, b_all) - half_width - origin) / res).astype(int), 0)
  hi = np.minimum(np.ceil((np.maximum(a_all, b_all) + half_width - origin) / res).astype(int),
                  [raster.shape[1], raster.shape[0]])
  live = np.flatnonzero((hi[:, 0] > lo[:, 0]) & (hi[:, 1] > lo[:, 1]))
  if live.size == 0:
    return
  (c_min, r_min), (c_max, r_max) = lo[live].min(0), hi[live].max(0)
  painted = np.zeros((r_max - r_min, c_max - c_min), bool)  # this call's cells, from (r_min, c_min)
  cum = cumulative_length(points) if dash > 0 else None
  for i in live:
    (c0, r0), (c1, r1) = lo[i], hi[i]
    rows, cols = np.nonzero(~painted[r0 - r_min:r1 - r_min, c0 - c_min:c1 - c_min])
    if rows.size == 0:
      continue
    rows, cols = rows + r0, cols + c0
    a, ab = a_all[i], b_all[i] - a_all[i]
    dx = origin[0] + (cols + 0.5) * res - a[0]
    dy = origin[1] + (rows + 0.5) * res - a[1]
    t = np.clip((dx * ab[0] + dy * ab[1]) / max(ab @ ab, 1e-9), 0.0, 1.0)
    mask = np.hypot(dx - t * ab[0], dy - t * ab[1]) <= half_width
    if dash > 0:
      s = cum[i] + t * np.linalg.norm(ab)
      mask &= (s // dash) % 2 == 0
    rows, cols = rows[mask], cols[mask]
    raster[rows, cols] = value
    painted[rows - r_min, cols - c_min] = True


def _paint_disc(raster, origin, res, center, radius, value) -> None:
  _paint_band(raster, origin, res, np.stack([center, center + 1e-3]), radius, value)


def _box_footprint_free(raster, origin, res, center, yaw, half) -> bool:
  """True when every cell under the box (grown by 1 m) is ground class OTHER and inside the map."""
  r = np.hypot(*half) + 1.0
  lo = np.floor((center - r - origin) / res).astype(int)
  hi = np.ceil((center + r - origin) / res).astype(int)
  if lo.min() < 0 or hi[0] > raster.shape[1] or hi[1] > raster.shape[0]:
    return False
  dx = (origin[0] + (np.arange(lo[0], hi[0]) + 0.5) * res - center[0])[None, :]  # [1, W], as a meshgrid's rows
  dy = (origin[1] + (np.arange(lo[1], hi[1]) + 0.5) * res - center[1])[:, None]  # [H, 1]
  c, s = np.cos(yaw), np.sin(yaw)
  lx = c * dx + s * dy
  ly = -s * dx + c * dy
  inside = (np.abs(lx) <= half[0] + 1.0) & (np.abs(ly) <= half[1] + 1.0)
  return not np.any(raster[lo[1]:hi[1], lo[0]:hi[0]][inside] != 0)


def build_town(config: WorldConfig, town_id: int) -> Town:
  """Generates town `town_id` of `config` (deterministic in config.seed and town_id)."""
  rng = np.random.default_rng([config.seed, town_id, 7])
  w, sw, num_p = config.lane_width_m, config.sidewalk_width_m, config.lane_points
  nodes, edges = _road_network(config, rng)
  lanes_per_dir = np.where(rng.uniform(size=len(edges)) < config.two_lane_probability, 2, 1)
  bulge = np.where(rng.uniform(size=len(edges)) < config.curved_probability, rng.choice([-1.0, 1.0], len(edges)), 0.0)
  incident = {n: [] for n in range(len(nodes))}
  for e, (a, b) in enumerate(edges):
    incident[a].append(e)
    incident[b].append(e)
  # Roads meeting at a bend (degree 2) keep their lane count, so bends never merge lanes.
  changed = True
  while changed:
    changed = False
    for n, arms in incident.items():
      if len(arms) == 2 and lanes_per_dir[arms[0]] != lanes_per_dir[arms[1]]:
        lanes_per_dir[arms] = lanes_per_dir[arms].max()
        changed = True
  radius = np.array([max(lanes_per_dir[e] for e in incident[n]) * w + 4.0 for n in range(len(nodes))])

  # Road lanes. A lane record: points, edge, from-node, to-node, lane index k, lanes per direction n.
  lane_points, lane_edge, lane_from, lane_to, lane_k, lane_n, lane_turn = [], [], [], [], [], [], []
  lane_source = []  # the road lane a connector leaves from (road lanes: themselves)
  centrelines, full_centrelines = [], []
  for e, (a, b) in enumerate(edges):
    pa, pb = nodes[a], nodes[b]
    length = np.linalg.norm(pb - pa)
    normal = np.array([-(pb - pa)[1], (pb - pa)[0]]) / length
    control = np.stack([pa, 0.5 * (pa + pb) + bulge[e] * config.bulge_fraction * length * normal, pb])
    dense = _bezier(control, 400)
    cum = cumulative_length(dense)
    keep = (cum >= radius[a]) & (cum <= cum[-1] - radius[b])
    centre = resample(dense[keep], num_p)
    centrelines.append(centre)
    full_centrelines.append(resample(dense, 4 * num_p))
    normals = left_normals(centre)
    n = lanes_per_dir[e]
    for direction, (start, end) in enumerate(((a, b), (b, a))):
      base, base_normals = (centre, normals) if direction == 0 else (centre[::-1], -normals[::-1])
      for k in range(n):
        lane_points.append(base - (k + 0.5) * w * base_normals)
        lane_edge.append(e)
        lane_from.append(start)
        lane_to.append(end)
        lane_k.append(k)
        lane_n.append(n)
        lane_turn.append(LANEFOLLOW)
        lane_source.append(len(lane_source))
  num_road_lanes = len(lane_points)

  def heading(points, at_end):
    d = points[-1] - points[-2] if at_end else points[1] - points[0]
    return np.arctan2(d[1], d[0])

  # Junction connectors. Lane k continues into lane k only, so lanes never merge inside a junction.
  successors = [[] for _ in range(num_road_lanes)]

  def make_connector(i: int, j: int, turn: int) -> None:
    p0, p3 = lane_points[i][-1], lane_points[j][0]
    d0 = np.array([np.cos(heading(lane_points[i], True)), np.sin(heading(lane_points[i], True))])
    d3 = np.array([np.cos(heading(lane_points[j], False)), np.sin(heading(lane_points[j], False))])
    reach = 0.45 * np.linalg.norm(p3 - p0)
    successors[i].append(len(lane_points))
    successors.append([j])
    lane_points.append(resample(_bezier(np.stack([p0, p0 + reach * d0, p3 - reach * d3, p3])), num_p))
    lane_edge.append(-1)
    lane_from.append(lane_to[i])
    lane_to.append(lane_to[i])
    lane_k.append(lane_k[j])
    lane_n.append(lane_n[j])
    lane_turn.append(turn)
    lane_source.append(i)

  for i in range(num_road_lanes):
    node = lane_to[i]
    for j in range(num_road_lanes):
      if lane_from[j] != node or lane_edge[j] == lane_edge[i]:
        continue
      angle = (heading(lane_points[j], False) - heading(lane_points[i], True) + np.pi) % (2 * np.pi) - np.pi
      ni, nj, ki, kj = lane_n[i], lane_n[j], lane_k[i], lane_k[j]
      if len(incident[node]) == 2:
        turn, ok = LANEFOLLOW, kj == ki
      elif abs(angle) < np.pi / 4:
        turn, ok = STRAIGHT, kj == ki
      elif angle > 0:
        turn, ok = LEFT, ki == 0 and kj == 0
      else:
        turn, ok = RIGHT, ki == ni - 1 and kj == nj - 1
      if ok:
        make_connector(i, j, turn)
  # A lane left without a way out (e.g. lane 1 going straight into a one-lane road) merges into the outer lane.
  # It takes the straightest road, so it only ever merges with that road's own straight connector.
  for i in range(num_road_lanes):
    if not successors[i]:
      options = [j for j in range(num_road_lanes)
                 if lane_from[j] == lane_to[i] and lane_edge[j] != lane_edge[i] and lane_k[j] == lane_n[j] - 1]
      turn_angle = [abs((heading(lane_points[j], False) - heading(lane_points[i], True) + np.pi) % (2 * np.pi) - np.pi)
                    for j in options]
      make_connector(i, options[int(np.argmin(turn_angle))], LANEFOLLOW)
  assert all(successors[i] for i in range(num_road_lanes)), "a road lane has no way out of its junction"
  num_lanes = len(lane_points)
  points = np.stack(lane_points).astype(np.float32)  # [L, P, 2]
  cumlen = np.stack([cumulative_length(p) for p in points]).astype(np.float32)
  is_junction = np.arange(num_lanes) >= num_road_lanes
  limits = np.array([config.wide_road_speed_limit if lane_n[i] == 2 else config.road_speed_limit for i in range(num_lanes)])
  curve_limit = np.sqrt(config.turn_lateral_accel / np.maximum([max_curvature(p) for p in points], 1e-6))
  speed_limit = np.minimum(limits, np.maximum(curve_limit, 3.0))

  # Traffic lights: incoming road lanes of junctions with >= 3 roads.
  light = -np.ones(num_lanes, np.int32)
  light_rows = []
  offsets = rng.uniform(0, 1, len(nodes))
  slot_time = config.traffic.green_s + config.traffic.yellow_s + config.traffic.all_red_s
  for i in range(num_road_lanes):
    node = lane_to[i]
    arms = sorted(incident[node])
    if len(arms) < 3:
      continue
    light[i] = len(light_rows)
    light_rows.append((*lane_points[i][-1], heading(lane_points[i], True), 0.5 * w, arms.index(lane_edge[i]), len(arms),
                       offsets[node] * len(arms) * slot_time))
  light_rows = np.array(light_rows, np.float64).reshape(-1, 7)
  lights = TrafficLights(
      position=light_rows[:, :2].astype(np.float32),
      direction=light_rows[:, 2].astype(np.float32),
      half_width=light_rows[:, 3].astype(np.float32),
      slot=light_rows[:, 4].astype(np.int32),
      num_slots=light_rows[:, 5].astype(np.int32),
      offset=light_rows[:, 6].astype(np.float32),
      valid=np.ones(len(light_rows), bool),
  )

  # Ground map.
  extent = 2 * (config.map_margin_m + config.jitter_fraction * config.block_m) + (np.array(config.grid_size) - 1) * config.block_m
  res = config.raster_resolution_m
  origin = np.array([-4.0, -4.0])
  shape = np.ceil((extent + 8.0) / res).astype(int)
  raster = np.zeros((shape[1], shape[0]), np.uint8)
  for e in range(len(edges)):
    _paint_band(raster, origin, res, full_centrelines[e], lanes_per_dir[e] * w + sw, GROUND_SIDEWALK)
  for n in range(len(nodes)):
    _paint_disc(raster, origin, res, nodes[n], radius[n] + sw - 1.0, GROUND_SIDEWALK)
  for e in range(len(edges)):
    _paint_band(raster, origin, res, full_centrelines[e], lanes_per_dir[e] * w, GROUND_ROAD)
  for i in range(num_road_lanes, num_lanes):
    _paint_band(raster, origin, res, points[i], 0.5 * w + 0.3, GROUND_ROAD)
  for e in range(len(edges)):
    centre = centrelines[e]
    _paint_band(raster, origin, res, centre, 0.2, GROUND_MARKING)
    if lanes_per_dir[e] == 2:
      normals = left_normals(centre)
      for side in (-1.0, 1.0):
        _paint_band(raster, origin, res, centre + side * w * normals, 0.12, GROUND_MARKING, dash=3.0)
  for i in np.flatnonzero(light >= 0):
    end, h = points[i][-1], heading(points[i], True)
    across = np.array([-np.sin(h), np.cos(h)]) * 0.5 * w
    _paint_band(raster, origin, res, np.stack([end - across, end + across]) - 0.3 * np.array([np.cos(h), np.sin(h)]),
                0.25, GROUND_MARKING)

  # Sidewalks (pairs) and the walls behind them.
  side_points, partner, statics = [], [], []
  for e in range(len(edges)):
    centre, normals = centrelines[e], left_normals(centrelines[e])
    offset = lanes_per_dir[e] * w + 0.5 * sw
    partner += [len(side_points) + 1, len(side_points)]
    side_points += [centre + offset * normals, centre - offset * normals]
    cum = cumulative_length(centre)
    inner = (cum > 3.0) & (cum < cum[-1] - 3.0)
    chunks = np.array_split(np.flatnonzero(inner), 4)
    for side in (1.0, -1.0):
      wall_line = centre + side * (offset + 0.5 * sw + 1.25) * normals
      for chunk in chunks:
        if len(chunk) < 2:
          continue
        a, b = wall_line[chunk[0]], wall_line[chunk[-1]]
        statics.append((*(0.5 * (a + b)), np.arctan2(*(b - a)[::-1]), 0.5 * np.linalg.norm(b - a), 0.25, WALL))
  lo, hi = np.zeros(2), extent
  for center, half, yaw in (((extent[0] / 2, -1.0), (extent[0] / 2 + 2, 1.0), 0.0), ((extent[0] / 2, extent[1] + 1.0), (extent[0] / 2 + 2, 1.0), 0.0),
                            ((-1.0, extent[1] / 2), (extent[1] / 2 + 2, 1.0), np.pi / 2), ((extent[0] + 1.0, extent[1] / 2), (extent[1] / 2 + 2, 1.0), np.pi / 2)):
    statics.append((*center, yaw, *half, WALL))
  taken = raster.copy()  # the ground map plus the buildings placed so far
  for _ in range(int(extent[0] * extent[1] / 150.0)):
    center = rng.uniform(lo + 8, hi - 8)
    half = rng.uniform(4.0, 9.0, 2)
    yaw = rng.uniform(-0.15, 0.15)
    if _box_footprint_free(taken, origin, res, center, yaw, half):
      statics.append((*center, yaw, *half, BUILDING))
      _paint_band(taken, origin, res, np.stack([center, center + 1e-3]), float(np.hypot(*half)), 255)
  statics = np.array(statics, np.float64)
  obstacles = StaticObstacles(
      center=statics[:, :2].astype(np.float32),
      yaw=statics[:, 2].astype(np.float32),
      half_extent=statics[:, 3:5].astype(np.float32),
      kind=statics[:, 5].astype(np.int32),
      valid=np.ones(len(statics), bool),
  )
  sidewalks = Sidewalks(points=np.stack(side_points).astype(np.float32), partner=np.array(partner, np.int32),
                        valid=np.ones(len(side_points), bool))

  # NPC spawn points on road lanes.
  spawn_lane, spawn_s = [], []
  for i in range(num_road_lanes):
    for s in np.arange(6.0, cumlen[i, -1] - 6.0, config.traffic.spawn_spacing_m):
      spawn_lane.append(i)
      spawn_s.append(s)
  spawns = SpawnPoints(lane=np.array(spawn_lane, np.int32), s=np.array(spawn_s, np.float32), valid=np.ones(len(spawn_s), bool))

  max_successors = max(len(s) for s in successors)
  succ = -np.ones((num_lanes, max_successors), np.int32)
  for i, s in enumerate(successors):
    succ[i, :len(s)] = s
  lanes = LaneGraph(
      points=points, cumlen=cumlen, length=cumlen[:, -1].copy(), successors=succ,
      num_successors=np.array([len(s) for s in successors], np.int32), speed_limit=speed_limit.astype(np.float32),
      is_junction=is_junction, turn=np.array(lane_turn, np.int32), light=light, node=np.array(lane_to, np.int32),
      approach=np.array([sorted(incident[lane_to[i]]).index(lane_edge[lane_source[i]]) for i in range(num_lanes)], np.int32),
      valid=np.ones(num_lanes, bool),
  )
  routes = routes_lib.build_routes(config, lanes, lane_edge=np.array(lane_edge), lane_k=np.array(lane_k),
                                   lane_n=np.array(lane_n), rng=rng)
  return Town(lanes=lanes, lights=lights, statics=obstacles, sidewalks=sidewalks, spawns=spawns, routes=routes,
              raster=raster, origin=origin.astype(np.float32),
              bounds=np.array([0.0, 0.0, extent[0], extent[1]], np.float32))


@functools.lru_cache(maxsize=8)
def build_towns(config: WorldConfig) -> Town:
  """All `config.num_towns` towns, padded and stacked ([T, ...] jax arrays); the last num_eval_towns are held out."""
  return stack_towns([build_town(config, t) for t in range(config.num_towns)]).validate()
