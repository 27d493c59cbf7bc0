"""The train state pytree: params, optimizer state, step and rng."""

from __future__ import annotations

import functools
from typing import Any, Callable

import flax.struct
import jax
import optax

from mfjax.configs import Config
from mfjax.models import MaskFuser, build_model
from mfjax.train.optimizer import make_optimizer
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


@functools.lru_cache(maxsize=4)
def config_initialiser(config: Config) -> tuple[Any, optax.GradientTransformation, Callable, Callable]:
  """(model, optimizer, init(inputs, key) -> TrainState, optimizer.init) of a run's config, the last two jitted.

  Built once per config in a process, so training runs and `load_run` of the
  same config share one trace (and one compile) of the initialiser.
  """
  model = build_model(config)
  optimizer = make_optimizer(config.optimizer, config.train.steps)
  return model, optimizer, jax.jit(lambda inputs, key: init_train_state(model, optimizer, inputs, key)), \
      jax.jit(optimizer.init)
