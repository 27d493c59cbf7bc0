"""Rollouts inside the jitted training loop: collect frames into the replay ring, sample, update.

One training iteration is three pure functions of the loop state:

  1. `make_collect`: records K frames from each of N batched envs (a
     `lax.scan` whose body renders the frame, lets the behaviour policy pick
     the action and steps the env `action_repeat` times with it) and writes
     the N * K frames into the device-resident replay ring;
  2. `make_sample`: draws a minibatch from the ring;
  3. the update (`mfjax.train.step.make_update_fn`) on that minibatch, M times.

`make_train_iteration` composes them into one function (one program when
jitted). The in-loop training of `mfjax.train.driving` compiles them as
three programs instead: the collect program is also the warm-up, and the
update is the same program as offline training's, so a run compiles the
rollout and the model step once each. The pieces take plain functions, so
any brax-style *batched* env (leaves [N, ...]) plugs in:

  frame_fn(env_state)                                    -> frames, leaves [N, ...]
  policy_fn(params, env_state, frames, policy_state, rng) -> (actions [N, A], policy_state)
  update(train_state, inputs, labels, sample_ids)        -> (train_state, metrics)   (mfjax.train.step)

`frames` is whatever the buffer stores; `replay_sample` must give back the
(inputs, labels) pair the update takes, so frames are `(SensorInput, Labels)`.
In-loop training's `policy_fn` is `DrivingWorld.policy_fn`: the `act` of
`mfjax.train.behaviour.BehaviourPolicy` (`mfjax.agents.core`'s interface)
without its aux.

Under data parallelism (`axis_name`), every device steps its own N envs,
keeps its own buffer and policy state and samples its own share of the
batch, and the update pmean-reduces the gradients over the axis (see
`mfjax.train.driving.DrivingWorld.loop_programs`).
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


def make_collect(
    env: Any, frame_fn: FrameFn, policy_fn: PolicyFn, frames_per_iteration: int, action_repeat: int = 1,
    axis_name: Optional[str] = None, store: Callable[[Any], Any] = lambda frames: frames,
) -> Callable[[LoopState], tuple[LoopState, dict]]:
  """Returns collect(loop) -> (loop, stats): K frames of every env into the ring (as `store(frames)`).

  The behaviour policy sees `loop.train.params`. Stats: 'buffer_size'
  (frames held, summed over `axis_name`'s devices) and 'reward' (the mean
  per frame), float32 scalars. Uses one key of `loop.rng` (folded with the
  device index under `axis_name`).
  """
  rollout = make_rollout(env, frame_fn, policy_fn, frames_per_iteration, action_repeat)

  def collect(loop: LoopState) -> tuple[LoopState, dict]:
    rng, key = jax.random.split(jax.random.wrap_key_data(loop.rng))
    if axis_name is not None:
      key = jax.random.fold_in(key, jax.lax.axis_index(axis_name))
    env_state, policy_state, frames, rewards = rollout(loop.train.params, loop.env_state, loop.policy_state, key)
    buffer = replay_add(loop.buffer, store(frames))
    size, reward = buffer.size.astype(jnp.float32), jnp.mean(rewards)
    if axis_name is not None:
      size, reward = jax.lax.psum(size, axis_name), jax.lax.pmean(reward, axis_name)
    loop = loop.replace(env_state=env_state, policy_state=policy_state, buffer=buffer, rng=jax.random.key_data(rng))
    return loop, {"buffer_size": size, "reward": reward}

  return collect


def make_sample(
    batch_size: int, axis_name: Optional[str] = None, load: Callable[[Any], Any] = lambda stored: stored,
) -> Callable[[ReplayBuffer, jax.Array], tuple[Any, jax.Array]]:
  """Returns sample(buffer, rng) -> (load(batch), rng): `batch_size` frames (per device) drawn from the ring.

  `rng` is the loop's raw key [2] uint32; the new one comes back. Under
  `axis_name` each device draws its own rows with its own key.
  """

  def sample(buffer: ReplayBuffer, rng: jax.Array) -> tuple[Any, jax.Array]:
    rng, key = jax.random.split(jax.random.wrap_key_data(rng))
    if axis_name is not None:
      key = jax.random.fold_in(key, jax.lax.axis_index(axis_name))
    return load(replay_sample(buffer, key, batch_size)), jax.random.key_data(rng)

  return sample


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
  """Returns iteration(loop_state) -> (loop_state, metrics): collect, then M times sample and update.

  `batch_size` is the per-device batch. Metrics are the means over the M
  updates plus the collect stats ('buffer_size', 'reward'). The ring holds
  `store(frames)` and the update reads `load(sample)` (e.g.
  `mfjax.train.frame_store`'s compact dtypes). The same computation, key
  for key, as `mfjax.train.driving`'s three programs.
  """
  collect = make_collect(env, frame_fn, policy_fn, frames_per_iteration, action_repeat, axis_name, store)
  sample = make_sample(batch_size, axis_name, load)

  def iteration(loop: LoopState) -> tuple[LoopState, dict]:
    loop, stats = collect(loop)
    offset = 0 if axis_name is None else jax.lax.axis_index(axis_name) * batch_size
    ids = offset + jnp.arange(batch_size, dtype=jnp.int32)  # global sample ids (mask noise)

    def grad_step(carry, _):
      train_state, rng = carry
      (inputs, labels), rng = sample(loop.buffer, rng)
      train_state, metrics = update(train_state, inputs, labels, ids)
      return (train_state, rng), metrics

    if updates_per_iteration == 1:  # no loop: XLA CPU runs a model step inside a while loop several times slower
      (train_state, rng), metrics = grad_step((loop.train, loop.rng), None)
    else:
      (train_state, rng), metrics = jax.lax.scan(grad_step, (loop.train, loop.rng), None, length=updates_per_iteration)
      metrics = jax.tree.map(jnp.mean, metrics)
    return loop.replace(train=train_state, rng=rng), {**metrics, **stats}

  return iteration
