"""Pedestrians: walk along sidewalks, turn at their ends, and cross roads anywhere.

A pedestrian on sidewalk w sits at a continuous point index u in [0, P-1]
(position = linear interpolation of the polyline's points floor(u) and
floor(u) + 1) and walks in direction d = +-1 at speed c m/s:

    u' = u + d c dt / |p[i+1] - p[i]|,   reversing d at u = 0 and u = P-1.

Crossing: with hazard rate `pedestrian_cross_rate` (1/s) a walking pedestrian
starts to cross to the partner sidewalk (the two sidewalks of a road share
their point parametrisation, so point u faces point u), provided no vehicle
(ego included) is within CLEARANCE_M of the crossing's midpoint. Most
crossings are therefore away from junctions (jaywalking). While crossing,
position = A(u) + q (B(u) - A(u)) with q' = q + c dt / |B(u) - A(u)|; the
pedestrian waits (q' = q) while its next position lies in a moving vehicle's
path for the next YIELD_S s (in the vehicle frame: -l/2 - m < x < l/2 + m +
v YIELD_S, |y| < w/2 + m), or deeper inside a stopped vehicle's box grown by
STOPPED_MARGIN_M than it is now. A stopped car therefore never blocks a
pedestrian for good, and a pedestrian never steps in front of a car that
cannot stop. At q = 1 it walks on the partner sidewalk.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.sim import geometry
from mfjax.configs.world import WorldConfig
from mfjax.sim.town import Town

CLEARANCE_M = 18.0  # no crossing starts with a vehicle this close to its midpoint
YIELD_S = 3.0  # s, a crossing pedestrian does not step where a moving vehicle will be within this time
PATH_MARGIN_M = 1.0  # m, margin around a moving vehicle's path
STOPPED_MARGIN_M = 0.3  # m, pedestrians walk past stopped vehicles at this clearance
MOVING_SPEED = 0.3  # m/s


@flax.struct.dataclass
class Pedestrians:
  """Pedestrians of one env (M slots)."""

  sidewalk: jax.Array  # [M] int32
  u: jax.Array  # [M] continuous point index along the sidewalk, [0, P-1]
  direction: jax.Array  # [M] +1 or -1 along the sidewalk
  speed: jax.Array  # [M] m/s walking speed
  crossing: jax.Array  # [M] bool
  cross_progress: jax.Array  # [M] in [0, 1]
  valid: jax.Array  # [M] bool
  position: jax.Array  # [M, 2] m, world frame
  velocity: jax.Array  # [M, 2] m/s, world frame (last step)
  yaw: jax.Array  # [M] rad, walking direction


def sidewalk_point(towns: Town, k: jax.Array, sidewalk: jax.Array, u: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Point [M, 2] at parameter u [M] of each sidewalk [M], and the local segment length [M] m."""
  num_p = towns.sidewalks.points.shape[2]
  i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, num_p - 2)
  p0 = towns.sidewalks.points[k, sidewalk, i]
  p1 = towns.sidewalks.points[k, sidewalk, i + 1]
  f = jnp.clip(u - i, 0.0, 1.0)[..., None]
  return p0 + f * (p1 - p0), jnp.maximum(jnp.linalg.norm(p1 - p0, axis=-1), 1e-3)


def spawn_pedestrians(towns: Town, k: jax.Array, rng: jax.Array, config: WorldConfig) -> Pedestrians:
  """Pedestrians at random places of random sidewalks of town k, walking."""
  m = config.traffic.num_pedestrians
  rng_side, rng_u, rng_dir, rng_speed = jax.random.split(rng, 4)
  num_p = towns.sidewalks.points.shape[2]
  score = jnp.where(towns.sidewalks.valid[k], 0.0, -jnp.inf)
  sidewalk = jax.random.categorical(rng_side, score, shape=(m,)).astype(jnp.int32)
  u = jax.random.uniform(rng_u, (m,), maxval=num_p - 1.0)
  direction = jnp.where(jax.random.bernoulli(rng_dir, 0.5, (m,)), 1.0, -1.0)
  lo, hi = config.traffic.pedestrian_speed_range
  speed = jax.random.uniform(rng_speed, (m,), minval=lo, maxval=hi)
  position, _ = sidewalk_point(towns, k, sidewalk, u)
  return Pedestrians(sidewalk=sidewalk, u=u, direction=direction, speed=speed, crossing=jnp.zeros(m, bool),
                     cross_progress=jnp.zeros(m), valid=jnp.ones(m, bool), position=position,
                     velocity=jnp.zeros((m, 2)), yaw=jnp.zeros(m))


