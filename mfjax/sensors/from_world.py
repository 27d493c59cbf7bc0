"""Adapter: `mfjax.sim` world state -> `Scene` (ego frame) and the towns' `GroundMap`.

Written against the sim API (`WorldState`, `Town`, `lights.light_state`).
What the sim provides and how it becomes primitives:
  * NPC vehicles (`world.vehicles`: box centre, yaw, length, width): boxes
    0 to VEHICLE_HEIGHT_M, a colour per slot;
  * static obstacles (`towns.statics`: BUILDING / WALL boxes): buildings get a
    height of 6 to 24 m and a colour hashed from their index, walls
    WALL_HEIGHT_M; the sim has no heights, so these are the adapter's;
  * pedestrians (`world.pedestrians.position`): cylinders of radius
    pedestrian_size_m / 2, PEDESTRIAN_HEIGHT_M tall;
  * traffic lights (`towns.lights`: stop-line centre, driving direction, half
    lane width; state from `lights.light_state`): a head facing the
    approaching traffic, LIGHT_HEAD_CENTRE_M high, just right of the lane
    at the stop line, on a pole (a thin cylinder). The sim has no light
    poles or heads, so their placement is the adapter's.
Only the nearest `SceneBudget` primitives of each kind are kept (distance
from the ego's rear axle to the primitive's footprint), so the scene has a
fixed size however big the town is. The ego itself is never in the scene.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sensors.scene import (MATERIAL_BUILDING, MATERIAL_PEDESTRIAN, MATERIAL_POLE, MATERIAL_VEHICLE, MATERIAL_WALL,
                                 Boxes, Cylinders, GroundMap, LightHeads, Scene, make_ground_map)
from mfjax.sim import lights as lights_lib
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import BUILDING, Town
from mfjax.sim.world import WorldState

VEHICLE_HEIGHT_M = 1.5
WALL_HEIGHT_M = 2.5
BUILDING_HEIGHT_RANGE_M = (6.0, 24.0)
PEDESTRIAN_HEIGHT_M = 1.8
LIGHT_HEAD_CENTRE_M = 3.2
LIGHT_SIDE_OFFSET_M = 0.4  # head beyond the lane's right edge
POLE_RADIUS_M = 0.12

VEHICLE_PALETTE = np.array([[0.75, 0.1, 0.1], [0.1, 0.25, 0.7], [0.85, 0.85, 0.85], [0.1, 0.1, 0.12], [0.55, 0.55, 0.6],
                            [0.9, 0.7, 0.1], [0.15, 0.5, 0.25], [0.45, 0.2, 0.55]], np.float32)
BUILDING_PALETTE = np.array([[0.55, 0.35, 0.28], [0.62, 0.58, 0.52], [0.45, 0.45, 0.48], [0.7, 0.64, 0.5],
                             [0.5, 0.42, 0.38], [0.35, 0.38, 0.42]], np.float32)
WALL_COLOUR = np.array([0.42, 0.4, 0.38], np.float32)
CLOTHES_PALETTE = np.array([[0.8, 0.3, 0.1], [0.2, 0.3, 0.8], [0.9, 0.8, 0.2], [0.3, 0.7, 0.4], [0.85, 0.2, 0.6]],
                           np.float32)
POLE_COLOUR = np.array([0.3, 0.3, 0.32], np.float32)


@dataclasses.dataclass(frozen=True)
class SceneBudget:
  """How many primitives of each kind a scene keeps (the nearest ones)."""

  vehicles: int = 24
  obstacles: int = 48
  pedestrians: int = 16
  lights: int = 12


def ground_map(towns: Town, world_config: WorldConfig) -> GroundMap:
  """The stacked towns' ground rasters (classes [T, H, X], origin [T, 2]).

  The towns are static data, so inside `jit` this is evaluated at trace time
  (`ensure_compile_time_eval`) instead of being staged out: XLA would
  otherwise constant-fold the raster pooling for tens of seconds per compile.
  """
  with jax.ensure_compile_time_eval():
    return make_ground_map(towns.raster, towns.origin, world_config.raster_resolution_m)


def _to_ego(xy: jax.Array, position: jax.Array, yaw: jax.Array) -> jax.Array:
  """Points xy [..., 2] into the frame at position [..., 2] (broadcastable) with heading yaw."""
  position = jnp.reshape(position, (1,) * (xy.ndim - position.ndim) + position.shape)
  d = xy - position
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _box_distance(point: jax.Array, center: jax.Array, yaw: jax.Array, half: jax.Array) -> jax.Array:
  """[K] m from point [2] to boxes (center [K, 2], yaw [K], half [K, 2]); 0 inside."""
  local = _to_ego(point[None, :], center, yaw)  # [K, 2]
  return jnp.linalg.norm(jnp.maximum(jnp.abs(local) - half, 0.0), axis=-1)


def _nearest(distance: jax.Array, valid: jax.Array, count: int) -> tuple[jax.Array, jax.Array]:
  """Indices of the `count` nearest valid entries and whether each is valid (padded when fewer)."""
  score = jnp.where(valid, -distance, -jnp.inf)
  if score.shape[0] < count:
    score = jnp.pad(score, (0, count - score.shape[0]), constant_values=-jnp.inf)
  best, index = jax.lax.top_k(score, count)
  index = jnp.minimum(index, distance.shape[0] - 1)
  return index, jnp.isfinite(best)


def _hash01(index: jax.Array, salt: int) -> jax.Array:
  """Deterministic pseudo-random [0, 1) per integer index."""
  x = (index.astype(jnp.uint32) + jnp.uint32(salt)) * jnp.uint32(0x9E3779B1)
  x = (x ^ (x >> 15)) * jnp.uint32(0x2C1B3C6D)
  x = x ^ (x >> 12)
  return (x >> 8).astype(jnp.float32) / float(1 << 24)


def scene_from_world(world: WorldState, towns: Town, world_config: WorldConfig, budget: SceneBudget = SceneBudget()) -> Scene:
  """The ego-frame `Scene` of one env (jittable; vmap over `world` with `towns` unbatched).

  Args:
    world: one env's state; towns: the stacked towns, indexed with world.town.
    world_config: sizes (pedestrian size, raster resolution) and light timing.
    budget: primitives kept per kind.
  """
  k = world.town
  ego_xy, ego_yaw = world.ego.position, world.ego.yaw

  # Vehicles.
  veh = world.vehicles
  half = veh.half_extent  # [N, 2]
  idx, ok = _nearest(_box_distance(ego_xy, veh.position, veh.yaw, half), veh.valid, budget.vehicles)
  vehicles = Boxes(
      center=_to_ego(veh.position[idx], ego_xy, ego_yaw), yaw=veh.yaw[idx] - ego_yaw, half_extent=half[idx],
      z_range=jnp.broadcast_to(jnp.asarray([0.0, VEHICLE_HEIGHT_M]), (budget.vehicles, 2)),
      material=jnp.full(budget.vehicles, MATERIAL_VEHICLE, jnp.int32),
      colour=jnp.asarray(VEHICLE_PALETTE)[idx % len(VEHICLE_PALETTE)], valid=ok)

  # Static obstacles.
  st = towns.statics
  center, yaw, half, kind = st.center[k], st.yaw[k], st.half_extent[k], st.kind[k]  # [O, ...]
  idx, ok = _nearest(_box_distance(ego_xy, center, yaw, half), st.valid[k], budget.obstacles)
  is_building = kind[idx] == BUILDING
  lo, hi = BUILDING_HEIGHT_RANGE_M
  top = jnp.where(is_building, lo + (hi - lo) * _hash01(idx, 1), WALL_HEIGHT_M)
  shade = jnp.asarray(BUILDING_PALETTE)[jnp.floor(_hash01(idx, 2) * len(BUILDING_PALETTE)).astype(jnp.int32)]
  obstacles = Boxes(
      center=_to_ego(center[idx], ego_xy, ego_yaw), yaw=yaw[idx] - ego_yaw, half_extent=half[idx],
      z_range=jnp.stack([jnp.zeros_like(top), top], axis=-1),
      material=jnp.where(is_building, MATERIAL_BUILDING, MATERIAL_WALL).astype(jnp.int32),
      colour=jnp.where(is_building[:, None], shade, jnp.asarray(WALL_COLOUR)[None, :]), valid=ok)

  # Traffic lights: heads and poles.
  lt = towns.lights
  state = lights_lib.light_state(towns, k, world.clock, world_config)  # [G]
  direction = lt.direction[k]  # [G]
  right = jnp.stack([jnp.sin(direction), -jnp.cos(direction)], axis=-1)  # [G, 2]
  head_xy = lt.position[k] + (lt.half_width[k] + LIGHT_SIDE_OFFSET_M)[:, None] * right  # [G, 2] world
  idx, ok_lights = _nearest(jnp.linalg.norm(head_xy - ego_xy[None, :], axis=-1), lt.valid[k], budget.lights)
  head_ego = _to_ego(head_xy[idx], ego_xy, ego_yaw)  # [Gk, 2]
  lights = LightHeads(position=head_ego, yaw=direction[idx] + jnp.pi - ego_yaw,
                      height=jnp.full(budget.lights, LIGHT_HEAD_CENTRE_M), state=state[idx], valid=ok_lights)

  # Pedestrians and poles as cylinders.
  peds = world.pedestrians
  idx, ok = _nearest(jnp.linalg.norm(peds.position - ego_xy[None, :], axis=-1), peds.valid, budget.pedestrians)
  radius = 0.5 * world_config.traffic.pedestrian_size_m
  pole_top = LIGHT_HEAD_CENTRE_M - 0.45
  cylinders = Cylinders(
      center=jnp.concatenate([_to_ego(peds.position[idx], ego_xy, ego_yaw), head_ego], axis=0),
      radius=jnp.concatenate([jnp.full(budget.pedestrians, radius), jnp.full(budget.lights, POLE_RADIUS_M)]),
      z_range=jnp.concatenate([jnp.broadcast_to(jnp.asarray([0.0, PEDESTRIAN_HEIGHT_M]), (budget.pedestrians, 2)),
                               jnp.broadcast_to(jnp.asarray([0.0, pole_top]), (budget.lights, 2))], axis=0),
      material=jnp.concatenate([jnp.full(budget.pedestrians, MATERIAL_PEDESTRIAN, jnp.int32),
                                jnp.full(budget.lights, MATERIAL_POLE, jnp.int32)]),
      colour=jnp.concatenate([jnp.asarray(CLOTHES_PALETTE)[idx % len(CLOTHES_PALETTE)],
                              jnp.broadcast_to(jnp.asarray(POLE_COLOUR), (budget.lights, 3))], axis=0),
      valid=jnp.concatenate([ok, ok_lights]))

  return Scene(vehicles=vehicles, obstacles=obstacles, cylinders=cylinders, lights=lights, ego_position=ego_xy,
               ego_yaw=ego_yaw, town=jnp.asarray(k, jnp.int32))
