"""World -> sensors -> MaskFuser: the pieces compose, with brax-style raw keys and typed keys."""

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.sensors import LabelsToInfo, SensorConfig, make_observation_fn, to_model_batch
from mfjax.sim import create_env, get_world_config


@pytest.mark.slow(seconds=85)
def test_env_frames_feed_the_model(tiny_state):
  config, world = get_config("tiny"), get_world_config("tiny")
  env = LabelsToInfo(create_env(world, batch_size=2, observation_fn=make_observation_fn(SensorConfig(config), world)))
  reset, step = jax.jit(env.reset), jax.jit(env.step)
  state = reset(jax.random.key(0))  # a typed key
  np.testing.assert_array_equal(reset(jax.random.PRNGKey(0)).obs["pixels/camera"], state.obs["pixels/camera"])
  state = step(state, state.info["expert_action"])
  inputs, labels = to_model_batch(state.obs, state.info, config)
  model = MaskFuser(config)
  predictions, _ = jax.jit(model.apply)(tiny_state.params, inputs)  # the tiny preset's initial parameters
  assert predictions.waypoints.shape == labels.waypoints.shape == (2, 4, 2)
  assert predictions.depth.shape == labels.depth.shape
  assert float(labels.depth.max()) <= 1.0 and np.all(np.isfinite(np.asarray(inputs.image)))
