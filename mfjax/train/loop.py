"""The training loop: a thin Python loop around one compiled, data-parallel function.

`run_training(config, stage, run_dir)` trains `config.train.steps` gradient
steps of `stage` ('pretrain' or 'imitation'). The data comes from one of:

  * the driving world, in the loop (default, `batch_fn=None`): every
    iteration records `rollout.frames_per_iteration` frames from each of
    `rollout.num_envs` envs into the replay ring and takes
    `rollout.updates_per_iteration` gradient steps on batches sampled from
    it (mfjax.train.driving); the ring is first filled with
    `rollout.warmup_frames` frames;
  * `batch_fn(step) -> (SensorInput, Labels | None)`, the global batch of a
    step (offline shards, synthetic data); it must depend only on the step so
    that a resumed run sees the same data as an uninterrupted one.

Either way the update is `make_update_fn(..., axis_name='data')` under
`shard_map` over the 'data' mesh (offline batches can also use `pmap`).
Metrics go to RUN/metrics.jsonl every `train.log_every` steps, with a tqdm
bar showing the loss and samples/s; checkpoints (orbax, async, last k) every
`train.checkpoint_every` steps and at the end. `resume=True` continues from
the latest one (in-loop runs also restore the envs, replay ring and rollout
rng, so the resumed run ends where an uninterrupted one would);
`init_from` starts from another run's parameters (pretraining -> imitation),
or from an exported driving model's (`restore_params`).
`train_stage` is a run as the command line starts it (`experiments.pretrain`
/ `experiments.train`): argument checks before anything is written, the
offline shards of `dataset` or the loop, then RUN/loss_curves.png.

In one process, runs of an equal (program config, stage, mesh, mode) share
their model, optimizer and jitted programs (`_programs`): a resumed or
repeated run, or one that differs only in its length, logging, checkpoints,
seed or warm-up (`mfjax.train.state.program_config`), traces and compiles
nothing that an earlier one already did. In-loop and offline runs of a
config share the update program.

The loop stops early, and raises, on a non-finite loss, gradient or update
(NonFiniteError; the state is not saved, the last finite checkpoint is
kept) and on SIGINT / SIGTERM (TrainingInterrupted, after the current step
and a final checkpoint); see mfjax.train.stops.
"""

from __future__ import annotations

import functools
import os
import signal
import time
from collections.abc import Callable
from typing import Any, Literal, Optional

import jax
from tqdm.auto import tqdm

from mfjax.checkpoints import is_exported_model
from mfjax.configs import Config, TrainConfig
from mfjax.exceptions import NonFiniteError, TrainingInterrupted
from mfjax.train.checkpoint import Checkpointer, check_init_from, restore_params
from mfjax.train.metrics import MetricsWriter, plot_loss_curves
from mfjax.train.parallel import check_divisible, data_mesh, parallel_update, replicate, shard_batch
from mfjax.train.state import TrainState, config_initialiser, example_inputs, program_config
from mfjax.train.stops import StopSignals, first_non_finite
from mfjax.train.step import Stage, make_update_fn
from mfjax.types import Labels, SensorInput

BatchFn = Callable[[int], tuple[SensorInput, Optional[Labels]]]


class _BatchSource:
  """One update per call, on batch_fn(step)."""

  steps_per_call = 1
  frames_per_call = 0

  def __init__(self, state, programs: "_Programs", mesh, mode, batch_fn: BatchFn):
    self.state, self.mesh, self.mode, self.batch_fn = state, mesh, mode, batch_fn
    self.step_fn = programs.step(mesh, mode)
    self.state = replicate(state, mesh)  # as the step returns it (pmap too), so its second call compiles nothing

    self.step = int(state.step)

  def restore(self, checkpointer: Checkpointer) -> None:
    self.state = checkpointer.restore(self.state)
    self.step = int(self.state.step)

  def warmup(self) -> None:
    pass

  def advance(self) -> dict:
    inputs, labels = self.batch_fn(self.step)
    if self.mode == "shard_map":
      inputs, labels = shard_batch(inputs, self.mesh), shard_batch(labels, self.mesh)
    self.state, metrics = self.step_fn(self.state, inputs, labels)
    self.step += 1
    return metrics

  def save(self, checkpointer: Checkpointer, step: int) -> None:
    checkpointer.save(step, self.state, force=True)


