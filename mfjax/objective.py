"""The training objective: the network's forward pass and every loss term in one pure function.

    loss, (terms, predictions, aux) = objective(params, model, inputs, labels, rng,
                                                mask_ratio=0.75, reconstruct=True)

Pretraining passes `labels=None` for unlabeled frames (reconstruction only)
or labels for the auxiliary tasks, and `include=stage_terms('pretrain', ...)`
to pick the objective; imitation passes labels and `reconstruct=False`
(mask_ratio > 0 there is the masked-input augmentation).
"""

from __future__ import annotations

from typing import Any, Optional

import jax

from mfjax.encodings import token_grids
from mfjax.losses import total_loss
from mfjax.models.factory import Model
from mfjax.models.maskfuser import reconstruction_targets, token_reconstruction_targets
from mfjax.types import Labels, SensorInput


def objective(
    params: Any,
    model: Model,
    inputs: SensorInput,
    labels: Optional[Labels],
    rng: Optional[jax.Array],
    mask_ratio: float = 0.0,
    reconstruct: bool = False,
    mask_noise: Optional[jax.Array] = None,
    axis_name: Optional[str] = None,
    include: Optional[tuple[str, ...]] = None,
) -> tuple[jax.Array, tuple[dict, Any, dict]]:
  """Returns (total loss, (unweighted terms, predictions, aux)); differentiable in `params`.

  `model` is any `mfjax.models.build_model(config)` network. `rng` feeds the
  'masking' stream and, folded, the 'dropout' stream (TransFuser's GPT
  dropout; without an rng the networks run deterministically).
  `mask_noise` [B, N], when given, fixes the masks instead of `rng`.
  `axis_name` names the data axis when called per device (loss normalisers
  are then averaged over it, see `mfjax.losses`). `include` names the loss
  terms to compute (`mfjax.losses.stage_terms`); None computes all the
  inputs allow.
  """
  rngs = {} if rng is None else {"masking": rng, "dropout": jax.random.fold_in(rng, 1)}
  predictions, aux = model.apply(params, inputs, mask_ratio, reconstruct, mask_noise, rngs=rngs)
  targets = masks = None
  if reconstruct:
    if model.config.model.reconstruction_target == "tokens":
      targets = token_reconstruction_targets(aux, model.config)
    else:
      targets = reconstruction_targets(inputs, model.config)
    (ih, iw), _ = token_grids(model.config)
    masks = (aux["mask"][:, : ih * iw], aux["mask"][:, ih * iw :])
  loss, terms = total_loss(predictions, labels, targets, masks, model.config.loss, axis_name, include)
  return loss, (terms, predictions, aux)
