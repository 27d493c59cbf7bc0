"""Rollouts inside the jitted loop, with a trivial brax env: buffer semantics, one compile, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from brax.envs.wrappers.training import VmapWrapper

from mfjax.configs import get_config
from mfjax.synthetic import random_batch
from mfjax.train import decay_step, make_update_fn, set_decay_step
from mfjax.train.replay import replay_init
from mfjax.train.state import TrainState, config_initialiser
from mfjax.train.rollout import LoopState, make_rollout, make_train_iteration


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


@pytest.mark.slow(seconds=50)
def test_rollouts_fill_the_buffer_compile_once_and_the_waypoint_loss_falls(tiny_state):
  """48 iterations of 3 frames x 4 envs and one update of the tiny model, one jitted program at the tests' -O0."""
  config = get_config("tiny")
  model, optimizer, _, _ = config_initialiser(config)  # tiny_state's network and optimizer
  env = VmapWrapper(PointEnv())  # batched: reset takes keys [N, 2]
  template_inputs, template_labels = random_batch(jax.random.key(0), config, 1)
  template = jax.jit(lambda t: jax.tree.map(lambda x: x[0], t))((template_inputs.for_encoder(config.lidar.encoder),
                                                                 template_labels))

  def frame_one(obs):
    inputs, labels = template
    target = 10.0 + 10.0 * obs  # [2] m, depends on the env state
    steps = jnp.arange(1, 5, dtype=jnp.float32)[:, None] / 4
    return inputs.replace(target_point=target), labels.replace(waypoints=0.5 * steps * target[None, :])

  def frame_fn(state):
    return jax.vmap(frame_one)(state.obs)

  def policy_fn(params, state, frames, policy_state, rng):
    del params, frames
    noise = jax.random.normal(rng, state.pipeline_state.shape)
    return noise - state.pipeline_state, policy_state + 1  # an "expert" with action noise; counts its calls

  update = make_update_fn(model, optimizer, "imitation")
  num_envs, rollout_steps, capacity, calls = 4, 3, 20, 48
  iteration = jax.jit(make_train_iteration(env, frame_fn, policy_fn, update, rollout_steps, 1, batch_size=4))
  train = tiny_state.replace(opt_state=set_decay_step(tiny_state.opt_state, decay_step(config.optimizer, 1000)))
  loop = LoopState(
      train=train,
      env_state=env.reset(jax.random.split(jax.random.key(1), num_envs)),
      buffer=replay_init(template, capacity),
      policy_state=jnp.zeros((num_envs,), jnp.int32),
      rng=jax.random.key_data(jax.random.key(2)),
  )
  sizes, losses = [], []
  for _ in range(calls):
    loop, metrics = iteration(loop)
    sizes.append(int(metrics["buffer_size"]))
    losses.append(float(metrics["waypoints"]))
  assert iteration._cache_size() == 1
  assert sizes[:2] == [12, 20] and sizes[-1] == capacity  # K * N frames per iteration, then the ring is full
  assert int(loop.train.step) == calls
  np.testing.assert_array_equal(loop.policy_state, np.full(num_envs, calls * rollout_steps))  # carried, once per frame
  assert np.mean(losses[-12:]) < 0.5 * np.mean(losses[:12]), losses  # the last 12 updates against the first 12