class _RolloutSource:
  """M updates per call, on frames the call itself records in the driving world."""

  def __init__(self, state, programs: "_Programs", mesh, config: Config, stage: Stage):
    from mfjax.train.driving import DrivingWorld

    rollout = config.rollout
    if programs.world is None:
      programs.world = DrivingWorld(programs.config, stage=stage)  # the stage's behaviour and augmentation
    self.world = programs.world
    self.loop = self.world.init_loop(replicate(state, mesh), mesh, config.train.seed)
    if programs.loop is None:  # their shardings are pinned to the loop's structure, the same for every run
      programs.loop = self.world.loop_programs(programs.step(mesh, "shard_map"), mesh, self.loop)
    self.programs = programs.loop
    self.steps_per_call = rollout.updates_per_iteration
    self.frames_per_call = rollout.num_envs * rollout.frames_per_iteration
    self.warmup_frames = min(rollout.warmup_frames, rollout.replay_capacity)

  @property
  def state(self) -> TrainState:
    return self.loop.train

  def _rest(self, loop) -> dict:
    return {"env_state": loop.env_state, "buffer": loop.buffer, "policy_state": loop.policy_state, "rng": loop.rng}

  def restore(self, checkpointer: Checkpointer) -> None:
    train, rest = checkpointer.restore(self.loop.train, abstract_loop=self._rest(self.loop))
    self.loop = self.loop.replace(train=train, **rest)

  def warmup(self) -> None:
    frames = 0
    while frames < self.warmup_frames:
      self.loop, size = self.programs.warm(self.loop)
      frames = int(size)

  def advance(self) -> dict:
    self.loop, metrics = self.programs(self.loop)
    return metrics

  def save(self, checkpointer: Checkpointer, step: int) -> None:
    checkpointer.save(step, self.loop.train, loop=self._rest(self.loop), force=True)


class _Programs:
  """A run's model, optimizer and jitted programs, built once per (program config, stage, mesh, mode) in a process.

  The jitted functions are built on first use (the in-loop ones need the
  first run's loop for their shardings) and kept, so a second `run_training`
  of an equal program config in the same process (a resumed run, `init_from`
  runs, a run of another length, offline and in-loop runs, tests) reuses
  their traces and compiled executables instead of tracing, lowering and
  compiling everything again. The initialiser is shared by both stages of a
  config (`config_initialiser`).
  """

  def __init__(self, config: Config, stage: Stage):
    self.config = config  # program_config(the first run's config)
    self.model, self.optimizer, _, _ = config_initialiser(config)
    self.update = make_update_fn(self.model, self.optimizer, stage, axis_name="data")
    self.step_fn: Optional[Callable] = None  # parallel_update(update), offline and in the loop
    self.world: Any = None  # in the loop: DrivingWorld and its programs (collect, sample, step)
    self.loop: Any = None  # mfjax.train.driving.LoopPrograms

  def step(self, mesh: Any, mode: str) -> Callable:
    """The jitted data-parallel update (state, inputs, labels) -> (state, metrics) (`parallel_update`)."""
    if self.step_fn is None:
      self.step_fn = parallel_update(self.update, mesh, mode)
    return self.step_fn


@functools.lru_cache(maxsize=4)
def _programs(config: Config, stage: Stage, mesh: Any, mode: str) -> _Programs:
  del mesh, mode  # part of the key: the programs built for them differ
  return _Programs(config, stage)


def _crossed(before: int, after: int, every: int) -> bool:
  return after // every > before // every


