"""The paper's optimizer: AdamW (lr 1e-4, weight decay 0.01, betas 0.9 / 0.999), lr x0.1 after 30/41 of the run.

The whole chain runs on the parameters raveled into one vector
(`optax.flatten`): AdamW and global-norm clipping are elementwise, so the
arithmetic is the same as leaf by leaf, but the compiled update has a
handful of optimizer kernels instead of about ten per parameter leaf. On
XLA CPU that count, not the arithmetic, is what small models pay for, in
compile time and in per-step overhead (BUILD_NOTES, "Test suite speed").
The optimizer state is correspondingly two flat vectors (mu, nu) and counts.

The step of the learning-rate decay is a value in the optimizer state
(`StepDecayState.decay_step`), not a constant of the compiled update: runs
that differ only in their length share one compiled program
(`mfjax.train.state.program_config`). `make_optimizer(config, total_steps)`
initialises it at `decay_step(config, total_steps)`; `set_decay_step`
places it in an existing state. The rate is the one of
`learning_rate_schedule` (optax's piecewise-constant schedule), step for step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from mfjax.configs import OptimizerConfig


class StepDecayState(NamedTuple):
  """The state of `scale_by_step_decay`."""

  count: jax.Array  # [] int32, updates taken
  decay_step: jax.Array  # [] int32, the first update at the decayed rate


def decay_step(config: OptimizerConfig, total_steps: int) -> int:
  """The first step at the decayed rate: round(decay_at_fraction * total_steps)."""
  return int(round(config.decay_at_fraction * total_steps))


def learning_rate_schedule(config: OptimizerConfig, total_steps: int) -> optax.Schedule:
  """Piecewise constant: `learning_rate` until decay_at_fraction * total_steps, then x decay_factor."""
  return optax.piecewise_constant_schedule(config.learning_rate, {decay_step(config, total_steps): config.decay_factor})


def scale_by_step_decay(learning_rate: float, decay_factor: float, first_step: int) -> optax.GradientTransformation:
  """Scales updates by -learning_rate, x decay_factor from update `decay_step` (a state value) on.

  The same arithmetic as `optax.scale_by_learning_rate` with
  `optax.piecewise_constant_schedule(learning_rate, {decay_step: decay_factor})`,
  with the boundary read from the state instead of baked into the program.
  """

  def init_fn(params):
    del params
    return StepDecayState(count=jnp.zeros([], jnp.int32), decay_step=jnp.asarray(first_step, jnp.int32))

  def update_fn(updates, state, params=None):
    del params
    indicator = jnp.maximum(0.0, jnp.sign(state.decay_step - state.count))  # optax's piecewise-constant rule
    rate = learning_rate * indicator + (1 - indicator) * decay_factor * learning_rate
    updates = jax.tree.map(lambda g: jnp.array(-rate, dtype=g.dtype) * g, updates)
    return updates, StepDecayState(count=optax.safe_increment(state.count), decay_step=state.decay_step)

  return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(config: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
  """AdamW with the step decay and, when grad_clip_norm > 0, global-norm clipping first, on raveled parameters.

  Equal to `optax.adamw(learning_rate_schedule(config, total_steps), ...)` update for update.
  """
  adamw = optax.chain(
      optax.scale_by_adam(b1=config.b1, b2=config.b2),
      optax.add_decayed_weights(config.weight_decay),
      scale_by_step_decay(config.learning_rate, config.decay_factor, decay_step(config, total_steps)),
  )
  if config.grad_clip_norm > 0:
    adamw = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adamw)
  return optax.flatten(adamw)


def set_decay_step(opt_state, step: int):
  """`opt_state` (of `make_optimizer`) with its decay at `step`, as for a run of another length."""
  return optax.tree_utils.tree_set(opt_state, decay_step=jnp.asarray(step, jnp.int32))