def step_pedestrians(peds: Pedestrians, towns: Town, k: jax.Array, vehicles: dict, rng: jax.Array,
                     config: WorldConfig) -> Pedestrians:
  """Advances the pedestrians one step.

  Args:
    vehicles: every vehicle including the ego: `position` [J, 2] (box
      centre), `yaw` [J], `half_extent` [J, 2], `speed` [J], `valid` [J].
  """
  dt = config.dt
  num_p = towns.sidewalks.points.shape[2]
  # Walking along the sidewalk.
  _, seg = sidewalk_point(towns, k, peds.sidewalk, peds.u)
  u_walk = peds.u + peds.direction * peds.speed * dt / seg
  direction = jnp.where(u_walk >= num_p - 1.0, -1.0, jnp.where(u_walk <= 0.0, 1.0, peds.direction))
  u_walk = jnp.clip(u_walk, 0.0, num_p - 1.0)
  u = jnp.where(peds.crossing, peds.u, u_walk)
  direction = jnp.where(peds.crossing, peds.direction, direction)

  # Crossing geometry at the current u.
  partner = towns.sidewalks.partner[k, peds.sidewalk]
  here, _ = sidewalk_point(towns, k, peds.sidewalk, u)
  there, _ = sidewalk_point(towns, k, partner, u)
  width = jnp.maximum(jnp.linalg.norm(there - here, axis=-1), 0.5)
  midpoint = 0.5 * (here + there)
  near = jnp.linalg.norm(midpoint[:, None] - vehicles["position"][None], axis=-1) < CLEARANCE_M  # [M, J]
  clear = ~jnp.any(near & vehicles["valid"][None], axis=1)
  start = (~peds.crossing) & clear & (jax.random.uniform(rng, peds.u.shape) < config.traffic.pedestrian_cross_rate * dt)
  crossing = peds.crossing | start
  progress = jnp.where(start, 0.0, peds.cross_progress)
  candidate = progress + peds.speed * dt / width
  next_xy = here + candidate[:, None] * (there - here)
  # Wait while the next position lies in a moving vehicle's path for the next YIELD_S seconds, or in
  # a stopped vehicle's box (grown by STOPPED_MARGIN_M).
  def local(xy):  # [M, 2] -> [M, J, 2] in every vehicle's frame
    return jax.vmap(lambda o, y: geometry.to_local(xy, o, y), out_axes=1)(vehicles["position"], vehicles["yaw"])

  rel, rel_now = local(next_xy), local(peds.position)
  half = vehicles["half_extent"][None]  # [1, J, 2]
  speed = vehicles["speed"][None]  # [1, J]
  reach = half[..., 0] + PATH_MARGIN_M + speed * YIELD_S
  in_path = (rel[..., 0] > -half[..., 0] - PATH_MARGIN_M) & (rel[..., 0] < reach) & (jnp.abs(rel[..., 1]) < half[..., 1] + PATH_MARGIN_M)
  # Depth inside the grown box of a stopped vehicle (> 0 inside); stepping deeper in is not allowed,
  # stepping out always is (so a pedestrian caught next to a car that stopped never deadlocks with it).
  depth = jnp.min(half + STOPPED_MARGIN_M - jnp.abs(rel), axis=-1)  # [M, J]
  depth_now = jnp.min(half + STOPPED_MARGIN_M - jnp.abs(rel_now), axis=-1)
  into_box = (depth > 0) & (depth > depth_now)
  blocked = jnp.where(speed > MOVING_SPEED, in_path, into_box) & vehicles["valid"][None]
  wait = jnp.any(blocked, axis=1) & crossing
  progress = jnp.where(crossing & ~wait, candidate, progress)
  done = crossing & (progress >= 1.0)
  sidewalk = jnp.where(done, partner, peds.sidewalk)
  progress = jnp.where(done, 0.0, progress)
  crossing = crossing & ~done
  on_sidewalk, _ = sidewalk_point(towns, k, sidewalk, u)
  position = jnp.where(crossing[:, None], here + progress[:, None] * (there - here), on_sidewalk)
  position = jnp.where(peds.valid[:, None], position, peds.position)
  velocity = (position - peds.position) / dt
  moving = jnp.linalg.norm(velocity, axis=-1) > 1e-3
  yaw = jnp.where(moving, jnp.arctan2(velocity[:, 1], velocity[:, 0]), peds.yaw)
  return peds.replace(sidewalk=sidewalk, u=u, direction=direction, crossing=crossing, cross_progress=progress,
                      position=position, velocity=velocity, yaw=yaw)