def test_m_updates_per_iteration_sample_the_ring_and_average_their_metrics():
  """With M > 1 the updates run in a scan: M steps per call, each on its own sample, metrics averaged over them."""
  env = VmapWrapper(PointEnv())
  num_envs, capacity, batch, m = 4, 8, 3, 5

  def frame_fn(state):
    return state.pipeline_state  # [N, 2]

  def policy_fn(params, state, frames, policy_state, rng):
    del params, frames, rng
    return jnp.ones_like(state.pipeline_state), policy_state

  def update(state, frames, labels, ids):  # records each call's sampled frames in params; reports their sum, the ids
    del labels
    total = jnp.sum(frames)
    state = state.replace(params=state.params.at[state.step].set(total), step=state.step + 1)
    return state, {"frame_sum": total, "ids": jnp.sum(ids).astype(jnp.float32)}

  iteration = jax.jit(make_train_iteration(env, frame_fn, policy_fn, update, 1, m, batch_size=batch,
                                           load=lambda stored: (stored, None)))
  train = TrainState(params=jnp.zeros(m), opt_state=(), step=jnp.zeros((), jnp.int32), rng=jnp.zeros(2, jnp.uint32))
  loop = LoopState(train=train,
                   env_state=env.reset(jax.random.split(jax.random.key(0), num_envs)),
                   buffer=replay_init(jnp.zeros(2), capacity), policy_state=jnp.zeros(()),
                   rng=jax.random.key_data(jax.random.key(1)))
  loop, metrics = iteration(loop)
  count, sums = loop.train.step, loop.train.params
  assert int(count) == m and float(metrics["buffer_size"]) == num_envs
  assert float(metrics["ids"]) == sum(range(batch))  # sample ids 0 .. batch-1, the same for every update
  np.testing.assert_allclose(float(metrics["frame_sum"]), np.mean(sums), rtol=1e-6)  # the mean over the M updates
  assert len(set(np.round(np.asarray(sums), 5))) > 1  # each update drew its own rows
  rows = np.asarray(loop.buffer.data[:num_envs]).sum(axis=1)  # the 4 frames in the ring
  assert np.all((sums >= batch * rows.min() - 1e-4) & (sums <= batch * rows.max() + 1e-4))


def test_the_policy_acts_once_per_frame_and_the_env_repeats_its_action():
  """K frames of N envs, action_repeat sim steps each: time-major frames, per-frame policy calls, held actions."""
  env = VmapWrapper(PointEnv())
  num_envs, frames_per_call, repeat = 3, 4, 3

  def frame_fn(state):
    return state.pipeline_state  # [N, 2] positions at the frame

  def policy_fn(params, state, frames, calls, rng):
    del params, state, frames, rng
    return jnp.ones((num_envs, 2)), calls + 1  # push +x, +y

  rollout = jax.jit(make_rollout(env, frame_fn, policy_fn, frames_per_call, repeat))
  state = env.reset(jax.random.split(jax.random.key(0), num_envs))
  start = np.asarray(state.pipeline_state)
  state, calls, frames, rewards = rollout(None, state, jnp.zeros((), jnp.int32), jax.random.key(1))
  assert int(calls) == frames_per_call and frames.shape == (frames_per_call * num_envs, 2) and rewards.shape == (4, 3)
  # Frame k of env n is row k * N + n, taken after k * repeat steps of 0.1 each (clipped to the box).
  frames = np.asarray(frames).reshape(frames_per_call, num_envs, 2)
  for k in range(frames_per_call):
    np.testing.assert_allclose(frames[k], np.clip(start + 0.1 * repeat * k, -1, 1), atol=1e-5)
  np.testing.assert_allclose(state.pipeline_state, np.clip(start + 0.1 * repeat * frames_per_call, -1, 1), atol=1e-5)


def test_loop_programs_thread_the_rng_through_m_samples_and_average_the_updates():
  """DrivingWorld's iteration, with stand-in programs: collect once, then M x (sample, step); metrics averaged."""
  from mfjax.train.driving import LoopPrograms

  calls = []

  def collect(loop):
    calls.append("collect")
    return loop.replace(buffer=loop.buffer + 1), {"buffer_size": jnp.float32(7), "reward": jnp.float32(-1)}

  def sample(buffer, rng):
    calls.append("sample")
    return (buffer * 10 + rng, None), rng + 1  # the batch depends on the rng it was drawn with

  def step(train, inputs, labels):
    calls.append("step")
    return train + 1, {"total": jnp.float32(inputs), "finite": jnp.float32(1)}

  programs = LoopPrograms(collect=collect, sample=sample, step=step, updates_per_iteration=3)
  loop = LoopState(train=jnp.int32(0), env_state=None, buffer=jnp.int32(0), policy_state=None, rng=jnp.int32(5))
  loop, metrics = programs(loop)
  assert calls == ["collect"] + ["sample", "step"] * 3
  assert int(loop.train) == 3 and int(loop.rng) == 8 and int(loop.buffer) == 1
  assert float(metrics["total"]) == np.mean([15, 16, 17]) and float(metrics["buffer_size"]) == 7
  loop, size = programs.warm(loop)
  assert int(size) == 7 and int(loop.train) == 3 and calls[-1] == "collect"
