"""Rollouts inside the jitted loop, with a trivial brax env: buffer semantics, one compile, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, make_optimizer, make_update_fn
from mfjax.train.replay import replay_init
from mfjax.train.rollout import LoopState, make_train_iteration


class PointEnv(Env):
  """A point that the action pushes around; the target point it sees is a function of its position."""

  def reset(self, rng):
    position = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
    return State(pipeline_state=position, obs=position, reward=jnp.zeros(()), done=jnp.zeros(()), metrics={}, info={})

  def step(self, state, action):
    position = jnp.clip(state.pipeline_state + 0.1 * action, -1.0, 1.0)
    return state.replace(pipeline_state=position, obs=position, reward=-jnp.sum(position**2))

  @property
  def observation_size(self):
    return 2

  @property
  def action_size(self):
    return 2

  @property
  def backend(self):
    return "none"


@pytest.mark.slow
def test_rollouts_fill_the_buffer_compile_once_and_the_waypoint_loss_falls():
  config = get_config("tiny")
  model = MaskFuser(config)
  env = PointEnv()
  template_inputs, template_labels = random_batch(jax.random.key(0), config, 1)
  template = jax.tree.map(lambda x: x[0], (template_inputs, template_labels))

  def frame_fn(state):
    inputs, labels = template
    target = 10.0 + 10.0 * state.obs  # [2] m, depends on the env state
    steps = jnp.arange(1, 5, dtype=jnp.float32)[:, None] / 4
    return inputs.replace(target_point=target), labels.replace(waypoints=0.5 * steps * target[None, :])

  def policy_fn(params, state, frame, rng):
    del params, frame
    return jax.random.normal(rng, (2,)) - state.pipeline_state  # an "expert" with action noise

  optimizer = make_optimizer(config.optimizer, 1000)
  update = make_update_fn(model, optimizer, "imitation")
  num_envs, rollout_steps, capacity = 4, 3, 20
  iteration = jax.jit(make_train_iteration(env, frame_fn, policy_fn, update, rollout_steps, 4, batch_size=4))
  loop = LoopState(
      train=create_train_state(model, optimizer, template_inputs, 0),
      env_state=jax.vmap(env.reset)(jax.random.split(jax.random.key(1), num_envs)),
      buffer=replay_init(template, capacity),
      rng=jax.random.key_data(jax.random.key(2)),
  )
  sizes, losses = [], []
  for _ in range(12):
    loop, metrics = iteration(loop)
    sizes.append(int(metrics["buffer_size"]))
    losses.append(float(metrics["waypoints"]))
  assert iteration._cache_size() == 1
  assert sizes[:2] == [12, 20] and sizes[-1] == capacity  # K * N frames per iteration, then the ring is full
  assert int(loop.train.step) == 12 * 4
  assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3]), losses
