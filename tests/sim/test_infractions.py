"""Infractions: red light (RunningRedLightTest), route deviation (InRouteTest), RC snap, collisions and solid walls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic_road import ROUTE_LENGTH, path, synthetic_town

from mfjax.sim import collisions, infractions, lights, traffic
from mfjax.configs.world import get_world_config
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
  if phase == "yellow":
    clock = lights.red_window_start(slot, slots, offset, config) - config.traffic.yellow_s + 0.05
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(k), jnp.int32(0))
  world = state.pipeline_state
  world = world.replace(ego=EgoState(position=xy, yaw=heading, speed=jnp.asarray(speed, jnp.float32)),
                        progress=world.progress.replace(index=jnp.int32(index)),
                        time=jnp.zeros((), jnp.float32), clock_offset=jnp.asarray(clock, jnp.float32),
                        vehicles=world.vehicles.replace(valid=jnp.zeros_like(world.vehicles.valid)))
  expected = int(lights.light_state(towns, k, jnp.asarray(clock), config, jnp.asarray([g]))[0])
  assert expected == {"red": lights.RED, "green": lights.GREEN, "yellow": lights.YELLOW}[phase]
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
  assert not bool(collisions.static_overlaps(env.towns, jnp.int32(0), ego.box_center(env.config), ego.yaw, half))


def test_crossing_on_yellow_is_not_flagged(env, jit_reset_to, run_constant):
  # Yellow for 2.95 s more; at full throttle from 8 m/s the tail segment is over the line within 2 s.
  state, _ = _approach_red_light(env, jit_reset_to, distance_m=12.0, speed=8.0, phase="yellow")
  final, (metrics, positions) = run_constant(state, FULL_THROTTLE)
  assert float(np.sum(metrics["red_light"])) == 0
  assert float(np.sum(metrics["driven_m"][:40])) > 12.0 + env.config.ego.length_m + 1.0  # the tail crossed in 2 s


def test_pushing_against_a_wall_for_over_5_s_counts_one_layout_collision(env, jit_reset_to, run_constant):
  # Beside route 0 (so the route keeps running: within 30 m of it), 2 m right of point 10, facing the roadside wall.
  state = jit_reset_to(jax.random.PRNGKey(4), jnp.int32(0), jnp.int32(0))
  world = state.pipeline_state
  points = np.asarray(env.towns.routes.points[0, 0])
  heading = np.arctan2(*(points[11] - points[10])[::-1])
  start = points[10] + 2.0 * np.array([np.sin(heading), -np.cos(heading)])
  world = world.replace(ego=EgoState(position=jnp.asarray(start, jnp.float32), yaw=jnp.asarray(heading - np.pi / 2, jnp.float32),
                                     speed=jnp.asarray(2.0, jnp.float32)),
                        vehicles=world.vehicles.replace(valid=jnp.zeros_like(world.vehicles.valid)))
  final, (metrics, _) = run_constant(state.replace(pipeline_state=world), FULL_THROTTLE)
  speeds = np.asarray(metrics["speed"])
  stopped = np.flatnonzero(speeds == 0.0)  # a step the wall stopped the ego (it keeps its pose, speed 0)
  # Pinned: stopped by the wall from the first second to the end (it inches on between stops, < 1.5 m/s), so the
  # sensor fires again and again for 5 s and more; the old "once per 5 s" rule would count 2.
  assert (stopped[-1] - stopped[0]) * env.config.dt > 5.0
  assert int(final.pipeline_state.infractions.status) == infractions.RUNNING
  assert np.all(speeds[stopped[0]:] < 1.5)
  # ... and then stays at speed 0: the blocked timer (and the controller's stuck counter) keeps counting.
  assert np.all(speeds[-80:] == 0.0)
  assert float(final.pipeline_state.infractions.stopped_s) >= 4.0 - 1e-3
  assert float(np.sum(metrics["collision_static"])) == 1  # CollisionTest: layout never sets last_id; 3 m rule
  assert int(final.pipeline_state.infractions.collisions_static) == 1


# ---------------------------------------------------------------- rules on the hand-built road (synthetic_road.py)

TINY = get_world_config("tiny")


@pytest.fixture(scope="module")
def crossed_at():
  town = synthetic_town()
  fn = jax.jit(lambda clock, center, yaw: infractions.red_lights_crossed(town, jnp.int32(0), clock, center, yaw, TINY)[0])
  return lambda clock, x, y=0.0, yaw=0.0: bool(fn(jnp.float32(clock), jnp.asarray([x, y], jnp.float32), jnp.float32(yaw)))


def test_red_light_tail_segment_boundaries(crossed_at):
  # Light: green [0, 10) s, yellow [10, 13) s, red [13, 29) s. The stop line is at x = 0 across y in [-1.4, 1.4]
  # (0.4 lane widths); the tail segment spans 0.8 * 2.45 = 1.96 m to 2.45 + 1 = 3.45 m behind the box centre.
  red, yellow, green = 20.0, 11.0, 5.0
  assert not crossed_at(red, 1.95) and crossed_at(red, 1.97)
  assert crossed_at(red, 3.44) and not crossed_at(red, 3.46)
  assert crossed_at(red, 2.5, y=1.35) and not crossed_at(red, 2.5, y=1.45)
  assert not crossed_at(yellow, 2.5) and not crossed_at(green, 2.5)
  assert not crossed_at(red, -2.5, yaw=np.pi)  # driving the other way: the lane's direction is not the ego's


def test_each_red_light_is_counted_once():
  crossed = jnp.asarray([False, True, False])
  count, last = infractions.register_red_lights(crossed, jnp.int32(-1))
  assert (int(count), int(last)) == (1, 1)
  count, last = infractions.register_red_lights(crossed, last)  # still over the line next step
  assert (int(count), int(last)) == (0, 1)


@pytest.fixture(scope="module")
def in_route_drive():
  """drive(positions [T, 2]) -> per-step (deviated [T] bool, index [T]) of InRouteTest on the 400 m straight route."""
  town = synthetic_town()
  steps = 1024

  @jax.jit
  def run(positions):
    start = infractions.InRouteState(index=jnp.int32(0), distance=jnp.float32(0.0), off_route_m=jnp.float32(0.0),
                                     in_safe_route=jnp.asarray(True))

    def body(state, p):
      state, deviated = infractions.update_in_route(state, town, jnp.int32(0), jnp.int32(0), p,
                                                    jnp.float32(ROUTE_LENGTH), TINY)
      return state, (deviated, state.index, state.off_route_m)
    return jax.lax.scan(body, start, positions)[1]

  def call(positions):
    padded = np.concatenate([positions, np.repeat(positions[-1:], steps - len(positions), 0)])
    return [np.asarray(x)[:len(positions)] for x in run(jnp.asarray(padded, jnp.float32))]

  return call


def test_deviation_at_29_m_is_not_and_at_31_m_is(in_route_drive):
  for offset, expected in ((29.0, False), (31.0, True)):
    deviated, _, _ = in_route_drive(path((0.0, 0.0), (50.0, 0.0), (50.0, offset)))
    assert bool(deviated.any()) == expected
    assert not deviated[:-int(2 * offset)].any()  # never before leaving the route


def test_route_passed_more_than_30_percent_off_the_safe_band_ends_it(in_route_drive):
  # 20 m beside the route (15 <= d < 30): ends once the metres passed there exceed 30 % of 400 m = 120 m.
  deviated, index, off_m = in_route_drive(path((0.0, 0.0), (0.0, 20.0), (300.0, 20.0)))
  first = int(np.argmax(deviated))
  assert deviated.any() and off_m[first] > 120.0 and off_m[first - 1] <= 120.0
  assert int(index[first]) == 121
  # 14 m beside it stays in the safe band: never ends.
  deviated, _, off_m = in_route_drive(path((0.0, 0.0), (0.0, 14.0), (390.0, 14.0)))
  assert not deviated.any() and float(off_m[-1]) == 0.0


def test_route_completion_snaps_only_above_99_percent_and_within_10_m():
  rc = lambda progress, length: float(infractions.route_completion(jnp.float32(progress), jnp.float32(length), TINY))  # noqa: E731
  assert rc(990.0, 1000.0) == pytest.approx(99.0)  # exactly 99 %: no snap
  assert rc(990.5, 1000.0) == 100.0
  assert rc(1990.0, 2000.0) == pytest.approx(99.5)  # exactly 10 m from the end: no snap
  assert rc(1990.5, 2000.0) == 100.0
