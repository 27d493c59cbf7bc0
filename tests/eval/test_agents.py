"""Agents: traced-ratio damage equals mask_patches; the model agent drives with finite controls; NaN params brake."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.eval import SMOKE, ExpertAgent, ModelAgent, model_agent
from mfjax.eval.closed_loop import episodes, get_loop, initial_carry
from mfjax.eval.sensing import damage_patches
from mfjax.sensors.damage import mask_patches
from mfjax.sim import get_world_config

WORLD = get_world_config("tiny")


@pytest.mark.parametrize("ratio", [0.0, 0.25, 0.5, 0.75])
def test_traced_ratio_damage_equals_mask_patches(ratio):
  key = jax.random.PRNGKey(7)
  image = jax.random.uniform(jax.random.PRNGKey(1), (32, 128, 3)) + 0.1
  bev = jax.random.uniform(jax.random.PRNGKey(2), (64, 64, 2)) + 0.1
  expected = mask_patches(key, image, bev, ratio, 16, mode="episode", frame=3)
  got = jax.jit(damage_patches, static_argnums=4)(key, image, bev, jnp.float32(ratio), 16)
  for a, b in zip(expected, got):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert int(np.sum(got[2])) == 16 - int(16 * (1 - ratio))


def test_agents_hash_without_params():
  config = get_config("tiny")
  assert ModelAgent(config, params={"a": 1}) == ModelAgent(config, params={"b": 2})  # one jit cache entry
  assert hash(ModelAgent(config)) == hash(model_agent(config, params=None))
  assert ExpertAgent() != ModelAgent(config)


@pytest.fixture(scope="module")
def tiny_model(tiny_state):
  return get_config("tiny"), tiny_state.params


@pytest.mark.slow
def test_model_agent_finite_controls_and_full_brake_on_nan_params(tiny_model):
  config, params = tiny_model
  agent = model_agent(config, params)
  loop = get_loop(agent, WORLD, 10)  # 10 decisions = 20 frames = 1 s
  batch = episodes(SMOKE, WORLD, [0.0, 0.5], 1)
  carry = initial_carry(loop, SMOKE, batch)
  out, _ = loop.run(params, carry)
  controller = out.agent_state.controller
  actions = np.asarray(controller.last_action)  # [B, 3]
  assert actions.shape == (4, 3) and np.all(np.isfinite(actions))
  assert np.all(np.abs(actions[:, 0]) <= 1) and np.all((0 <= actions[:, 1]) & (actions[:, 1] <= 0.75))
  assert np.all(np.asarray(controller.frame) == 20)
  assert np.all(np.isfinite(np.asarray(out.agent_state.waypoints)))
  assert not np.array_equal(np.asarray(out.agent_state.waypoints[0]), np.zeros((4, 2)))  # the network ran
  np.testing.assert_array_equal(np.asarray(out.agent_state.mask_ratio), [0.0, 0.0, 0.5, 0.5])

  nan_params = jax.jit(lambda p: jax.tree.map(lambda x: x * jnp.nan, p))(params)
  braked, _ = loop.run(nan_params, carry)  # same shapes: no recompilation
  np.testing.assert_array_equal(np.asarray(braked.agent_state.controller.last_action), np.tile([0.0, 0.0, 1.0], (4, 1)))
  assert np.all(np.asarray(braked.env_state.pipeline_state.ego.speed) == 0.0)
  assert np.all(np.isnan(np.asarray(braked.agent_state.waypoints)))
