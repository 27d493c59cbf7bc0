"""The in-loop training data of a run, replayed without sensors: what the replay ring held at every update.

    stream = replay_label_stream(config)               # per collected frame: |waypoint label|, expert speed
    ring = ring_means(stream, config.rollout)         # per update: the ring's means when its batch was drawn

When the behaviour policy is the expert (`rollout.behaviour(stage)` gives
DAgger beta 0 and no action noise: the presets' imitation and their
expert pretraining), the frames of in-loop training are a function of the
world, the rollout config and `train.seed` alone, not of the network: the
envs start from the keys `DrivingWorld.init_loop` draws, the expert drives,
and the sim is deterministic. Both stages of a cell, and every row trained
at one seed, see the same stream. This replays it with the same keys and
actions, skipping the sensors, and records for every frame what its
`Labels.waypoints` hold (rotated as the frame's LiDAR rotation, as
`DrivingWorld.frame_fn` stores them) and the ego speed. The device count
is part of the stream (each device's envs start from their own keys and
fill their own ring of `replay_capacity / devices`), so it must be the
run's; the rings' means are averaged over devices, as the global batch
draws equally from each.

`ring_means` turns that into what each update's batch was drawn from: the
warm-up collects until the ring holds `rollout.warmup_frames`, then every
iteration collects `frames_per_iteration x num_envs` frames and updates
`updates_per_iteration` times on a uniform sample of the ring, which keeps
the newest `replay_capacity` frames. Its `zero_l1_m` is the mean |label|
over frames, waypoints and x / y: the waypoint L1 (`losses.waypoint_l1`,
metres) that predicting zeros would score, the scale of the `waypoints`
loss the run logged at that update.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import Config, RolloutConfig
from mfjax.sensors import augment

AT_REST_MPS = 0.5  # a frame whose ego speed is below this counts as at rest (m/s)


@dataclasses.dataclass(frozen=True)
class LabelStream:
  """Per device and collected frame, in the order its ring receives them (collect by collect, time-major inside)."""

  label_abs_m: np.ndarray  # [D, F] float64: mean |waypoint label| over T waypoints and x / y (m, vehicle frame)
  speed_mps: np.ndarray  # [D, F] float64: ego speed when the frame was recorded (m/s)
  frames_per_collect: int  # per device: frames_per_iteration x num_envs / D


def check_expert_behaviour(config: Config, stage: str) -> None:
  """Raises ValueError unless `stage`'s behaviour is the expert alone (only then is the stream network-free)."""
  beta, noise = config.rollout.behaviour(stage)
  if beta != 0.0 or noise != 0.0:
    raise ValueError(f"the {stage} behaviour has DAgger beta {beta} and action noise {noise}: its frames depend on "
                     "the network and the noise draws, so they cannot be replayed without it; this replays the "
                     "expert-only behaviour (beta 0, noise 0)")


