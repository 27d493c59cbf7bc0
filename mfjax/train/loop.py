"""The training loop: a thin Python loop around one compiled, data-parallel update.

`run_training(config, stage, run_dir, batch_fn)` trains `config.train.steps`
steps of `stage` ('pretrain' or 'imitation'):

  * `batch_fn(step) -> (SensorInput, Labels | None)` gives the global batch of
    a step; it must depend only on the step so that a resumed run sees the
    same data as an uninterrupted one;
  * the update is compiled once (shard_map over the 'data' mesh by default,
    or pmap) and called with the batch split over the devices;
  * metrics go to RUN/metrics.jsonl every `train.log_every` steps, with a tqdm
    progress bar showing the loss and samples/s;
  * checkpoints (orbax, async, last k) every `train.checkpoint_every` steps and
    at the end; `resume=True` continues from the latest one, `init_from` starts
    from another run's parameters (pretraining -> imitation).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal, Optional

import jax
from tqdm.auto import tqdm

from mfjax.configs import Config
from mfjax.models import MaskFuser
from mfjax.train.checkpoint import Checkpointer, restore_params
from mfjax.train.metrics import MetricsWriter
from mfjax.train.optimizer import make_optimizer
from mfjax.train.parallel import check_divisible, data_mesh, parallel_update, replicate, shard_batch
from mfjax.train.state import TrainState, create_train_state
from mfjax.train.step import Stage, make_update_fn
from mfjax.types import Labels, SensorInput

BatchFn = Callable[[int], tuple[SensorInput, Optional[Labels]]]


def run_training(
    config: Config,
    stage: Stage,
    run_dir: str,
    batch_fn: BatchFn,
    resume: bool = False,
    init_from: Optional[str] = None,
    num_devices: Optional[int] = None,
    mode: Literal["shard_map", "pmap"] = "shard_map",
    stop_at: Optional[int] = None,
    progress: bool = True,
) -> TrainState:
  """Trains and returns the final state (see the module docstring).

  `stop_at` ends the loop early after that many total steps (as if the run
  had been killed there), for tests and for splitting a run.
  """
  config.validate()
  train = config.train
  checkpointer = Checkpointer(run_dir, config, resume=resume)
  model = MaskFuser(config)
  optimizer = make_optimizer(config.optimizer, train.steps)
  mesh = data_mesh(num_devices)
  check_divisible(train.batch_size, mesh.devices.size)
  inputs, labels = batch_fn(0)
  if inputs.batch_size != train.batch_size:
    raise ValueError(f"batch_fn gives batches of {inputs.batch_size}, train.batch_size is {train.batch_size}")
  state = jax.jit(lambda x: create_train_state(model, optimizer, x, train.seed))(inputs)
  if init_from is not None:
    state = state.replace(params=restore_params(init_from, state))
    state = state.replace(opt_state=optimizer.init(state.params))
  if resume and checkpointer.latest_step() is not None:
    state = checkpointer.restore(state)
  step_fn = parallel_update(make_update_fn(model, optimizer, stage, axis_name="data"), mesh, mode)
  if mode == "shard_map":
    state = replicate(state, mesh)
  writer = MetricsWriter(run_dir)
  first, last = int(state.step), train.steps if stop_at is None else min(stop_at, train.steps)
  bar = tqdm(range(first, last), initial=first, total=train.steps, desc=stage, disable=not progress, dynamic_ncols=True)
  tick, tick_step = time.perf_counter(), first
  for step in bar:
    inputs, labels = batch_fn(step)
    if mode == "shard_map":
      inputs, labels = shard_batch(inputs, mesh), shard_batch(labels, mesh)
    state, metrics = step_fn(state, inputs, labels)
    done = step + 1
    if done % train.log_every == 0 or done == last:
      metrics = jax.device_get(metrics)
      now = time.perf_counter()
      samples_per_s = (done - tick_step) * train.batch_size / max(now - tick, 1e-9)
      tick, tick_step = now, done
      row = writer.write(done, dict(metrics, samples_per_s=samples_per_s))
      bar.set_postfix(loss=f"{row['total']:.4f}", samples_per_s=f"{samples_per_s:.1f}")
    if done % train.checkpoint_every == 0 or done == last:
      checkpointer.save(done, state, force=True)
  checkpointer.close()
  return state


def synthetic_batch_fn(config: Config, seed: int = 0) -> BatchFn:
  """Synthetic frames (mfjax.synthetic) as a function of the step, for tests and benchmarks."""
  from mfjax.synthetic import random_batch

  make = jax.jit(lambda step: random_batch(jax.random.fold_in(jax.random.key(seed), step), config, config.train.batch_size))
  return lambda step: make(step)
