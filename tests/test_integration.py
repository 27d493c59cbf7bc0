"""World -> sensors -> MaskFuser: the pieces compose, with brax-style raw keys and typed keys."""

import jax
import numpy as np
import pytest

from mfjax.models import MaskFuser
from mfjax.sensors import to_model_batch

# One xdist work unit with tests/sensors/test_observe.py: both drive the `tiny_sensor_env` programs.
pytestmark = pytest.mark.work_unit("tiny_sensor_env")


@pytest.mark.slow(seconds=85)
def test_env_frames_feed_the_model(tiny_config, tiny_state, tiny_sensor_env):
  config = tiny_config
  reset, step = tiny_sensor_env  # the tiny world, its sensors at 25 % damage, labels in info
  state = reset(jax.random.key(0))  # a typed key
  np.testing.assert_array_equal(reset(jax.random.PRNGKey(0)).obs["pixels/camera"], state.obs["pixels/camera"])
  state = step(state, state.info["expert_action"])
  inputs, labels = to_model_batch(state.obs, state.info, config)
  model = MaskFuser(config)
  predictions, _ = jax.jit(model.apply)(tiny_state.params, inputs)  # the tiny preset's initial parameters
  assert predictions.waypoints.shape == labels.waypoints.shape == (2, 4, 2)
  assert predictions.depth.shape == labels.depth.shape
  assert float(labels.depth.max()) <= 1.0 and np.all(np.isfinite(np.asarray(inputs.image)))