def replay_label_stream(config: Config, stage: str = "imitation", updates: Optional[int] = None,
                        devices: int = 1) -> LabelStream:
  """The label stream of `updates` updates (default `train.steps`) of in-loop training on `devices` devices.

  Raises ValueError when the behaviour is not the expert alone (`check_expert_behaviour`) or the envs or the
  ring do not split over the devices.
  """
  from mfjax.train.driving import DrivingWorld  # the world's env and reset keys, without a network

  check_expert_behaviour(config, stage)
  rollout = config.rollout
  if rollout.num_envs % devices or rollout.replay_capacity % devices:
    raise ValueError(f"rollout.num_envs {rollout.num_envs} and replay_capacity {rollout.replay_capacity} must split "
                     f"over {devices} devices")
  updates = config.train.steps if updates is None else updates
  envs = rollout.num_envs // devices
  warm = _warmup_collects(rollout)
  iterations = -(-updates // rollout.updates_per_iteration)  # one collect per iteration
  world = DrivingWorld(config, stage)
  env = world.env

  # DrivingWorld.init_loop's per-device keys, then _init_device's reset keys.
  device_keys = jax.random.split(jax.random.fold_in(jax.random.key(config.train.seed), 1), devices)
  env_keys = jax.vmap(lambda k: jax.random.split(k)[0])(device_keys)
  centre = config.lidar.position[:2]

  def record(env_state, _):
    labels = env_state.info["expert_waypoints"]  # [N, T, 2], as frame_fn reads them
    if world.rotate_lidar:
      angles = world.lidar_rotation(env_state)
      labels = jax.vmap(lambda w, a: augment.rotate_about(w, a, centre))(labels, angles)
    stats = (jnp.mean(jnp.abs(labels), axis=(1, 2)), env_state.pipeline_state.ego.speed)
    actions = env_state.info["expert_action"]

    def sim_step(state, _):
      return env.step(state, actions), None

    env_state, _ = jax.lax.scan(sim_step, env_state, None, length=rollout.action_repeat)
    return env_state, stats

  @jax.jit
  @jax.vmap
  def run(key):  # one device's envs
    env_state = env.reset(jax.random.split(key, envs))
    _, (label_abs, speed) = jax.lax.scan(record, env_state, None, length=(warm + iterations) *
                                         rollout.frames_per_iteration)
    return label_abs, speed  # [frames per env over the run, envs], time-major as the ring's rows

  label_abs, speed = jax.device_get(run(env_keys))
  return LabelStream(np.asarray(label_abs, np.float64).reshape(devices, -1),
                     np.asarray(speed, np.float64).reshape(devices, -1), rollout.frames_per_iteration * envs)


def _warmup_collects(rollout: RolloutConfig) -> int:
  """Collects before the first update: the loop collects until its rings hold min(warmup_frames, capacity)."""
  target = min(rollout.warmup_frames, rollout.replay_capacity)
  per_collect = rollout.frames_per_iteration * rollout.num_envs  # over all devices, as the loop counts
  return -(-target // per_collect)


def ring_means(stream: LabelStream, rollout: RolloutConfig, updates: Optional[int] = None) -> dict[str, np.ndarray]:
  """Per update u = 1..U: the means over the frames the rings held when u's batch was drawn.

  Returns {'update' [U] int, 'ring_frames' [U] (over all devices), 'zero_l1_m' [U] (mean |label|, m),
  'speed_mps' [U], 'at_rest' [U] (share of frames below AT_REST_MPS)}. A device's ring after c collects
  holds its newest min(c x frames_per_collect, replay_capacity / D) frames; update u follows collect
  warm-up + ceil(u / M) (M = updates_per_iteration); the means are over devices of each ring's mean.
  """
  devices, per_collect = stream.label_abs_m.shape[0], stream.frames_per_collect
  capacity = rollout.replay_capacity // devices
  available = stream.label_abs_m.shape[1] // per_collect - _warmup_collects(rollout)
  most = available * rollout.updates_per_iteration
  updates = most if updates is None else updates
  if updates > most:
    raise ValueError(f"the stream covers {most} updates, not {updates}")
  u = np.arange(1, updates + 1)
  collects = _warmup_collects(rollout) + -(-u // rollout.updates_per_iteration)
  end = collects * per_collect
  start = np.maximum(0, end - capacity)
  at_rest = (stream.speed_mps < AT_REST_MPS).astype(np.float64)

  def window_mean(values):  # [D, F] -> [U]
    cumulative = np.concatenate([np.zeros((devices, 1)), np.cumsum(values, axis=1)], axis=1)
    return np.mean((cumulative[:, end] - cumulative[:, start]) / (end - start), axis=0)

  return {"update": u, "ring_frames": devices * (end - start), "zero_l1_m": window_mean(stream.label_abs_m),
          "speed_mps": window_mean(stream.speed_mps), "at_rest": window_mean(at_rest)}
