"""The pure update step of both training stages, written for a named data axis.

`update(state, inputs, labels, sample_ids) -> (state, metrics)`:

    rng        = fold_in(state.rng, state.step)
    mask noise = per-sample, from (rng, sample id)    # masks do not depend on sharding
    augmentation = per-sample ratio and patches, from fold_in(rng, 3) and fold_in(rng, 1)  # imitation
    dropout    = from fold_in(rng, 2) (and the device index under a data axis)
    grads      = d objective / d params                # this device's shard, on the stage's terms
    grads, metrics = pmean(., axis_name)               # when axis_name is set
    params     = AdamW(params, grads)
    metrics['finite'] = 1.0 if the terms, grads, params and optimizer state are all finite, else 0.0

With `axis_name=None` it is a plain single-device step; with a name it runs
under `jax.shard_map` (mesh axis) or `jax.pmap` (axis_name) unchanged, and the
loss normalisers are averaged over the axis (mfjax.losses) so that 1 and D
devices compute the same update for the same global batch.

The terms are `mfjax.losses.stage_terms(stage, config.loss)`: in pretraining
`loss.pretrain_objective` ('paper' by default: reconstruction + perception
auxiliaries, no waypoint term). Dropout (TransFuser's GPT, `model.gpt_dropout`)
is active in training: the objective gets a 'dropout' rng. Flax draws a
dropout mask per device over its local batch, so unlike the MAE masks the
dropout masks (not the expected update) depend on how the batch is split.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, Optional

import jax
import jax.numpy as jnp
import optax

from mfjax.encodings import num_tokens
from mfjax.layers.masking import per_sample_noise
from mfjax.losses import stage_terms
from mfjax.models import MaskFuser
from mfjax.objective import objective
from mfjax.sensors.damage import TOKEN_MODES, check_token_ratios, damage_inputs
from mfjax.train.state import TrainState
from mfjax.types import Labels, SensorInput

Stage = Literal["pretrain", "imitation"]


def stage_masking(model: MaskFuser, stage: Stage) -> tuple[float, bool]:
  """(token mask_ratio, reconstruct) of a stage: MAE pretraining, or imitation (no token masking)."""
  train = model.config.train
  if stage == "pretrain":
    if model.config.model.late_fusion == "cnn":
      raise ValueError("pretraining masks tokens and needs a ViT late fusion; model.late_fusion is 'cnn'")
    return train.pretrain_mask_ratio, True
  if stage == "imitation":
    return 0.0, False
  raise ValueError(f"stage must be 'pretrain' or 'imitation', got {stage!r}")


def augment_ratios(rng: jax.Array, sample_ids: jax.Array, ratio: float, draw: str = "fixed") -> float | jax.Array:
  """The masked augmentation's ratio of each sample (`train.augment_ratio_draw`).

  'fixed': `ratio` itself, every sample alike. 'uniform': [B] float32, each
  sample's ratio uniform in [0, `ratio`), drawn from (fold_in(rng, i), i its
  global id in `sample_ids` [B] int32), so it does not depend on sharding.
  """
  if draw == "fixed":
    return ratio
  if draw == "uniform":
    return jax.vmap(lambda i: ratio * jax.random.uniform(jax.random.fold_in(rng, i)))(sample_ids)
  raise ValueError(f"train.augment_ratio_draw must be 'fixed' or 'uniform', got {draw!r}")


def augment_inputs(inputs: SensorInput, rng: jax.Array, sample_ids: jax.Array, ratio: float | jax.Array, patch_px: int,
                   damage: str = "patch", lidar=None) -> SensorInput:
  """Masked-input augmentation: the sensor damage `damage` (default: `ratio` of camera and BEV patches blanked).

  `ratio` is a float or a [B] array (one per sample, `augment_ratios`).

  The same damage as the sensor-damage evaluation (`mfjax.sensors.damage`), on
  raw inputs (raw LiDAR points too, for the pillar encoder), so that it also
  serves the CNN (TransFuser) baseline, as the paper's fine-tuned baselines.
  Each sample's damage depends only on (rng, its global sample id). 'token'
  damage is not an input damage: the update masks the tokens instead.
  """
  keys = jax.vmap(lambda i: jax.random.fold_in(rng, i))(sample_ids)
  return damage_inputs(keys, inputs, ratio, patch_px, lidar, damage, mode="frame", frame=0)[0]  # key fold_in(k, 0), as before


def all_finite(tree) -> jax.Array:
  """[] float32: 1.0 when every float leaf of `tree` is free of NaN and inf, else 0.0 (one flag for the step).

  The leaves are raveled into one vector and checked by one reduction, so
  the check compiles to one kernel however many leaves the tree has.
  """
  leaves = [jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
  if not leaves:
    return jnp.ones((), jnp.float32)
  return jnp.all(jnp.isfinite(jnp.concatenate(leaves))).astype(jnp.float32)


def global_norm(tree) -> jax.Array:
  """[] float32: the L2 norm of all leaves of `tree` together, as `optax.global_norm`, over one raveled vector."""
  return jnp.sqrt(jnp.sum(jnp.square(jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)]))))


def make_update_fn(
    model: MaskFuser, optimizer: optax.GradientTransformation, stage: Stage, axis_name: Optional[str] = None
) -> Callable[[TrainState, SensorInput, Optional[Labels], jax.Array], tuple[TrainState, dict]]:
  """Returns the pure update of `stage` (see the module docstring).

  `sample_ids` [B_local] int32 are the global indices of the shard's samples
  in the global batch (0..B-1 on one device), used only to draw their masks.
  """
  mask_ratio, reconstruct = stage_masking(model, stage)
  include = stage_terms(stage, model.config.loss)
  length = num_tokens(model.config)
  augment = model.config.train.augment_mask_ratio if stage == "imitation" else 0.0
  damage = model.config.train.augment_damage
  draw = model.config.train.augment_ratio_draw
  if augment > 0 and damage in TOKEN_MODES:  # masked augmentation of the joint tokens: MAE masking in imitation
    check_token_ratios(model.config, [augment])  # refuses TransFuser / CNN rows, and ratios that hide every token
    mask_ratio, augment = augment, 0.0
  patch_px = model.config.model.token_px

  def update(state: TrainState, inputs: SensorInput, labels: Optional[Labels], sample_ids: jax.Array):
    rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
    noise = per_sample_noise(rng, sample_ids, length) if mask_ratio > 0 else None
    if augment > 0:
      ratio = augment_ratios(jax.random.fold_in(rng, 3), sample_ids, augment, draw)
      inputs = augment_inputs(inputs, jax.random.fold_in(rng, 1), sample_ids, ratio, patch_px, damage,
                              model.config.lidar)
    dropout_rng = jax.random.fold_in(rng, 2)
    if axis_name is not None:
      dropout_rng = jax.random.fold_in(dropout_rng, jax.lax.axis_index(axis_name))

    def loss_fn(params):
      return objective(params, model, inputs, labels, dropout_rng, mask_ratio, reconstruct, noise, axis_name, include)

    (_, (terms, _, _)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    if axis_name is not None:
      grads, terms = jax.lax.pmean((grads, terms), axis_name)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(terms, grad_norm=global_norm(grads), finite=all_finite((terms, grads, params, opt_state)))
    new_state = state.replace(params=params, opt_state=opt_state, step=state.step + 1)
    return new_state, metrics

  return update