def run_training(
    config: Config,
    stage: Stage,
    run_dir: str,
    batch_fn: Optional[BatchFn] = None,
    resume: bool = False,
    init_from: Optional[str] = None,
    num_devices: Optional[int] = None,
    mode: Literal["shard_map", "pmap"] = "shard_map",
    stop_at: Optional[int] = None,
    progress: bool = True,
) -> TrainState:
  """Trains and returns the final state (see the module docstring).

  `stop_at` ends the loop early after that many total steps (as if the run
  had been killed there), for tests and for splitting a run. Raises
  NonFiniteError (nothing non-finite saved) or TrainingInterrupted (after a
  final checkpoint) when the run stops early; RUN/run.lock is held throughout.
  """
  config.validate()
  train = config.train
  if num_devices is not None and num_devices < 1:
    raise ValueError(f"num_devices must be >= 1 (or None for all devices), got {num_devices}")
  mesh = data_mesh(num_devices)
  check_divisible(train.batch_size, mesh.devices.size)
  in_loop = batch_fn is None
  if in_loop and mode != "shard_map":
    raise ValueError("in-loop rollouts run under shard_map; mode='pmap' is for batch_fn (offline) data")
  if in_loop:
    per_call = config.rollout.updates_per_iteration
    for name, value in (("train.steps", train.steps), ("stop_at", stop_at)):
      if value is not None and value % per_call:
        raise ValueError(f"{name}={value} must be a multiple of rollout.updates_per_iteration={per_call}")
  if init_from is not None:
    check_init_from(init_from, config)  # names differing config fields before anything is compiled
  checkpointer = Checkpointer(run_dir, config, resume=resume, stage=stage)  # the lock, held until the end
  try:
    programs = _programs(program_config(config), stage, mesh, mode)
    _, _, init, reinit_optimizer = config_initialiser(config)  # the same program, this run's decay step
    if not in_loop:
      first, _ = batch_fn(0)
      if first.batch_size != train.batch_size:
        raise ValueError(f"batch_fn gives batches of {first.batch_size}, train.batch_size is {train.batch_size}")
    # Only the shapes of init's input batch matter: one synthetic batch, so in-loop and offline runs (and the
    # tests' fixtures) run one initialiser program.
    state = init(example_inputs(config), jax.random.key(train.seed))
    if init_from is not None:
      state = state.replace(params=restore_params(init_from, state.params))
      state = state.replace(opt_state=reinit_optimizer(state.params))
    source: Any = (_RolloutSource(state, programs, mesh, config, stage) if in_loop
                   else _BatchSource(state, programs, mesh, mode, batch_fn))
    if checkpointer.resume_step is not None:
      source.restore(checkpointer)
    else:
      source.warmup()
    last = train.steps if stop_at is None else min(stop_at, train.steps)
    return train_loop(source, checkpointer, MetricsWriter(run_dir), train, last, stage, progress)
  finally:
    checkpointer.close()


def train_stage(config: Config, stage: Stage, run_dir: str, *, resume: bool = False, init_from: Optional[str] = None,
                dataset: Optional[str] = None, num_devices: Optional[int] = None,
                progress: bool = True) -> tuple[TrainState, str]:
  """One training run as `experiments.pretrain` / `experiments.train` start it; returns (state, loss-curve PNG).

  Refuses, before anything is written or compiled, a `resume` of a missing
  `run_dir`, an `init_from` that is neither a run with checkpoints/ nor an
  exported model (or is of another network) and a config field that cannot
  work (ConfigError, the world section's included); trains in the loop, or
  on the recorded shards in `dataset` (`mfjax.train.dataset.ShardDataset`);
  then plots RUN/metrics.jsonl to RUN/loss_curves.png.
  """
  if resume and not os.path.isdir(run_dir):
    raise FileNotFoundError(f"--resume: {run_dir} does not exist; drop --resume to start a new run there")
  config.validate()  # every section, the world's included
  if init_from is not None:
    if not (os.path.isdir(os.path.join(init_from, "checkpoints")) or is_exported_model(init_from)):
      raise FileNotFoundError(f"--init_from {init_from}: no checkpoints/ there (expected a training run directory "
                              "or an exported driving model)")
    check_init_from(init_from, config)
  batch_fn = None
  if dataset is not None:
    from mfjax.train.dataset import ShardDataset

    batch_fn = ShardDataset(dataset, config).batch_fn(config.train.batch_size, config.train.seed)
  state = run_training(config, stage, run_dir, batch_fn, resume=resume, init_from=init_from, num_devices=num_devices,
                       progress=progress)
  picture = plot_loss_curves(os.path.join(run_dir, "metrics.jsonl"), os.path.join(run_dir, "loss_curves.png"))
  return state, picture


