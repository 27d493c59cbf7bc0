"""The model entry refuses inputs it cannot drive on, naming the field, before anything is traced or compiled."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.models.maskfuser import check_inputs, nan_without_target
from mfjax.types import SensorInput


@pytest.fixture(scope="module")
def config():
  return get_config("tiny")


@pytest.fixture(scope="module")
def inputs(config):
  cam, lid = config.camera, config.lidar
  return SensorInput(image=np.full((1, cam.height, cam.width, 3), 0.5, np.float32),
                     lidar_bev=np.zeros((1, lid.bev_size, lid.bev_size, 2), np.float32),
                     target_point=np.array([[10.0, 0.0]], np.float32))


def test_valid_inputs_pass(config, inputs):
  check_inputs(inputs, config)


@pytest.mark.parametrize("change, message", [
    ({"image": None}, "inputs.image is missing"),
    ({"image": 255.0}, r"inputs.image holds values in \[255, 255\], expected \[0, 1\] \(an image in 0-255\?"),
    ({"lidar_bev": -0.5}, r"inputs.lidar_bev holds values in \[-0.5, -0.5\]"),
    ({"target_point": np.inf}, "inputs.target_point holds NaN or inf"),
])
def test_bad_inputs_raise_value_errors_naming_the_field(config, inputs, change, message):
  (name, value), = change.items()
  bad = None if value is None else np.full_like(getattr(inputs, name), value)
  with pytest.raises(ValueError, match=message):
    check_inputs(inputs.replace(**{name: bad}), config)


def test_inside_jit_a_non_finite_target_gives_nan_waypoints_not_plausible_ones():
  waypoints = jnp.ones((3, 4, 2))
  target = jnp.array([[10.0, 0.0], [jnp.inf, 0.0], [1.0, jnp.nan]])
  out = np.asarray(jax.jit(nan_without_target)(waypoints, target))
  assert np.all(out[0] == 1.0) and np.all(np.isnan(out[1])) and np.all(np.isnan(out[2]))


def test_a_mask_ratio_that_leaves_no_visible_token_is_refused(config, inputs):
  model = MaskFuser(config)  # tiny: 4 + 4 = 8 tokens; 0.9 keeps int(0.8) = 0
  with pytest.raises(ValueError, match=r"mask_ratio=0.9 keeps int\(8 \* \(1 - 0.9\)\) = 0 of 8 tokens"):
    jax.eval_shape(lambda x: model.init({"params": jax.random.key(0), "masking": jax.random.key(1)}, x, 0.9, True),
                   inputs)
