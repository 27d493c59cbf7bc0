"""The paper's optimizer: AdamW (lr 1e-4, weight decay 0.01, betas 0.9 / 0.999), lr x0.1 after 30/41 of the run.

The whole chain runs on the parameters raveled into one vector
(`optax.flatten`): AdamW and global-norm clipping are elementwise, so the
arithmetic is the same as leaf by leaf, but the compiled update has a
handful of optimizer kernels instead of about ten per parameter leaf. On
XLA CPU that count, not the arithmetic, is what small models pay for, in
compile time and in per-step overhead (BUILD_NOTES, "Test suite speed").
The optimizer state is correspondingly two flat vectors (mu, nu) and a count.
"""

from __future__ import annotations

import optax

from mfjax.configs import OptimizerConfig


def learning_rate_schedule(config: OptimizerConfig, total_steps: int) -> optax.Schedule:
  """Piecewise constant: `learning_rate` until decay_at_fraction * total_steps, then x decay_factor."""
  boundary = int(round(config.decay_at_fraction * total_steps))
  return optax.piecewise_constant_schedule(config.learning_rate, {boundary: config.decay_factor})


def make_optimizer(config: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
  """AdamW with the step decay and, when grad_clip_norm > 0, global-norm clipping first, on raveled parameters."""
  adamw = optax.adamw(
      learning_rate_schedule(config, total_steps), b1=config.b1, b2=config.b2, weight_decay=config.weight_decay
  )
  if config.grad_clip_norm > 0:
    adamw = optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adamw)
  return optax.flatten(adamw)
