"""Rollouts inside the jitted training loop.

One call of the function made by `make_train_iteration`:

  1. records K frames from each of N batched envs: a `lax.scan` whose body
     renders the frame (sensors and labels), lets the behaviour policy pick
     the action and steps the env `action_repeat` times with it;
  2. writes the N * K frames into the device-resident replay buffer;
  3. runs M gradient steps on minibatches sampled from the buffer.

It is compiled once and called from a thin Python loop. The pieces are
plain functions, so any brax-style *batched* env (leaves [N, ...]) plugs in:

  frame_fn(env_state)                                    -> frames, leaves [N, ...]
  policy_fn(params, env_state, frames, policy_state, rng) -> (actions [N, A], policy_state)
  update(train_state, inputs, labels, sample_ids)        -> (train_state, metrics)   (mfjax.train.step)

`frames` is whatever the buffer stores; `replay_sample` must give back the
(inputs, labels) pair the update takes, so frames are `(SensorInput, Labels)`.

Under data parallelism (`axis_name`), every device steps its own N envs,
keeps its own buffer and policy state, and the update pmean-reduces the
gradients over the axis (see `mfjax.train.driving.parallel_iteration`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.train.replay import ReplayBuffer, replay_add, replay_sample
from mfjax.train.state import TrainState

FrameFn = Callable[[Any], Any]
PolicyFn = Callable[[Any, Any, Any, Any, jax.Array], tuple[jax.Array, Any]]


@flax.struct.dataclass
class LoopState:
  """What the training loop carries between iterations."""

  train: TrainState
  env_state: Any  # the envs' state, leaves [N, ...]
  buffer: ReplayBuffer  # frames, leaves [capacity, ...]
  policy_state: Any  # the behaviour policy's state (e.g. PID controllers), leaves [N, ...]
  rng: jax.Array  # [2] uint32 raw key of the rollout stream


def make_rollout(
    env: Any, frame_fn: FrameFn, policy_fn: PolicyFn, frames_per_iteration: int, action_repeat: int = 1,
) -> Callable[[Any, Any, Any, jax.Array], tuple[Any, Any, Any, jax.Array]]:
  """Returns rollout(params, env_state, policy_state, rng) -> (env_state, policy_state, frames [K * N, ...], reward [K, N]).

  Frames are ordered time-major: rows k * N .. k * N + N - 1 are the N envs' k-th frames.
  """

  def record(carry, key):
    params, env_state, policy_state = carry
    frames = frame_fn(env_state)
    actions, policy_state = policy_fn(params, env_state, frames, policy_state, key)

    def sim_step(state, _):
      state = env.step(state, actions)
      return state, state.reward

    env_state, rewards = jax.lax.scan(sim_step, env_state, None, length=action_repeat)
    return (params, env_state, policy_state), (frames, jnp.sum(rewards, axis=0))

  def rollout(params, env_state, policy_state, rng):
    keys = jax.random.split(rng, frames_per_iteration)
    (_, env_state, policy_state), (frames, rewards) = jax.lax.scan(record, (params, env_state, policy_state), keys)
    frames = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), frames)  # [K * N, ...]
    return env_state, policy_state, frames, rewards

  return rollout


def make_train_iteration(
    env: Any,
    frame_fn: FrameFn,
    policy_fn: PolicyFn,
    update: Callable,
    frames_per_iteration: int,
    updates_per_iteration: int,
    batch_size: int,
    action_repeat: int = 1,
    axis_name: Optional[str] = None,
    store: Callable[[Any], Any] = lambda frames: frames,
    load: Callable[[Any], Any] = lambda stored: stored,
) -> Callable[[LoopState], tuple[LoopState, dict]]:
  """Returns iteration(loop_state) -> (loop_state, metrics); see the module docstring.

  `batch_size` is the per-device batch. Metrics are the means over the M
  updates, plus 'buffer_size' (frames, summed over devices) and the rollout's
  mean 'reward' per frame. The ring holds `store(frames)` and the update
  reads `load(sample)` (e.g. `mfjax.train.frame_store`'s compact dtypes).
  """
  rollout = make_rollout(env, frame_fn, policy_fn, frames_per_iteration, action_repeat)

  def iteration(loop: LoopState) -> tuple[LoopState, dict]:
    rng = jax.random.wrap_key_data(loop.rng)
    rng, rollout_key, sample_key = jax.random.split(rng, 3)
    if axis_name is not None:
      device = jax.lax.axis_index(axis_name)
      rollout_key, sample_key = jax.random.fold_in(rollout_key, device), jax.random.fold_in(sample_key, device)
    env_state, policy_state, frames, rewards = rollout(loop.train.params, loop.env_state, loop.policy_state, rollout_key)
    buffer = replay_add(loop.buffer, store(frames))

    offset = 0 if axis_name is None else jax.lax.axis_index(axis_name) * batch_size

    def grad_step(train_state, key):
      inputs, labels = load(replay_sample(buffer, key, batch_size))
      ids = offset + jnp.arange(batch_size, dtype=jnp.int32)  # global sample ids (mask noise)
      return update(train_state, inputs, labels, ids)

    keys = jax.random.split(sample_key, updates_per_iteration)
    if updates_per_iteration == 1:  # no loop: XLA CPU runs a model step inside a while loop several times slower
      train_state, metrics = grad_step(loop.train, keys[0])
    else:
      train_state, metrics = jax.lax.scan(grad_step, loop.train, keys)
      metrics = jax.tree.map(jnp.mean, metrics)
    extra = {"buffer_size": buffer.size.astype(jnp.float32), "reward": jnp.mean(rewards)}
    if axis_name is not None:
      extra = {"buffer_size": jax.lax.psum(extra["buffer_size"], axis_name),
               "reward": jax.lax.pmean(extra["reward"], axis_name)}
    new_loop = LoopState(train=train_state, env_state=env_state, buffer=buffer, policy_state=policy_state,
                         rng=jax.random.key_data(rng))
    return new_loop, {**metrics, **extra}

  return iteration
