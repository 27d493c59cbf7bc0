"""WorldConfig presets are data, validate, and reject values that cannot work."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from mfjax.sim import WORLD_PRESETS, DrivingEnv, get_world_config
from mfjax.configs.world import WorldConfigError


def test_presets_validate_and_hold_out_towns():
  for name, config in WORLD_PRESETS.items():
    assert config.validate() is config and config.name == name
    assert config.num_train_towns >= 1 and config.num_eval_towns >= 1
  paper = WORLD_PRESETS["paper"]
  assert paper.num_towns >= 8 and paper.num_eval_towns == 2  # 6 training towns, 2 held out
  assert paper.dt == 0.05 and paper.raster_resolution_m <= 0.25
  hash(paper)  # usable as a static jit argument / cache key


@pytest.mark.parametrize("change", [{"dt": 0.0}, {"num_eval_towns": 8}, {"grid_size": (1, 4)}, {"raster_resolution_m": 1.0}])
def test_bad_values_are_rejected(change):
  with pytest.raises(WorldConfigError):
    get_world_config("tiny", **change)


def test_unknown_preset_is_rejected():
  with pytest.raises(WorldConfigError):
    get_world_config("huge")


def test_observation_hook_replaces_the_default(env):
  def observe(world, towns):
    # A sensor would index the stacked towns with world.town; here, the ground class under the ego.
    res = env.config.raster_resolution_m
    cell = jnp.floor((world.ego.position - towns.origin[world.town]) / res).astype(jnp.int32)
    return {"ground": towns.raster[world.town, cell[1], cell[0]], "speed": world.ego.speed[None]}

  hooked = DrivingEnv(dataclasses.replace(env.config), observation_fn=observe)
  shapes = jax.eval_shape(hooked.reset, jax.random.PRNGKey(0))
  assert set(shapes.obs) == {"ground", "speed"} and shapes.obs["ground"].dtype == jnp.uint8
  assert hooked.observation_size == {"ground": (), "speed": (1,)}
