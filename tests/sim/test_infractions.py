"""Infractions: red-light stop vs run, collisions with the repeat rule, solid walls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.sim import infractions, lights, traffic
from mfjax.sim.dynamics import EgoState

FULL_THROTTLE = jnp.array([0.0, 1.0, 0.0], jnp.float32)
FULL_BRAKE = jnp.array([0.0, 0.0, 1.0], jnp.float32)


@pytest.fixture(scope="module")
def run_constant(run_env):
  """STEPS steps of one constant action: (final state, (metrics, ego positions))."""

  def run(state, action):
    final, (metrics, worlds, _) = run_env(state, action, jnp.asarray(False))
    return final, (metrics, worlds.ego.position)

  return run


def _approach_red_light(env, jit_reset_to, distance_m, speed, phase="red"):
  """The ego `distance_m` before a stop line (front bumper), at `speed`, with the light in `phase`."""
  towns, config = env.towns, env.config
  k = 0
  light_of_lane = np.asarray(towns.lanes.light[k])
  lengths = np.asarray(towns.lanes.length[k])
  # A signalised lane on route 0, so the route is running when the ego crosses the line.
  route_lanes = np.asarray(towns.routes.lanes[k, 0])
  lane = int(next(l for l in route_lanes if l >= 0 and light_of_lane[l] >= 0 and lengths[l] > distance_m + 10))
  g = int(light_of_lane[lane])
  front = config.ego.rear_axle_to_center_m + 0.5 * config.ego.length_m
  xy, heading = traffic.lane_pose(towns, k, jnp.asarray(lane), jnp.asarray(lengths[lane] - distance_m - front))
  route_points = np.asarray(towns.routes.points[k, 0, : int(towns.routes.num_points[k, 0])])
  index = int(np.argmin(np.linalg.norm(route_points - np.asarray(xy), axis=1)))
  slot, slots, offset = (int(towns.lights.slot[k, g]), int(towns.lights.num_slots[k, g]), float(towns.lights.offset[k, g]))
  clock = lights.red_window_start(slot, slots, offset, config) + 0.5
  if phase == "green":
    clock = lights.red_window_start(slot, slots, offset, config) - config.traffic.yellow_s - config.traffic.green_s + 0.5
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(k), jnp.int32(0))
  world = state.pipeline_state
  world = world.replace(ego=EgoState(position=xy, yaw=heading, speed=jnp.asarray(speed, jnp.float32)),
                        progress=world.progress.replace(index=jnp.int32(index)),
                        time=jnp.zeros((), jnp.float32), clock_offset=jnp.asarray(clock, jnp.float32),
                        vehicles=world.vehicles.replace(valid=jnp.zeros_like(world.vehicles.valid)))
  expected = int(lights.light_state(towns, k, jnp.asarray(clock), config, jnp.asarray([g]))[0])
  assert expected == (lights.RED if phase == "red" else lights.GREEN)
  return state.replace(pipeline_state=world), lane


def test_stopping_before_a_red_light_is_not_flagged(env, jit_reset_to, run_constant):
  state, lane = _approach_red_light(env, jit_reset_to, distance_m=12.0, speed=8.0)
  final, (metrics, _) = run_constant(state, FULL_BRAKE)
  assert float(np.sum(metrics["red_light"])) == 0
  assert float(final.pipeline_state.ego.speed) == 0.0


def test_running_a_red_light_is_flagged_once(env, jit_reset_to, run_constant):
  state, _ = _approach_red_light(env, jit_reset_to, distance_m=12.0, speed=8.0)
  final, (metrics, _) = run_constant(state, FULL_THROTTLE)
  assert float(np.sum(metrics["red_light"])) == 1
  assert int(final.pipeline_state.infractions.red_lights) == 1


def test_crossing_on_green_is_not_flagged(env, jit_reset_to, run_constant):
  state, _ = _approach_red_light(env, jit_reset_to, distance_m=12.0, speed=8.0, phase="green")
  _, (metrics, _) = run_constant(state, FULL_THROTTLE)
  assert float(np.sum(metrics["red_light"])) == 0


def test_repeat_collisions_with_one_actor_count_once_per_window():
  last = jnp.full(2, infractions.NEVER)
  counts = np.zeros(2)
  for step in range(200):  # 10 s at 20 Hz, actor 0 overlapping all the time, actor 1 never
    time = jnp.asarray(step * 0.05)
    hit, last = infractions.register(jnp.array([True, False]), last, time, 5.0)
    counts += np.asarray(hit)
  assert counts.tolist() == [2, 0]  # at t = 0 s and t = 5 s


def test_driving_into_a_parked_car_counts_one_collision(env, jit_reset_to, run_constant):
  state = jit_reset_to(jax.random.PRNGKey(3), jnp.int32(0), jnp.int32(0))
  world = state.pipeline_state
  valid = jnp.zeros_like(world.vehicles.valid).at[0].set(True)
  # Car 0 sits on the ego's first lane, 8 m ahead of its box, at rest; the ego (full throttle) drives through it
  # (no contact physics), overlapping it for well under 5 s: one registered collision.
  first_lane = world.progress.index * 0 + env.towns.routes.lanes[0, 0, 0]
  valid = jnp.zeros_like(world.vehicles.valid).at[0].set(True)
  vehicles = world.vehicles.replace(valid=valid, lane=world.vehicles.lane.at[0].set(first_lane),
                                    s=world.vehicles.s.at[0].set(8.0 + env.config.ego.length_m),
                                    speed=jnp.zeros_like(world.vehicles.speed), speed_factor=jnp.zeros_like(world.vehicles.speed))
  state = state.replace(pipeline_state=world.replace(vehicles=vehicles))
  final, (metrics, _) = run_constant(state, FULL_THROTTLE)
  assert int(final.pipeline_state.infractions.status) == infractions.RUNNING
  assert float(np.sum(metrics["collision_vehicle"])) == 1


def test_walls_are_solid(env, jit_reset_to, run_constant):
  state = jit_reset_to(jax.random.PRNGKey(4), jnp.int32(0), jnp.int32(0))
  world = state.pipeline_state
  bounds = np.asarray(env.towns.bounds[0])
  # Face the west perimeter wall from 10 m, at full throttle for 6 s.
  start = jnp.asarray([bounds[0] + 10.0, 0.5 * (bounds[1] + bounds[3])], jnp.float32)
  world = world.replace(ego=EgoState(position=start, yaw=jnp.asarray(np.pi, jnp.float32), speed=jnp.asarray(5.0, jnp.float32)))
  final, (_, positions) = run_constant(state.replace(pipeline_state=world), FULL_THROTTLE)
  # The ego ends pinned against the wall (speed 0), never past it.
  assert float(final.pipeline_state.ego.speed) == 0.0
  assert np.all(np.asarray(positions)[:, 0] >= bounds[0])
  half = jnp.array([0.5 * env.config.ego.length_m, 0.5 * env.config.ego.width_m])
  ego = final.pipeline_state.ego
  assert not bool(infractions.static_overlaps(env.towns, jnp.int32(0), ego.box_center(env.config), ego.yaw, half))
