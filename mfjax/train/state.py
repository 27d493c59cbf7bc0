"""The train state pytree: params, optimizer state, step and rng."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable

import flax.struct
import jax
import optax

from mfjax.configs import Config, initialiser_config
from mfjax.models import MaskFuser, build_model
from mfjax.train.optimizer import decay_step, make_optimizer, set_decay_step
from mfjax.types import SensorInput


@flax.struct.dataclass
class TrainState:
  """Everything a training run carries from step to step (replicated over the data axis)."""

  params: Any  # Flax params of MaskFuser (with the MAE decoder)
  opt_state: Any  # optax state
  step: jax.Array  # [] int32, gradient steps taken
  rng: jax.Array  # [2] uint32 raw key; per-step keys are fold_in(rng, step)


def init_train_state(model: MaskFuser, optimizer: optax.GradientTransformation, inputs: SensorInput,
                     key: jax.Array) -> TrainState:
  """The initial TrainState from a PRNG key, as a pure function (`create_train_state` is it, jitted).

  The parameter tree is the same for pretraining and imitation, so an
  imitation run can start from a pretraining checkpoint unchanged. CNN late
  fusion (the TransFuser baseline) has no tokens to mask and no decoder.
  """
  masked = model.config.model.late_fusion != "cnn"
  init_key, mask_key, run_key = jax.random.split(key, 3)
  params = model.init({"params": init_key, "masking": mask_key}, inputs, 0.5 if masked else 0.0, masked)
  return TrainState(
      params=params,
      opt_state=optimizer.init(params),
      step=jax.numpy.zeros((), jax.numpy.int32),
      rng=jax.random.key_data(run_key),
  )


def create_train_state(model: MaskFuser, optimizer: optax.GradientTransformation, inputs: SensorInput, seed: int) -> TrainState:
  """Initialises params (including the MAE decoder and reconstruction heads) and the optimizer, in one jitted program.

  Run op by op, Flax's init dispatches (and compiles) thousands of small ops.
  """
  init = jax.jit(lambda inputs, key: init_train_state(model, optimizer, inputs, key))
  return init(inputs, jax.random.key(seed))


# Fields that no compiled program reads (the loop, the checkpointer and the seeds
# passed in at run time read them), and the values `program_config` gives them.
PROGRAM_FREE_FIELDS = {
    "train": {"steps": 1, "log_every": 1, "checkpoint_every": 1, "keep_checkpoints": 1, "seed": 0},
    "rollout": {"warmup_frames": 0},
}


def program_config(config: Config) -> Config:
  """`config` with the fields that no compiled program reads set to fixed values (`PROGRAM_FREE_FIELDS`).

  Runs whose configs differ only in their length, logging, checkpointing,
  seed or warm-up build equal models and programs from it, so in one process
  they share one trace and one compile of each (`config_initialiser`,
  `mfjax.train.loop`). The run's length enters the programs only through
  the optimizer state's decay step, which is a value (`set_decay_step`).
  """
  return dataclasses.replace(config, **{section: dataclasses.replace(getattr(config, section), **fields)
                                        for section, fields in PROGRAM_FREE_FIELDS.items()})


@functools.lru_cache(maxsize=8)
def _model_and_optimizer(config: Config) -> tuple[Any, optax.GradientTransformation]:
  return build_model(config), make_optimizer(config.optimizer, config.train.steps)


@functools.lru_cache(maxsize=4)
def _initialiser(config: Config) -> tuple[Callable, Callable]:
  model, optimizer = _model_and_optimizer(config)
  return jax.jit(lambda inputs, key: init_train_state(model, optimizer, inputs, key)), jax.jit(optimizer.init)


@functools.lru_cache(maxsize=8)
def _example_inputs(config: Config, batch_size: int) -> SensorInput:
  from mfjax.synthetic import random_batch

  return jax.jit(lambda key: random_batch(key, config, batch_size)[0])(jax.random.key(0))


def example_inputs(config: Config) -> SensorInput:
  """A synthetic input batch of `train.batch_size` frames for the initialiser (only its shapes matter).

  One per camera, lidar and model sections and batch size in a process, so
  every caller of `config_initialiser(config)` runs the same program on it.
  """
  return _example_inputs(initialiser_config(config), config.train.batch_size)


def config_initialiser(config: Config) -> tuple[Any, optax.GradientTransformation, Callable, Callable]:
  """(model, optimizer, init(inputs, key) -> TrainState, init_optimizer(params)) of a run's config.

  The model and optimizer are those of `program_config(config)`, built once
  per program config in a process (the update is built from them). The two
  functions run the jitted initialiser of `initialiser_config(config)`,
  shared in a process by every config with the same camera, lidar, model and
  optimizer sections (training runs of any length, stage or objective),
  and place the decay of `config.train.steps` in the optimizer
  state they return.
  """
  model, optimizer = _model_and_optimizer(program_config(config))
  init, init_optimizer = _initialiser(initialiser_config(config))
  step = decay_step(config.optimizer, config.train.steps)

  def init_state(inputs: SensorInput, key: jax.Array) -> TrainState:
    state = init(inputs, key)
    return state.replace(opt_state=set_decay_step(state.opt_state, step))

  def reinit_optimizer(params: Any) -> Any:
    return set_decay_step(init_optimizer(params), step)

  return model, optimizer, init_state, reinit_optimizer
