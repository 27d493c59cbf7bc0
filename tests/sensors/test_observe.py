"""The sim adapter, jit + vmap of a full sensor frame, and the env observation hook -> model batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.sensors import make_conditions, to_model_batch
from mfjax.sensors.bev_labels import bev_semantic_map
from mfjax.sensors.from_world import ground_map, scene_from_world
from mfjax.sensors.scene import BEV_OTHER, ego_to_world, make_scene
from mfjax.sim import DrivingEnv, get_world_config
from mfjax.sim import lights as lights_lib

# One xdist work unit with tests/test_integration.py: both drive the `tiny_sensor_env` programs (tests/conftest.py).
pytestmark = pytest.mark.work_unit("tiny_sensor_env")


@pytest.fixture(scope="module")
def env():
  return DrivingEnv("tiny", split="all", compute_expert=False)


@pytest.fixture(scope="module")
def world(env):
  return jax.jit(env.reset)(jax.random.PRNGKey(3)).pipeline_state


def test_scene_from_world_matches_the_sim(env, world, tiny):
  scene = jax.jit(lambda w: scene_from_world(w, env.towns, env.config))(world)
  scene = jax.tree.map(np.asarray, scene)
  veh = jax.tree.map(np.asarray, world.vehicles)
  n_valid = min(int(veh.valid.sum()), scene.vehicles.valid.shape[0])
  assert scene.vehicles.valid.sum() == n_valid > 0
  back = np.asarray(jax.jit(ego_to_world)(scene, scene.vehicles.center))[scene.vehicles.valid]  # [n, 2] world
  match = np.linalg.norm(back[:, None] - veh.position[None], axis=-1).argmin(axis=1)
  np.testing.assert_allclose(back, veh.position[match], atol=1e-3)
  yaw = scene.vehicles.yaw[scene.vehicles.valid] + float(world.ego.yaw)
  np.testing.assert_allclose(np.cos(yaw - veh.yaw[match]), 1.0, atol=1e-5)
  # The nearest vehicles are kept: no dropped vehicle is nearer than a kept one.
  dist = np.linalg.norm(veh.position - np.asarray(world.ego.position), axis=-1)
  kept = np.zeros(len(dist), bool)
  kept[match] = True
  if (~kept & veh.valid).any():
    assert dist[~kept & veh.valid].min() >= dist[kept].max() - 3.0  # footprint vs centre distance
  # Light heads carry the sim's light states.
  states = np.asarray(jax.jit(lambda k, t: lights_lib.light_state(env.towns, k, t, env.config))(world.town, world.clock))
  assert set(scene.lights.state[scene.lights.valid]) <= set(states[np.asarray(env.towns.lights.valid[world.town])])
  # The ego starts on its route's lane: the BEV cells just ahead of the LiDAR on the centre line are not 'other'.
  size = tiny.model.bev_label_size
  bev = np.asarray(jax.jit(lambda s: bev_semantic_map(s, ground_map(env.towns, env.config), tiny.lidar, size))(scene))
  assert np.all(bev[-2:, size // 2 - 1: size // 2 + 1] != BEV_OTHER)


def test_jit_vmap_matches_single_frames_and_does_not_recompile(frame_fn, road_ground):
  scenes = [make_scene(vehicles=[(12.0, 1.0, 4.5, 2.0, 0.1)], ego_position=(5.0, 2.0)),
            make_scene(vehicles=[(8.0, -3.0, 4.5, 2.0, 1.0)], cylinders=[(6.0, 2.0, 0.3, 1.8)])]
  cond = make_conditions("mid_rain", "dusk")
  keys = jax.random.split(jax.random.PRNGKey(0), 2)
  batched_fn = jax.jit(jax.vmap(frame_fn.__wrapped__ if hasattr(frame_fn, "__wrapped__") else frame_fn,
                                in_axes=(0, None, None, 0)))
  batch = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
  out = jax.tree.map(np.asarray, batched_fn(batch, road_ground, cond, keys))
  for i, scene in enumerate(scenes):
    single = jax.tree.map(np.asarray, frame_fn(scene, road_ground, cond, keys[i]))
    for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(out)):
      np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-5)
  frame_fn(scenes[1], road_ground, make_conditions("clear", "night"), keys[0])
  assert frame_fn._cache_size() == 1  # new values, same shapes: no recompilation
  assert out.image.shape[0] == 2 and np.all(np.isfinite(out.image))


@pytest.mark.slow
def test_env_observation_hook_and_model_batch(tiny, tiny_sensor_env):
  world_config = get_world_config("tiny")
  reset, step = tiny_sensor_env  # 2 envs, the tiny preset's sensors at 25 % damage (tests/conftest.py)
  state = step(reset(jax.random.PRNGKey(0)), jnp.zeros((2, 3)))
  obs, info = state.obs, state.info
  cam, lid, m = tiny.camera, tiny.lidar, tiny.model
  assert obs["pixels/camera"].shape == (2, cam.height, cam.width, 3)
  assert obs["lidar/bev"].shape == (2, lid.bev_size, lid.bev_size, 2)
  assert obs["lidar/points"].shape == (2, lid.max_points, 4) and obs["lidar/valid"].shape == (2, lid.max_points)
  assert obs["speed"].shape == (2, 1) and obs["target_point"].shape == (2, 2) and obs["command"].shape == (2,)
  assert not any(k.startswith("labels/") for k in obs)
  inputs, labels = to_model_batch(obs, info, tiny)
  h, w, s = cam.height // m.perception_stride, cam.width // m.perception_stride, m.bev_label_size
  assert labels.depth.shape == (2, h, w) and float(labels.depth.min()) >= 0 and float(labels.depth.max()) <= 1
  assert labels.semantics.shape == (2, h, w) and labels.bev.shape == (2, s, s)
  assert labels.heatmap.shape == (2, s, s) and labels.box_regression.shape == (2, s, s, 5)
  assert labels.waypoints.shape == (2, world_config.expert.waypoint_count, 2)
  assert inputs.image.shape == (2, cam.height, cam.width, 3) and inputs.lidar_points.shape == (2, lid.max_points, 4)
  # Damage at 25 %: a quarter of the camera patches are black.
  patch = m.token_px
  blocks = np.asarray(inputs.image[0]).reshape(cam.height // patch, patch, cam.width // patch, patch, 3)
  black = np.all(blocks == 0, axis=(1, 3, 4))
  assert black.sum() == black.size - int(black.size * 0.75)
