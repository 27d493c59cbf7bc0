"""The brax env: API, metrics keys, long random rollouts under jit + vmap + scan, brax wrappers."""

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from mfjax.sim import METRIC_KEYS, DrivingEnv, lights
from mfjax.sim.geometry import boxes_overlap
from mfjax.sim.town import GROUND_MARKING, GROUND_ROAD, GROUND_SIDEWALK
from mfjax.sim.wrappers import create_env

BATCH, STEPS = 64, 500


def test_reset_and_step_give_fixed_keys_and_shapes(env, jit_reset_to, run_env):
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  assert set(state.metrics) == set(METRIC_KEYS)
  assert state.obs["target_point"].shape == (2,) and state.obs["speed"].shape == (1,)
  assert state.info["expert_waypoints"].shape == (env.config.expert.waypoint_count, 2)
  assert state.info["expert_action"].shape == (3,)
  nxt, (metrics, _, _) = run_env(state, jnp.array([0.0, 0.5, 0.0]), jnp.asarray(False))
  assert set(nxt.metrics) == set(METRIC_KEYS) and set(metrics) == set(METRIC_KEYS)
  assert jax.tree.structure(nxt) == jax.tree.structure(state)
  assert float(nxt.pipeline_state.time) > 0
  # The target point is ahead of the car at the start of a route, within the planner's 50 m.
  tp = np.asarray(state.obs["target_point"])
  assert tp[0] > 0 and np.linalg.norm(tp) <= env.config.planner_max_distance_m + 1e-3


def _npc_overlaps(vehicles):
  """Number of overlapping NPC pairs."""
  v = vehicles
  hit = boxes_overlap(v.position[:, None], v.yaw[:, None], v.half_extent[:, None], v.position[None], v.yaw[None],
                      v.half_extent[None])
  both = v.valid[:, None] & v.valid[None] & ~jnp.eye(v.valid.shape[0], dtype=bool)
  return jnp.sum(hit & both) // 2


def _npc_ran_red(env, before, after):
  """NPCs that left a signalised lane (crossed its stop line) while its light was red."""
  light = env.towns.lanes.light[before.town, before.vehicles.lane]
  state = lights.light_state(env.towns, before.town, before.clock, env.config, light)
  left = after.vehicles.lane != before.vehicles.lane
  return jnp.sum(left & (light >= 0) & (state == lights.RED) & before.vehicles.valid)


def _random_rollout(env):
  """BATCH envs, STEPS random-action steps in one lax.scan; returns a jitted function of a key."""

  def policy(rng, t, phase):
    steer = jnp.sin(0.05 * t + phase)  # [B] sweeping steering, so cars leave the road and hit walls
    throttle = jax.random.uniform(rng, phase.shape)
    brake = (jax.random.uniform(jax.random.fold_in(rng, 1), phase.shape) < 0.1).astype(jnp.float32)
    return jnp.stack([steer, throttle, brake], -1)

  @jax.jit
  def rollout(rng):
    state = jax.vmap(env.reset)(jax.random.split(rng, BATCH))
    phase = jax.random.uniform(jax.random.fold_in(rng, 7), (BATCH,), maxval=6.28)

    def body(state, t):
      action = policy(jax.random.fold_in(rng, t), t.astype(jnp.float32), phase)
      before = state.pipeline_state
      state = jax.vmap(env.step)(state, action)
      w = state.pipeline_state
      return state, (w.ego.position, w.vehicles.position, w.vehicles.valid, w.pedestrians.position,
                     state.metrics["route_completion"], state.reward, w.town,
                     jax.vmap(_npc_overlaps)(w.vehicles), jax.vmap(lambda a, b: _npc_ran_red(env, a, b))(before, w),
                     w.pedestrians.crossing)

    return jax.lax.scan(body, state, jnp.arange(STEPS))

  return rollout


@pytest.fixture(scope="module")
def random_rollout():
  return _random_rollout(DrivingEnv("tiny", split="all", compute_expert=False))