def train_loop(source: Any, checkpointer: Checkpointer, writer: MetricsWriter, train: TrainConfig, last: int,
               desc: str = "train", progress: bool = True) -> Any:
  """Advances `source` to step `last`, logging, checking finiteness and saving; returns its final state.

  `source` has `.state` (with `.step`), `.advance() -> metrics` (device
  scalars, 'finite' among them), `.save(checkpointer, step)`,
  `.steps_per_call` and `.frames_per_call`. Every call's metrics are kept on
  the device and fetched together at the next log, save or stop, where the
  'finite' flags are checked before anything is saved.
  """
  first = int(source.state.step)
  saved = checkpointer.resume_step
  bar = tqdm(total=train.steps, initial=first, desc=desc, disable=not progress, dynamic_ncols=True)
  tick, tick_step, done = time.perf_counter(), first, first
  history: list[tuple[int, dict]] = []  # (step after the call, device metrics) since the last check
  try:
    with StopSignals() as stops:
      while done < last:
        metrics = source.advance()
        before, done = done, done + source.steps_per_call
        history.append((done, metrics))
        bar.update(source.steps_per_call)
        log = _crossed(before, done, train.log_every) or done >= last
        save = _crossed(before, done, train.checkpoint_every) or done >= last
        stop = stops.signum is not None  # during the last step too: the run is saved whole, and its caller stops
        if not (log or save or stop):
          continue
        fetched, history = jax.device_get(history), []
        bad = first_non_finite(fetched)
        if bad is not None:
          step, terms = bad
          writer.write(step, {k: float(v) for k, v in dict(fetched)[step].items()})
          where = (f"the last finite checkpoint is step {saved} in {checkpointer.directory}" if saved is not None
                   else "no checkpoint had been saved")
          raise NonFiniteError(f"step {step}: non-finite {', '.join(terms)}; stopped without saving that state; "
                               f"{where}")
        if log:
          now = time.perf_counter()
          elapsed = max(now - tick, 1e-9)
          rates = {"samples_per_s": (done - tick_step) * train.batch_size / elapsed}
          if source.frames_per_call:
            rates["frames_per_s"] = (done - tick_step) // source.steps_per_call * source.frames_per_call / elapsed
          tick, tick_step = now, done
          row = writer.write(done, {**{k: float(v) for k, v in fetched[-1][1].items()}, **rates})
          bar.set_postfix(loss=f"{row['total']:.4f}", samples_per_s=f"{rates['samples_per_s']:.1f}")
        if save or stop:
          source.save(checkpointer, done)
          saved = done
        if stop:
          checkpointer.wait()
          name = signal.Signals(stops.signum).name
          if done >= last:
            raise TrainingInterrupted(f"stopped by {name} after step {done}, the run's last: it is finished, its "
                                      f"final checkpoint saved in {checkpointer.directory}", stops.signum)
          raise TrainingInterrupted(f"stopped by {name} after step {done}: checkpoint saved at step {done} in "
                                    f"{checkpointer.directory}; continue with --resume", stops.signum)
  finally:
    bar.close()
  return source.state


@functools.lru_cache(maxsize=8)
def synthetic_batch_fn(config: Config, seed: int = 0) -> BatchFn:
  """Synthetic frames (mfjax.synthetic) as a function of the step, for tests and benchmarks (one jit per config).

  Like the in-loop frames, they carry raw LiDAR points only for `lidar.encoder='pillars'`.
  """
  from mfjax.synthetic import random_batch

  def make(step):
    inputs, labels = random_batch(jax.random.fold_in(jax.random.key(seed), step), config, config.train.batch_size)
    return inputs.for_encoder(config.lidar.encoder), labels

  make = jax.jit(make)
  return lambda step: make(step)
