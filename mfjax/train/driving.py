"""The driving world as in-loop training data: env, sensors, behaviour policy, sharded loop state.

    world = DrivingWorld(config, stage="imitation")          # env + frame + behaviour policy of config.rollout
    loop = world.init_loop(train_state, mesh, seed)          # envs, buffer, policies sharded over 'data'
    programs = world.loop_programs(step, mesh, loop)         # step = parallel_update(update, mesh)
    loop, size = programs.warm(loop)                         # frames into the rings, no update
    loop, metrics = programs(loop)                           # collect, then sample + update

* Env: `mfjax.sim` in the training towns of `config.world`,
  batched, auto-reset to fresh scenarios (`FreshAutoResetWrapper`). The env
  itself only computes the cheap default observation and the expert's
  labels; the sensors run in the frame function, i.e. only on recorded
  frames (every `action_repeat`-th sim step).
* Frames: `mfjax.sensors.make_sensor_fn` renders camera, LiDAR and labels
  with the episode's weather and daylight (one of 36, drawn per episode), and
  `to_model_batch` turns them into (SensorInput, Labels); the waypoint labels
  are the expert's for the frame's state.
* Behaviour (`mfjax.train.behaviour.BehaviourPolicy`): the expert
  (`info['expert_action']`); with `rollout.dagger_beta` > 0, each episode is
  driven with that probability by the learner (the current params' waypoints
  through TransFuser's PID, `mfjax.agents.ModelDriver`, turned back into the
  vehicle frame where the frame was rotated) while the expert still labels
  every frame (DAgger); `rollout.action_noise` adds Gaussian noise to steer
  and throttle of whoever drives. With
  `stage='pretrain'` the (beta, noise) pair comes from
  `rollout.pretrain_behaviour` instead (`RolloutConfig.behaviour`): the
  pretraining frames need not be the expert's.
* Augmentation: with `stage='imitation'` and `train.lidar_rotation_deg` > 0,
  each frame's LiDAR side, BEV labels, target point and waypoint labels are
  turned about the LiDAR mount (TransFuser 2022, `mfjax.sensors.augment`); the
  angle is a function of the env state (episode key, sim step), so resumed
  runs record the same frames. `stage=None` (datasets, tests) never augments.
* Storage: the replay ring holds frames at compact dtypes (uint8 images and
  histograms, uint16 depth and heatmaps, uint8 class ids;
  `mfjax.train.frame_store`) and the update reads them back as float32.
* Data parallel: under `shard_map` each device holds its own envs, replay
  ring and policy states. Their global arrays carry a leading [devices]
  axis sharded over 'data' (`LoopState.env_state`, `.buffer`,
  `.policy_state`); the train state and rollout rng are replicated.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mfjax import compile_options
from mfjax.agents import ModelDriver
from mfjax.configs import Config
from mfjax.sensors import SensorConfig, augment, to_model_batch
from mfjax.sensors.observe import LABEL_PREFIX, episode_key, make_sensor_fn
from mfjax.sim import create_env
from mfjax.train.behaviour import BehaviourPolicy, BehaviourState
from mfjax.train.frame_store import compact_frames, expand_frames
from mfjax.train.parallel import DATA_AXIS
from mfjax.train.replay import replay_init
from mfjax.train.rollout import LoopState, make_collect, make_sample
from mfjax.train.state import TrainState, program_config


def _split_devices(num: int, devices: int, what: str) -> int:
  if num % devices:
    raise ValueError(f"{what}={num} does not split over {devices} devices")
  return num // devices


ROTATION_SALT = 0x4C52  # folded into the episode key to draw the frame's LiDAR rotation


# The jitted per-device inits of this process by `DrivingWorld.init_key`, oldest first (at most _MAX_INITS).
_INITS: dict[tuple, Callable] = {}
_MAX_INITS = 8


def _shared_init(world: "DrivingWorld", devices: int) -> Callable:
  """keys [devices] -> (env states, replay rings, behaviour states) of `world`, shared by the worlds of its key."""
  key = world.init_key(devices)
  if key not in _INITS:
    # Strong dtypes throughout: a weak-typed leaf (a Python-scalar fill in the world's reset) would come back
    # strongly typed from the first iteration and make the second one compile again.
    strong = lambda tree: jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), tree)  # noqa: E731
    if len(_INITS) >= _MAX_INITS:
      del _INITS[next(iter(_INITS))]
    _INITS[key] = jax.jit(jax.vmap(lambda k: strong(world._init_device(k, devices))))
  return _INITS[key]


class DrivingWorld:
  """Env, frame function and behaviour policy of `config.rollout` for `stage` (see the module docstring).

  `stage` is the training stage the frames feed ('pretrain', 'imitation') or
  None for frames outside training (the imitation behaviour, no augmentation).
  """

  def __init__(self, config: Config, stage=None):
    self.config = config.validate()
    self.stage = stage
    self.dagger_beta, self.action_noise = config.rollout.behaviour(stage)
    self.rotate_lidar = stage == "imitation" and config.train.lidar_rotation_deg > 0.0 and \
        config.train.lidar_rotation_prob > 0.0
    self.rollout_config = config.rollout
    self.world_config = config.world
    self.env = create_env(self.world_config, batch_size=None, split="train")
    self.towns = self.env.unwrapped.towns
    self.sensor_fn = make_sensor_fn(SensorConfig(config), self.world_config)
    # The rollout holds each action for rollout.action_repeat sim frames, so the learner's controller
    # (config.controller otherwise) counts those.
    self.controller_config = dataclasses.replace(config.controller, action_repeat=config.rollout.action_repeat)
    driver_config = dataclasses.replace(config, controller=self.controller_config)
    self.behaviour = BehaviourPolicy(ModelDriver(driver_config), self.dagger_beta, self.action_noise,
                                     to_vehicle=self.unrotate_waypoints if self.rotate_lidar else None)
    self._init_programs: dict[int, Callable] = {}  # devices -> jitted per-device init (see init_loop)

  # -- the pieces of make_train_iteration ------------------------------------
  def lidar_rotation(self, env_state) -> jax.Array:
    """[N] rad: each env's frame rotation (0 where not augmented), a function of the env state alone."""
    train = self.config.train
    if not self.rotate_lidar:
      return jnp.zeros(env_state.done.shape, jnp.float32)

    def draw(world):
      key = jax.random.fold_in(jax.random.fold_in(episode_key(world), ROTATION_SALT), world.step)
      return augment.draw_rotation(key, train.lidar_rotation_deg, train.lidar_rotation_prob)

    return jax.vmap(draw)(env_state.pipeline_state)

  def frame_fn(self, env_state) -> tuple[Any, Any]:
    """(SensorInput, Labels) of the batched envs' current states (rotated as `lidar_rotation` draws)."""
    worlds = env_state.pipeline_state
    waypoints = env_state.info["expert_waypoints"]  # [N, T, 2] vehicle frame
    if self.rotate_lidar:
      angles = self.lidar_rotation(env_state)
      obs, labels = jax.vmap(lambda world, a: self.sensor_fn(world, self.towns, lidar_rotation=a))(worlds, angles)
      centre = self.config.lidar.position[:2]
      waypoints = jax.vmap(lambda w, a: augment.rotate_about(w, a, centre))(waypoints, angles)
    else:
      obs, labels = jax.vmap(lambda world: self.sensor_fn(world, self.towns))(worlds)
    info = {"expert_waypoints": waypoints, **{LABEL_PREFIX + k: v for k, v in labels.items()}}
    inputs, labels = to_model_batch(obs, info, self.config)
    return inputs.for_encoder(self.config.lidar.encoder), labels  # raw points only for the pillar encoder

  def unrotate_waypoints(self, env_state, waypoints: jax.Array) -> jax.Array:
    """Waypoints [N, T, 2] predicted on the (rotated) frames of `env_state` -> the vehicle frame the PID drives in."""
    centre = self.config.lidar.position[:2]
    return jax.vmap(lambda w, a: augment.rotate_about(w, -a, centre))(waypoints, self.lidar_rotation(env_state))

  def policy_fn(self, params, env_state, frames, state: BehaviourState, rng: jax.Array):
    """Actions [N, 3] (steer, throttle, brake) of the behaviour policy (`mfjax.train.behaviour`), and its new state."""
    actions, state, _ = self.behaviour.act(params, env_state, frames, state, rng)
    return actions, state

  # -- state -----------------------------------------------------------------
  def _init_device(self, rng: jax.Array, devices: int) -> tuple[Any, Any, BehaviourState]:
    """One device's envs, empty replay ring and policy states (no device axis)."""
    rollout = self.rollout_config
    num = _split_devices(rollout.num_envs, devices, "rollout.num_envs")
    capacity = _split_devices(rollout.replay_capacity, devices, "rollout.replay_capacity")
    key_env, key_beta = jax.random.split(rng)
    env_state = self.env.reset(jax.random.split(key_env, num))
    stored = jax.eval_shape(lambda s: compact_frames(self.frame_fn(s)), env_state)
    example = jax.tree.map(lambda x: jnp.zeros(x.shape[1:], x.dtype), stored)
    buffer = replay_init(example, capacity)
    return env_state, buffer, self.behaviour.init(key_beta, num)

  def init_key(self, devices: int) -> tuple:
    """What the per-device init reads: the program config, the behaviour's DAgger beta, the device count.

    The env's reset, the replay ring (sized by the frames' shapes and dtypes, not their values) and the
    behaviour's fresh state (drivers drawn with beta, the controller's) depend on nothing else: the
    stage's LiDAR rotation and action noise change frame values and actions, never the init.
    """
    return program_config(self.config), self.dagger_beta, devices

  def init_loop(self, train_state: TrainState, mesh: Mesh, seed: int) -> LoopState:
    """Fresh envs, buffers and policies on every device of `mesh`, plus the replicated train state.

    The per-device init is traced and compiled once per `init_key` in a process: every world of an equal
    key (a run's pretraining and imitation worlds, a later run's, a dataset recorder's) only runs it.
    """
    devices = mesh.devices.size
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), 1), devices)
    init = self._init_programs.get(devices)
    if init is None:
      init = self._init_programs[devices] = _shared_init(self, devices)
    env_state, buffer, policy = init(keys)
    loop = LoopState(train=train_state, env_state=env_state, buffer=buffer, policy_state=policy,
                     rng=jax.random.key_data(jax.random.fold_in(jax.random.key(seed), 2)))
    return jax.device_put(loop, self.loop_shardings(loop, mesh))

  def init_cache_sizes(self) -> dict[int, int]:
    """Compiled executables of `init_loop`'s per-device init, by device count ({1: 1} after any number of runs)."""
    return {devices: init._cache_size() for devices, init in self._init_programs.items()}

  @staticmethod
  def loop_specs(loop: LoopState) -> LoopState:
    """PartitionSpecs: per-device leaves sharded on their leading [devices] axis, the rest replicated."""
    return LoopState(
        train=jax.tree.map(lambda _: P(), loop.train),
        env_state=jax.tree.map(lambda _: P(DATA_AXIS), loop.env_state),
        buffer=jax.tree.map(lambda _: P(DATA_AXIS), loop.buffer),
        policy_state=jax.tree.map(lambda _: P(DATA_AXIS), loop.policy_state),
        rng=P(),
    )

  def loop_shardings(self, loop: LoopState, mesh: Mesh) -> LoopState:
    return jax.tree.map(lambda spec: NamedSharding(mesh, spec), self.loop_specs(loop),
                        is_leaf=lambda x: isinstance(x, P))

  # -- compiled functions ------------------------------------------------------
  def _local(self, fn):
    """Wraps fn(loop without device axis) -> (loop, out) for shard_map blocks of size 1 on the device axis."""

    def wrapped(loop: LoopState):
      squeeze = lambda tree: jax.tree.map(lambda x: x[0], tree)
      expand = lambda tree: jax.tree.map(lambda x: x[None], tree)
      local = loop.replace(env_state=squeeze(loop.env_state), buffer=squeeze(loop.buffer),
                           policy_state=squeeze(loop.policy_state))
      local, out = fn(local)
      return local.replace(env_state=expand(local.env_state), buffer=expand(local.buffer),
                           policy_state=expand(local.policy_state)), out

    return wrapped

  def loop_programs(self, step: Callable, mesh: Mesh, abstract_loop: LoopState) -> "LoopPrograms":
    """The in-loop iteration as jitted programs over `mesh`: collect, sample and `step`.

    `step(train_state, inputs, labels) -> (train_state, metrics)` is the
    data-parallel update on a global batch sharded over 'data'
    (`parallel_update(make_update_fn(..., axis_name='data'), mesh)`, the
    same program offline training runs).
    """
    rollout, train = self.rollout_config, self.config.train
    batch = _split_devices(train.batch_size, mesh.devices.size, "train.batch_size")
    collect = make_collect(self.env, self.frame_fn, self.policy_fn, rollout.frames_per_iteration,
                           rollout.action_repeat, axis_name=DATA_AXIS, store=compact_frames)
    sample = make_sample(batch, axis_name=DATA_AXIS, load=expand_frames)
    specs = self.loop_specs(abstract_loop)

    def sample_local(buffer, rng):
      return sample(jax.tree.map(lambda x: x[0], buffer), rng)

    mapped = jax.shard_map(sample_local, mesh=mesh, in_specs=(specs.buffer, P()), out_specs=(P(DATA_AXIS), P()),
                           check_vma=False)
    named = lambda buffer, rng: mapped(buffer, rng)  # noqa: E731
    named.__name__ = named.__qualname__ = "sample_iteration_batch"  # what jax.log_compiles reports
    shardings = self.loop_shardings(abstract_loop, mesh)
    replicated = NamedSharding(mesh, P())
    sampler = compile_options.jit(named, in_shardings=(shardings.buffer, replicated),
                      out_shardings=(NamedSharding(mesh, P(DATA_AXIS)), replicated))
    return LoopPrograms(collect=self._jit_loop_fn(collect, "collect_frames", mesh, abstract_loop), sample=sampler,
                        step=step, updates_per_iteration=rollout.updates_per_iteration)

  def _jit_loop_fn(self, fn, name: str, mesh: Mesh, abstract_loop: LoopState):
    """jit(shard_map(fn)) for fn(local loop) -> (loop, replicated out), donating the loop; compiled once per run.

    The shardings are pinned on both sides: left to itself, jit returns some
    [devices]-axis leaves with an equivalent but different sharding (P() for
    P('data') on a 1-device mesh), and the next call compiles a second time.
    """
    specs = self.loop_specs(abstract_loop)
    mapped = jax.shard_map(self._local(fn), mesh=mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False)
    named = lambda loop: mapped(loop)  # noqa: E731
    named.__name__ = named.__qualname__ = name  # what jax.log_compiles reports
    shardings = self.loop_shardings(abstract_loop, mesh)
    return compile_options.jit(named, in_shardings=(shardings,), out_shardings=(shardings, NamedSharding(mesh, P())),
                   donate_argnums=0)