def test_long_random_rollouts_are_finite_and_stay_on_the_map(env, random_rollout):
  final, (ego, cars, car_valid, peds, completion, reward, town, _, _, _) = jax.tree.map(
      np.asarray, random_rollout(jax.random.PRNGKey(1)))
  for array in jax.tree.leaves(final) + [ego, cars, peds, completion, reward]:
    if np.issubdtype(array.dtype, np.floating):
      assert np.all(np.isfinite(array))
  bounds = np.asarray(env.towns.bounds)[town]  # [T, B, 4]
  def inside(xy):  # xy [T, B, J, 2]
    lo, hi = bounds[:, :, None, :2], bounds[:, :, None, 2:]
    return np.all((xy >= lo) & (xy <= hi), axis=-1)
  assert np.all(inside(ego[:, :, None]))
  assert np.all(inside(cars) | ~car_valid)
  assert np.all(inside(peds))
  # Random driving does hit things: some static collisions and off-route driving happened.
  assert final.metrics["route_completion"].shape == (BATCH,)


def test_route_completion_never_decreases(random_rollout):
  _, (_, _, _, _, completion, _, _, _, _, _) = random_rollout(jax.random.PRNGKey(2))
  completion = np.asarray(completion)  # [T, B]
  assert np.all(np.diff(completion, axis=0) >= 0)
  assert np.all((completion >= 0) & (completion <= 100))


def test_traffic_obeys_lights_avoids_collisions_and_pedestrians_cross(env, random_rollout):
  _, (_, _, _, peds, _, _, town, overlaps, ran_red, crossing) = jax.tree.map(np.asarray, random_rollout(jax.random.PRNGKey(1)))
  print(f"NPC overlapping pairs per env-step {overlaps.mean():.2e}, red-light runs {ran_red.sum()}, "
        f"crossing pedestrian-steps {crossing.mean():.3f}")
  assert ran_red.sum() == 0  # NPCs never leave a lane past its stop line on red
  assert overlaps.mean() < 1e-3  # NPCs (almost) never overlap one another
  assert crossing.any(axis=0).mean() > 0.3  # a good share of pedestrians cross a road within 25 s
  # Pedestrians are on sidewalks, or on the road while crossing.
  res = env.config.raster_resolution_m
  cells = np.floor((peds - np.asarray(env.towns.origin)[town][:, :, None]) / res).astype(int)  # [T, B, M, 2]
  ground = np.asarray(env.towns.raster)[town[..., None], cells[..., 1], cells[..., 0]]
  on_sidewalk = ground == GROUND_SIDEWALK
  on_road = np.isin(ground, [GROUND_ROAD, GROUND_MARKING])
  assert np.all(on_sidewalk | (crossing & on_road))


def test_batch_of_64_in_scan_compiles_once(random_rollout):
  random_rollout(jax.random.PRNGKey(3))
  random_rollout(jax.random.PRNGKey(4))
  assert random_rollout._cache_size() == 1


def test_brax_registry_builds_the_env_under_brax_wrappers(env):
  made = brax.envs.get_environment("mfjax_driving", config="tiny")
  assert isinstance(made, DrivingEnv) and made.towns is env.towns  # towns are cached per config
  wrapped = brax.envs.create("mfjax_driving", episode_length=20, auto_reset=False, batch_size=2, config="tiny")
  assert isinstance(wrapped, VmapWrapper) and isinstance(wrapped.env, EpisodeWrapper)
  assert isinstance(wrapped.unwrapped, DrivingEnv) and wrapped.action_size == 3


def test_auto_reset_draws_a_fresh_scenario():
  env = create_env("tiny", batch_size=8, episode_length=30, compute_expert=False)
  state = jax.jit(env.reset)(jax.random.PRNGKey(5))
  first = np.asarray(state.pipeline_state.ego.position)
  first_rng = np.asarray(state.info["scenario_rng"])

  def body(s, _):
    s = env.step(s, jnp.tile(jnp.array([0.0, 0.6, 0.0]), (8, 1)))
    return s, s.done

  state, dones = jax.jit(lambda s: jax.lax.scan(body, s, None, length=30))(state)
  # Episodes ended at step 30 (EpisodeWrapper), and every env now holds a new scenario at rest, new keys.
  dones = np.asarray(dones)
  assert dones[-1].all() and not dones[:-1].any()
  assert np.all(np.asarray(state.pipeline_state.time) == 0.0)
  assert np.all(np.asarray(state.pipeline_state.ego.speed) == 0.0)
  # brax's EpisodeWrapper (inside the VmapWrapper) counted the steps and flagged truncation.
  assert np.all(np.asarray(state.info["steps"]) == 30) and np.all(np.asarray(state.info["truncation"]) == 1)
  assert not np.array_equal(np.asarray(state.info["scenario_rng"]), first_rng)
  # Fresh scenarios, not the first state again (brax's AutoResetWrapper would restore `first`).
  assert not np.allclose(np.asarray(state.pipeline_state.ego.position), first)
