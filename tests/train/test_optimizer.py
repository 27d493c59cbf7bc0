"""The paper's optimizer: optax's AdamW with the piecewise-constant decay, update for update, the decay step a state value."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mfjax.configs import OptimizerConfig, get_config, initialiser_config
from mfjax.train import decay_step, learning_rate_schedule, make_optimizer, program_config, set_decay_step


def _params():
  return {"w": jnp.linspace(-1.0, 1.0, 12).reshape(3, 4), "b": jnp.full((5,), 0.5)}


def _reference(config: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
  """optax's own AdamW with its piecewise-constant schedule (clipping first), leaf by leaf."""
  adamw = optax.adamw(learning_rate_schedule(config, total_steps), b1=config.b1, b2=config.b2,
                      weight_decay=config.weight_decay)
  return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adamw) if config.grad_clip_norm > 0 else adamw


def _run(optimizer, opt_state, steps):
  params, out = _params(), []
  update = jax.jit(optimizer.update)
  for i in range(steps):
    grads = jax.tree.map(lambda x: jnp.sin(3.0 * x * (i + 1)) * (i + 1), params)  # norms above the clip
    updates, opt_state = update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    out.append(params)
  return out


@pytest.mark.parametrize("clip", [0.0, 1.0])
def test_updates_equal_optax_adamw_with_the_piecewise_schedule_across_the_decay(clip):
  config = OptimizerConfig(learning_rate=1e-2, grad_clip_norm=clip)
  total = 11  # decay at round(30 / 41 * 11) = 8: steps 0-7 at 1e-2, 8-10 at 1e-3
  assert decay_step(config, total) == 8
  ours, ref = make_optimizer(config, total), _reference(config, total)
  for a, b in zip(_run(ours, ours.init(_params()), total), _run(ref, ref.init(_params()), total)):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=2e-7)


def test_set_decay_step_gives_the_optimizer_of_another_run_length():
  config = OptimizerConfig(learning_rate=1e-2)
  long_run = make_optimizer(config, 1000)  # decay at 732
  moved = set_decay_step(long_run.init(_params()), decay_step(config, 11))
  short = make_optimizer(config, 11)
  for a, b in zip(_run(long_run, moved, 11), _run(short, short.init(_params()), 11)):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # Without the move the long run's rate is still undecayed at step 8: the updates differ.
  unmoved = _run(long_run, long_run.init(_params()), 11)[-1]
  assert np.max(np.abs(np.asarray(unmoved["w"]) - np.asarray(_run(short, short.init(_params()), 11)[-1]["w"]))) > 1e-4


def test_program_config_forgets_only_what_no_program_reads():
  config = get_config("tiny")
  longer = get_config("tiny", overrides=["train.steps=120", "train.log_every=7", "train.checkpoint_every=60",
                                         "train.keep_checkpoints=1", "train.seed=3",
                                         "rollout.warmup_frames=64"])
  assert program_config(config) == program_config(longer) and config != longer
  for override in ("train.batch_size=8", "train.pretrain_mask_ratio=0.5", "optimizer.decay_at_fraction=0.5",
                   "rollout.num_envs=8", "model.vit_layers=3"):
    other = get_config("tiny", overrides=[override])
    assert program_config(other) != program_config(config), override
  assert dataclasses.asdict(program_config(config))["train"]["steps"] == 1
  # The initialiser reads only the network and optimizer sections.
  other_run = get_config("tiny", overrides=["rollout.dagger_beta=1.0", "train.augment_mask_ratio=0.25",
                                            "loss.waypoints=2.0"])
  assert initialiser_config(other_run) == initialiser_config(config)
  for override in ("model.vit_layers=3", "camera.height=64", "optimizer.b1=0.8"):
    assert initialiser_config(get_config("tiny", overrides=[override])) != initialiser_config(config), override