@dataclasses.dataclass(frozen=True)
class LoopPrograms:
  """One in-loop training iteration as three jitted programs (`DrivingWorld.loop_programs`).

  `programs(loop) -> (loop, metrics)` collects K frames per env into the
  replay rings, then M times samples a global batch and updates; metrics
  are the update's (means over the M updates) plus the collect stats
  'buffer_size' (frames, summed over devices) and 'reward'.
  `programs.warm(loop) -> (loop, buffer_size)` only collects. Split rather
  than fused, the rollout compiles once for the warm-up and the iteration,
  and the update is offline training's program: computed key for key like
  `mfjax.train.rollout.make_train_iteration`.
  """

  collect: Callable  # loop -> (loop, {'buffer_size', 'reward'}), the loop donated
  sample: Callable  # (buffer, rng) -> ((inputs, labels) [global batch, ...] sharded over 'data', rng)
  step: Callable  # (train_state, inputs, labels) -> (train_state, metrics)
  updates_per_iteration: int  # M

  def warm(self, loop: LoopState) -> tuple[LoopState, jax.Array]:
    loop, stats = self.collect(loop)
    return loop, stats["buffer_size"]

  def __call__(self, loop: LoopState) -> tuple[LoopState, dict]:
    loop, stats = self.collect(loop)
    train, rng, history = loop.train, loop.rng, []
    for _ in range(self.updates_per_iteration):
      (inputs, labels), rng = self.sample(loop.buffer, rng)
      train, metrics = self.step(train, inputs, labels)
      history.append(metrics)
    metrics = history[0] if len(history) == 1 else jax.tree.map(lambda *v: jnp.mean(jnp.stack(v)), *history)
    return loop.replace(train=train, rng=rng), {**metrics, **stats}

  def cache_sizes(self) -> dict:
    """Compiled executables per program ({'collect': 1, 'sample': 1, 'step': 1} after any number of calls)."""
    return {name: getattr(self, name)._cache_size() for name in ("collect", "sample", "step")}
