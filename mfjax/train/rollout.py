"""Rollouts inside the jitted training loop.

One call of the function made by `make_train_iteration`:

  1. runs N envs for K steps: `lax.scan` over the vmapped env step, the
     frame function (sensors and labels) and the behaviour policy;
  2. writes the N * K frames into the device-resident replay buffer;
  3. runs M gradient steps on minibatches sampled from the buffer.

It is compiled once and called from a thin Python loop. The pieces are
plain functions so that any brax-style env plugs in:

  frame_fn(env_state)                 -> (SensorInput, Labels) of ONE env (no batch axis)
  policy_fn(params, env_state, frame, rng) -> action of ONE env
  update(train_state, inputs, labels, sample_ids) -> (train_state, metrics)   (mfjax.train.step)

Under data parallelism (`axis_name`), every device steps its own N envs and
keeps its own buffer; the update pmean-reduces the gradients over the axis.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.train.replay import ReplayBuffer, replay_add, replay_sample
from mfjax.train.state import TrainState


@flax.struct.dataclass
class LoopState:
  """What the training loop carries between iterations."""

  train: TrainState
  env_state: Any  # the envs' state, leaves [N, ...]
  buffer: ReplayBuffer  # frames, leaves [capacity, ...]
  rng: jax.Array  # [2] uint32 raw key of the rollout stream


def make_train_iteration(
    env: Any,
    frame_fn: Callable[[Any], tuple[Any, Any]],
    policy_fn: Callable[[Any, Any, Any, jax.Array], jax.Array],
    update: Callable,
    rollout_steps: int,
    updates_per_iteration: int,
    batch_size: int,
    axis_name: Optional[str] = None,
) -> Callable[[LoopState], tuple[LoopState, dict]]:
  """Returns iteration(loop_state) -> (loop_state, metrics); see the module docstring.

  `batch_size` is the per-device batch. Metrics are the means over the M
  updates, plus 'buffer_size' and the rollout's mean 'reward'.
  """

  def iteration(loop: LoopState) -> tuple[LoopState, dict]:
    rng = jax.random.wrap_key_data(loop.rng)
    rng, rollout_key, sample_key = jax.random.split(rng, 3)
    if axis_name is not None:
      device = jax.lax.axis_index(axis_name)
      rollout_key, sample_key = jax.random.fold_in(rollout_key, device), jax.random.fold_in(sample_key, device)
    params = loop.train.params

    def env_step(env_state, key):
      frames = jax.vmap(frame_fn)(env_state)  # leaves [N, ...]
      keys = jax.random.split(key, jax.tree.leaves(env_state)[0].shape[0])
      actions = jax.vmap(lambda s, f, k: policy_fn(params, s, f, k))(env_state, frames, keys)  # [N, A]
      env_state = jax.vmap(env.step)(env_state, actions)
      return env_state, (frames, env_state.reward)

    env_state, (frames, rewards) = jax.lax.scan(env_step, loop.env_state, jax.random.split(rollout_key, rollout_steps))
    frames = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), frames)  # [K * N, ...]
    buffer = replay_add(loop.buffer, frames)

    offset = 0 if axis_name is None else jax.lax.axis_index(axis_name) * batch_size

    def grad_step(train_state, key):
      inputs, labels = replay_sample(buffer, key, batch_size)
      ids = offset + jnp.arange(batch_size, dtype=jnp.int32)  # global sample ids (mask noise)
      return update(train_state, inputs, labels, ids)

    train_state, metrics = jax.lax.scan(grad_step, loop.train, jax.random.split(sample_key, updates_per_iteration))
    metrics = jax.tree.map(jnp.mean, metrics)
    extra = {"buffer_size": buffer.size.astype(jnp.float32), "reward": jnp.mean(rewards)}
    if axis_name is not None:
      extra = jax.lax.pmean(extra, axis_name)
    new_loop = LoopState(train=train_state, env_state=env_state, buffer=buffer, rng=jax.random.key_data(rng))
    return new_loop, {**metrics, **extra}

  return iteration
