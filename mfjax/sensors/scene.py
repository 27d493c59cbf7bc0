"""The scene the sensors see: fixed-size extruded primitives in the ego frame, and the ground map.

Every sensor in `mfjax.sensors` renders a `Scene`, not the simulator state
directly; `from_world.scene_from_world` builds one from `mfjax.sim`.

Frames and units:
  * ego frame = the vehicle frame of `mfjax.configs`: origin at the rear axle
    centre on the ground, x forward, y left, z up, metres, yaw in radians
    counter-clockwise from +x;
  * world frame: the town's frame (x east, y north); the scene keeps the
    ego's world pose only to look up the ground map.

Primitives are vertical extrusions of 2-D shapes between two heights above
the ground (z_range = (bottom, top), metres): oriented boxes (vehicles,
buildings, walls, traffic-light heads) and vertical cylinders (pedestrians,
poles). Slots with valid = False are padding and are never hit.

The ground map is static per town (like `mfjax.sim.town.Town`): it is passed
next to the scene, unbatched, and indexed with `scene.town`, so a batch of
scenes never copies a raster. Its cell convention is the sim's:
`classes[t, i, j]` is the cell whose centre is
origin[t] + ((j + 0.5) res, (i + 0.5) res) in the world frame (rows go with
y, columns with x); points outside the raster read as GROUND_OTHER.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

# Ground classes of the raster (same values as mfjax.sim.town.GROUND_*).
GROUND_OTHER, GROUND_ROAD, GROUND_SIDEWALK, GROUND_MARKING = 0, 1, 2, 3

# The paper's 7 camera semantic classes.
UNLABELED, VEHICLE, ROAD, RED_LIGHT, PEDESTRIAN, LANE_MARKING, SIDEWALK = range(7)
SEMANTIC_NAMES = ("unlabeled", "vehicle", "road", "red light", "pedestrian", "lane marking", "sidewalk")

# The 3 BEV classes.
BEV_OTHER, BEV_ROAD, BEV_LANE_MARKING = 0, 1, 2

# Materials of primitives: what a surface is (colour, semantic class, LiDAR reflectivity).
(MATERIAL_BUILDING, MATERIAL_WALL, MATERIAL_VEHICLE, MATERIAL_PEDESTRIAN, MATERIAL_POLE, MATERIAL_LIGHT_GREEN,
 MATERIAL_LIGHT_YELLOW, MATERIAL_LIGHT_RED) = range(8)
NUM_MATERIALS = 8

# Traffic-light states (same values as mfjax.sim.lights).
LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED = 0, 1, 2

# Lookup tables, indexed by material or ground class.
MATERIAL_SEMANTIC = np.array([UNLABELED, UNLABELED, VEHICLE, PEDESTRIAN, UNLABELED, UNLABELED, UNLABELED, RED_LIGHT], np.int32)
MATERIAL_REFLECTIVITY = np.array([0.5, 0.6, 0.8, 0.4, 0.6, 0.9, 0.9, 0.9], np.float32)  # LiDAR intensity scale
MATERIAL_EMISSIVE = np.array([0, 0, 0, 0, 0, 1, 1, 1], bool)  # lit heads ignore scene lighting
GROUND_SEMANTIC = np.array([UNLABELED, ROAD, SIDEWALK, LANE_MARKING], np.int32)
GROUND_BEV = np.array([BEV_OTHER, BEV_ROAD, BEV_OTHER, BEV_LANE_MARKING], np.int32)
GROUND_REFLECTIVITY = np.array([0.3, 0.25, 0.35, 0.8], np.float32)

# Size of one traffic-light head (a box): half depth, half width (m) and full height (m).
LIGHT_HEAD_HALF_EXTENT = (0.2, 0.25)
LIGHT_HEAD_HEIGHT_M = 0.9
LIGHT_COLOURS = np.array([[0.15, 1.0, 0.3], [1.0, 0.85, 0.1], [1.0, 0.1, 0.05]], np.float32)  # green, yellow, red lamps


@flax.struct.dataclass
class Boxes:
  """Oriented boxes extruded between two heights."""

  center: jax.Array  # [K, 2] m, ego frame
  yaw: jax.Array  # [K] rad, ego frame, heading of the box's length axis
  half_extent: jax.Array  # [K, 2] m, half length (along yaw) and half width
  z_range: jax.Array  # [K, 2] m above ground, (bottom, top)
  material: jax.Array  # [K] int32 MATERIAL_*
  colour: jax.Array  # [K, 3] float32 albedo in [0, 1]
  valid: jax.Array  # [K] bool

  @property
  def size(self) -> int:
    return self.center.shape[-2]


@flax.struct.dataclass
class Cylinders:
  """Vertical cylinders extruded between two heights."""

  center: jax.Array  # [C, 2] m, ego frame
  radius: jax.Array  # [C] m
  z_range: jax.Array  # [C, 2] m above ground, (bottom, top)
  material: jax.Array  # [C] int32 MATERIAL_*
  colour: jax.Array  # [C, 3] float32 albedo in [0, 1]
  valid: jax.Array  # [C] bool


@flax.struct.dataclass
class LightHeads:
  """Traffic-light heads: boxes of LIGHT_HEAD_* size whose colour is their state."""

  position: jax.Array  # [G, 2] m, ego frame, centre of the head
  yaw: jax.Array  # [G] rad, ego frame, the direction the lamps face
  height: jax.Array  # [G] m above ground of the head's centre
  state: jax.Array  # [G] int32 LIGHT_GREEN / LIGHT_YELLOW / LIGHT_RED
  valid: jax.Array  # [G] bool


@flax.struct.dataclass
class GroundMap:
  """Semantic ground rasters of all towns (static data; pass unbatched). Build with `make_ground_map`."""

  classes: jax.Array  # [T, H, X] uint8 GROUND_* classes, rows go with world y, columns with x
  origin: jax.Array  # [T, 2] m, world position of each raster's lower-left corner
  coarse: jax.Array  # [T, H / 2, X / 2] uint8, 2 x 2 pooled classes (see `pool_ground`), for BEV labels
  resolution: float = flax.struct.field(pytree_node=False, default=0.25)  # m, side of one cell of `classes`


def pool_ground(classes: jax.Array) -> jax.Array:
  """2 x 2 pooling of ground rasters [T, H, X] -> [T, H / 2, X / 2] (odd edges dropped).

  A pooled cell is marking if any of its 4 cells is, else road if at least 2
  are road, else sidewalk if at least 2 are sidewalk, else other: thin lane
  markings survive the coarser grid.
  """
  t, h, x = classes.shape
  blocks = jnp.asarray(classes)[:, : h // 2 * 2, : x // 2 * 2].reshape(t, h // 2, 2, x // 2, 2)
  count = lambda c: jnp.sum((blocks == c).astype(jnp.int32), axis=(2, 4))  # noqa: E731
  marking, road, sidewalk = count(GROUND_MARKING), count(GROUND_ROAD), count(GROUND_SIDEWALK)
  pooled = jnp.where(marking > 0, GROUND_MARKING,
                     jnp.where(road >= 2, GROUND_ROAD, jnp.where(sidewalk >= 2, GROUND_SIDEWALK, GROUND_OTHER)))
  return pooled.astype(jnp.uint8)


def make_ground_map(classes, origin, resolution: float) -> GroundMap:
  """A `GroundMap` from rasters [T, H, X] (GROUND_* classes) and origins [T, 2] m, with its pooled copy."""
  classes = jnp.asarray(classes, jnp.uint8)
  return GroundMap(classes=classes, origin=jnp.asarray(origin, jnp.float32), coarse=pool_ground(classes),
                   resolution=float(resolution))


@flax.struct.dataclass
class Scene:
  """Everything the sensors see at one time step (add a batch axis with vmap)."""

  vehicles: Boxes  # [V] other vehicles (never the ego)
  obstacles: Boxes  # [O] buildings, walls and other static boxes
  cylinders: Cylinders  # [C] pedestrians and poles
  lights: LightHeads  # [G]
  ego_position: jax.Array  # [2] m, world frame, rear-axle centre (for the ground map)
  ego_yaw: jax.Array  # [] rad, world frame
  town: jax.Array  # [] int32, index into GroundMap.classes

  def validate(self) -> "Scene":
    """Checks field shapes (host side); returns self."""
    for group in (self.vehicles, self.obstacles):
      k = group.center.shape[-2]
      assert group.center.shape[-1] == 2 and group.yaw.shape[-1] == k, group.center.shape
      assert group.half_extent.shape[-2:] == (k, 2) and group.z_range.shape[-2:] == (k, 2)
      assert group.colour.shape[-2:] == (k, 3) and group.valid.shape[-1] == k
    c = self.cylinders.center.shape[-2]
    assert self.cylinders.radius.shape[-1] == c and self.cylinders.z_range.shape[-2:] == (c, 2)
    g = self.lights.position.shape[-2]
    assert self.lights.state.shape[-1] == g and self.lights.height.shape[-1] == g
    return self


def empty_boxes(size: int) -> Boxes:
  """`size` invalid box slots."""
  return Boxes(center=jnp.zeros((size, 2)), yaw=jnp.zeros(size), half_extent=jnp.ones((size, 2)),
               z_range=jnp.zeros((size, 2)), material=jnp.zeros(size, jnp.int32), colour=jnp.zeros((size, 3)),
               valid=jnp.zeros(size, bool))


def empty_cylinders(size: int) -> Cylinders:
  """`size` invalid cylinder slots."""
  return Cylinders(center=jnp.zeros((size, 2)), radius=jnp.ones(size), z_range=jnp.zeros((size, 2)),
                   material=jnp.zeros(size, jnp.int32), colour=jnp.zeros((size, 3)), valid=jnp.zeros(size, bool))


def empty_lights(size: int) -> LightHeads:
  """`size` invalid light slots."""
  return LightHeads(position=jnp.zeros((size, 2)), yaw=jnp.zeros(size), height=jnp.zeros(size),
                    state=jnp.zeros(size, jnp.int32), valid=jnp.zeros(size, bool))


def flat_ground(ground_class: int = GROUND_OTHER, size_m: float = 200.0, resolution: float = 0.5) -> GroundMap:
  """One town of uniform ground centred on the world origin (for tests and demos)."""
  cells = int(round(size_m / resolution))
  classes = jnp.full((1, cells, cells), ground_class, jnp.uint8)
  return make_ground_map(classes, jnp.full((1, 2), -0.5 * size_m), resolution)


def light_head_boxes(lights: LightHeads) -> Boxes:
  """The heads as boxes: material LIGHT_GREEN / YELLOW / RED by state."""
  g = lights.position.shape[-2]
  half = jnp.broadcast_to(jnp.asarray(LIGHT_HEAD_HALF_EXTENT, jnp.float32), (g, 2))  # [G, 2]
  bottom = lights.height - 0.5 * LIGHT_HEAD_HEIGHT_M  # [G]
  z_range = jnp.stack([bottom, bottom + LIGHT_HEAD_HEIGHT_M], axis=-1)  # [G, 2]
  material = MATERIAL_LIGHT_GREEN + jnp.clip(lights.state, 0, 2)  # [G]
  colour = jnp.asarray(LIGHT_COLOURS)[jnp.clip(lights.state, 0, 2)]  # [G, 3]
  return Boxes(center=lights.position, yaw=lights.yaw, half_extent=half, z_range=z_range,
               material=material.astype(jnp.int32), colour=colour, valid=lights.valid)



def ego_to_world(scene: Scene, xy: jax.Array) -> jax.Array:
  """Ego-frame points [..., 2] -> world frame [..., 2] (m)."""
  c, s = jnp.cos(scene.ego_yaw), jnp.sin(scene.ego_yaw)
  x = scene.ego_position[0] + c * xy[..., 0] - s * xy[..., 1]
  y = scene.ego_position[1] + s * xy[..., 0] + c * xy[..., 1]
  return jnp.stack([x, y], axis=-1)


def ground_classes(ground: GroundMap, scene: Scene, xy: jax.Array, coarse: bool = False) -> jax.Array:
  """Ground class (nearest cell) under ego-frame points.

  Args:
    ground: the towns' rasters; scene: gives the town and the ego's world pose.
    xy: [..., 2] m, ego frame.
    coarse: read the 2 x 2 pooled raster (cells of 2 * resolution) instead.

  Returns:
    [...] int32 GROUND_* classes; GROUND_OTHER outside the raster (or NaN).
  """
  origin = ground.origin[scene.town]  # [2]
  # Per-frame pose terms, stored once (XLA would otherwise recompute the trig for every point).
  pose = jnp.stack([jnp.cos(scene.ego_yaw), jnp.sin(scene.ego_yaw), scene.ego_position[0] - origin[0],
                    scene.ego_position[1] - origin[1]])
  c, s, ox, oy = (x for x in jnp.min(jnp.stack([pose, jnp.full_like(pose, jnp.inf)]), axis=0))
  wx = ox + c * xy[..., 0] - s * xy[..., 1]  # [...] m from the raster corner
  wy = oy + s * xy[..., 0] + c * xy[..., 1]  # [...]
  raster = ground.coarse if coarse else ground.classes
  resolution = ground.resolution * (2.0 if coarse else 1.0)
  col = jnp.floor(wx / resolution)
  row = jnp.floor(wy / resolution)
  rows, cols = raster.shape[-2], raster.shape[-1]
  inside = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)  # False for NaN
  row = jnp.where(inside, row, 0).astype(jnp.int32)
  col = jnp.where(inside, col, 0).astype(jnp.int32)
  flat = raster.reshape(raster.shape[0], rows * cols)  # [T, H*X], a view
  value = flat[scene.town, row * cols + col]  # [...]
  return jnp.where(inside, value.astype(jnp.int32), GROUND_OTHER)


def make_scene(vehicles=(), obstacles=(), cylinders=(), lights=(), sizes=(8, 8, 8, 4), ego_position=(0.0, 0.0),
               ego_yaw=0.0, town=0) -> Scene:
  """Host-side scene builder for tests and demos (numpy in, jax arrays out).

  Args:
    vehicles: rows (x, y, length, width, yaw[, height]) in the ego frame (m, rad); height 1.5 m by default.
    obstacles: rows (x, y, length, width, yaw, height[, material]); MATERIAL_BUILDING by default.
    cylinders: rows (x, y, radius, height[, material]); MATERIAL_PEDESTRIAN by default.
    lights: rows (x, y, yaw, height, state).
    sizes: slots (vehicles, obstacles, cylinders, lights); unused slots are invalid.
  """
  nv, no, nc, nl = sizes

  def boxes(rows, size, default_height, default_material, palette):
    out = jax.tree.map(np.asarray, empty_boxes(size))
    out = {f: np.array(getattr(out, f)) for f in ("center", "yaw", "half_extent", "z_range", "material", "colour", "valid")}
    for i, row in enumerate(rows):
      row = list(row)
      height = row[5] if len(row) > 5 else default_height
      material = int(row[6]) if len(row) > 6 else default_material
      out["center"][i] = row[:2]
      out["half_extent"][i] = (0.5 * row[2], 0.5 * row[3])
      out["yaw"][i] = row[4]
      out["z_range"][i] = (0.0, height)
      out["material"][i] = material
      out["colour"][i] = palette[i % len(palette)]
      out["valid"][i] = True
    return Boxes(**{k: jnp.asarray(v) for k, v in out.items()})

  vehicle_palette = [(0.1, 0.25, 0.7), (0.75, 0.1, 0.1), (0.85, 0.85, 0.85)]
  building_palette = [(0.55, 0.35, 0.28), (0.62, 0.58, 0.52)]
  vehicle_boxes = boxes(vehicles, nv, 1.5, MATERIAL_VEHICLE, vehicle_palette)
  obstacle_boxes = boxes(obstacles, no, 10.0, MATERIAL_BUILDING, building_palette)
  cyl = {f: np.array(getattr(empty_cylinders(nc), f)) for f in ("center", "radius", "z_range", "material", "colour", "valid")}
  for i, row in enumerate(cylinders):
    cyl["center"][i] = row[:2]
    cyl["radius"][i] = row[2]
    cyl["z_range"][i] = (0.0, row[3])
    cyl["material"][i] = int(row[4]) if len(row) > 4 else MATERIAL_PEDESTRIAN
    cyl["colour"][i] = (0.8, 0.3, 0.1)
    cyl["valid"][i] = True
  lit = {f: np.array(getattr(empty_lights(nl), f)) for f in ("position", "yaw", "height", "state", "valid")}
  for i, row in enumerate(lights):
    lit["position"][i] = row[:2]
    lit["yaw"][i] = row[2]
    lit["height"][i] = row[3]
    lit["state"][i] = int(row[4])
    lit["valid"][i] = True
  return Scene(vehicles=vehicle_boxes, obstacles=obstacle_boxes,
               cylinders=Cylinders(**{k: jnp.asarray(v) for k, v in cyl.items()}),
               lights=LightHeads(**{k: jnp.asarray(v) for k, v in lit.items()}),
               ego_position=jnp.asarray(ego_position, jnp.float32), ego_yaw=jnp.asarray(ego_yaw, jnp.float32),
               town=jnp.asarray(town, jnp.int32))
