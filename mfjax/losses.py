"""Every MaskFuser loss term, as pure functions, and their weighted sum.

Terms (paper "Waypoints Prediction", "Auxiliary Tasks", "Masked Cross-Modality
Pretraining"; reductions follow TransFuser 2022 and MAE):
  waypoints            L1, mean over batch, waypoints and xy (TransFuser).
  depth                L1, mean over pixels.
  semantics            cross-entropy, mean over pixels.
  bev                  class-weighted cross-entropy, normalised by the summed
                       weights (torch `F.cross_entropy(weight=...)`).
  detection_heatmap    Gaussian focal loss, normalised by the number of centres.
  detection_yaw        yaw-bin cross-entropy at centre cells / centres.
  detection_regression L1 at centre cells / centres (size, offset, yaw residual).
  reconstruction_*     MAE MSE: per-patch mean, averaged over removed tokens.
Every normaliser is clamped at 1 (or guarded), so zero centres or zero masked
tokens give finite losses. Inputs are cast to float32.

Which terms a stage optimises is `stage_terms(stage, loss_config)`: imitation
every supervised term; pretraining per `loss.pretrain_objective` ('paper':
reconstruction + perception auxiliaries, no waypoints; 'all'; 'reconstruction').
`total_loss(..., include=...)` computes only those (a term left out is
neither computed nor logged, so its labels are not read).

Data parallelism: with `axis_name` set (inside shard_map / pmap), every
count normaliser is the mean of the per-device counts over that axis, so that
the mean over devices of the per-device losses (what `lax.pmean` of the
gradients computes) equals the loss of the whole global batch exactly.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from mfjax.configs import LossConfig
from mfjax.types import Labels, Predictions

POSITIVE_THRESHOLD = 1.0 - 1e-4  # heatmap cells at least this are object centres
NORM_PIX_EPS = 1e-6  # MAE's variance epsilon for norm_pix_loss
# Per-channel weights of the box regression L1: size and offset are means over
# their 2 channels (TransFuser's avg_factor * 2), the yaw residual counts once.
REGRESSION_CHANNEL_WEIGHTS = (0.5, 0.5, 0.5, 0.5, 1.0)


WAYPOINT_TERMS = ("waypoints",)
PERCEPTION_TERMS = ("depth", "semantics", "bev", "detection_heatmap", "detection_yaw", "detection_regression")
SUPERVISED_TERMS = WAYPOINT_TERMS + PERCEPTION_TERMS
RECONSTRUCTION_TERMS = ("reconstruction_image", "reconstruction_lidar")


def stage_terms(stage: str, loss_config: LossConfig) -> tuple[str, ...]:
  """The loss terms a training stage optimises (names of `total_loss`'s terms and LossConfig weights).

  'imitation': every supervised term. 'pretrain', by `loss_config.pretrain_objective`:
  'paper' = reconstruction + perception auxiliaries (the waypoints are stage 2's),
  'all' = reconstruction + every supervised term, 'reconstruction' = reconstruction only.
  """
  if stage == "imitation":
    return SUPERVISED_TERMS
  if stage != "pretrain":
    raise ValueError(f"stage must be 'pretrain' or 'imitation', got {stage!r}")
  objective = loss_config.pretrain_objective
  if objective == "paper":
    return RECONSTRUCTION_TERMS + PERCEPTION_TERMS
  if objective == "all":
    return RECONSTRUCTION_TERMS + SUPERVISED_TERMS
  if objective == "reconstruction":
    return RECONSTRUCTION_TERMS
  raise ValueError(f"loss.pretrain_objective must be 'paper', 'all' or 'reconstruction', got {objective!r}")


def _f32(x: jax.Array) -> jax.Array:
  return jnp.asarray(x, jnp.float32)


def _normaliser(count: jax.Array, axis_name: Optional[str], floor: float) -> jax.Array:
  """max(count, floor), with count averaged over the data axis when there is one."""
  if axis_name is not None:
    count = jax.lax.pmean(count, axis_name)
  return jnp.maximum(count, floor)


def _cross_entropy(logits: jax.Array, labels: jax.Array) -> jax.Array:
  """logits [..., C], int labels [...] -> per-element CE [...]."""
  log_probs = jax.nn.log_softmax(_f32(logits), axis=-1)  # [..., C]
  return -jnp.take_along_axis(log_probs, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]  # [...]


def waypoint_l1(pred: jax.Array, target: jax.Array) -> jax.Array:
  """pred, target [B, T, 2] m -> mean |pred - target| over B, T and xy (scalar, m)."""
  return jnp.mean(jnp.abs(_f32(pred) - _f32(target)))


def depth_l1(pred: jax.Array, target: jax.Array) -> jax.Array:
  """pred, target [B, h, w] in [0, 1] (depth / depth_max) -> mean L1 (scalar)."""
  return jnp.mean(jnp.abs(_f32(pred) - _f32(target)))


def semantic_ce(logits: jax.Array, labels: jax.Array) -> jax.Array:
  """logits [B, h, w, C], labels [B, h, w] int -> mean cross-entropy (scalar)."""
  return jnp.mean(_cross_entropy(logits, labels))


def bev_ce(logits: jax.Array, labels: jax.Array, class_weights: tuple[float, ...], axis_name: Optional[str] = None) -> jax.Array:
  """Class-weighted CE like torch `F.cross_entropy(weight=w)`: sum w[y] ce / sum w[y].

  Args:
    logits: [B, s, s, C] BEV segmentation logits.
    labels: [B, s, s] int in [0, C).
    class_weights: C weights (LossConfig.bev_class_weights).
  """
  weights = jnp.asarray(class_weights, jnp.float32)[labels]  # [B, s, s]
  ce = _cross_entropy(logits, labels)  # [B, s, s]
  return jnp.sum(weights * ce) / _normaliser(jnp.sum(weights), axis_name, 1e-12)


def centernet_focal(
    heatmap_logits: jax.Array, heatmap_target: jax.Array, alpha: float = 2.0, beta: float = 4.0,
    axis_name: Optional[str] = None,
) -> jax.Array:
  """CenterNet's Gaussian focal loss (mmdet `gaussian_focal_loss`), summed / centres.

  positives (target >= 1 - 1e-4): -log(p) (1 - p)^alpha;
  negatives: -log(1 - p) p^alpha (1 - t)^beta; p = sigmoid(logits).
  The sum over the batch is divided by max(1, number of positives in the batch).

  Args:
    heatmap_logits: [B, s, s] logits.
    heatmap_target: [B, s, s] Gaussian target in [0, 1].
  """
  logits, target = _f32(heatmap_logits), _f32(heatmap_target)
  p = jax.nn.sigmoid(logits)  # [B, s, s]
  positive = (target >= POSITIVE_THRESHOLD).astype(jnp.float32)  # [B, s, s]
  pos_loss = -jax.nn.log_sigmoid(logits) * (1.0 - p) ** alpha * positive  # [B, s, s]
  neg_loss = -jax.nn.log_sigmoid(-logits) * p**alpha * (1.0 - target) ** beta * (1.0 - positive)  # [B, s, s]
  return jnp.sum(pos_loss + neg_loss) / _normaliser(jnp.sum(positive), axis_name, 1.0)


def yaw_ce_at_centres(
    yaw_logits: jax.Array, yaw_class: jax.Array, center_mask: jax.Array, axis_name: Optional[str] = None
) -> jax.Array:
  """Yaw-bin CE at centre cells / max(1, centres).

  Args:
    yaw_logits: [B, s, s, Y]; yaw_class: [B, s, s] int; center_mask: [B, s, s] 0/1.
  """
  mask = _f32(center_mask)
  ce = _cross_entropy(yaw_logits, yaw_class)  # [B, s, s]
  return jnp.sum(ce * mask) / _normaliser(jnp.sum(mask), axis_name, 1.0)


def regression_l1_at_centres(
    pred: jax.Array, target: jax.Array, center_mask: jax.Array, axis_name: Optional[str] = None
) -> jax.Array:
  """Box regression L1 at centre cells / max(1, centres).

  = mean L1 of size (2, m) + mean L1 of offset (2, cells) + L1 of the yaw
  residual (rad), each averaged over centres (TransFuser's wh + offset +
  yaw-residual terms).

  Args:
    pred, target: [B, s, s, 5]; center_mask: [B, s, s] 0/1.
  """
  mask = _f32(center_mask)
  weights = jnp.asarray(REGRESSION_CHANNEL_WEIGHTS, jnp.float32)  # [5]
  l1 = jnp.einsum("bijc,c->bij", jnp.abs(_f32(pred) - _f32(target)), weights)  # [B, s, s]
  return jnp.sum(l1 * mask) / _normaliser(jnp.sum(mask), axis_name, 1.0)


def reconstruction_mse(
    pred: jax.Array,
    target: jax.Array,
    mask: Optional[jax.Array] = None,
    masked_only: bool = True,
    norm_pix: bool = False,
    axis_name: Optional[str] = None,
) -> jax.Array:
  """MAE reconstruction loss.

  Args:
    pred: [B, N, P] reconstructed patches.
    target: [B, N, P] raw patches (`mfjax.layers.patches.patchify` order).
    mask: [B, N], 1 = token removed by the masking; required when masked_only.
    masked_only: average over removed tokens only (MAE); else over all tokens.
    norm_pix: normalise each target patch to zero mean, unit variance
      (MAE's norm_pix_loss, variance + 1e-6).

  Returns:
    scalar: mean over P per patch, then (loss * mask).sum() / mask.sum()
    (0 when no token is masked), or the mean over all tokens.
  """
  pred, target = _f32(pred), _f32(target)
  if norm_pix:
    mean = jnp.mean(target, axis=-1, keepdims=True)  # [B, N, 1]
    var = jnp.var(target, axis=-1, keepdims=True)  # [B, N, 1]
    target = (target - mean) / jnp.sqrt(var + NORM_PIX_EPS)  # [B, N, P]
  per_patch = jnp.mean((pred - target) ** 2, axis=-1)  # [B, N]
  if not masked_only:
    return jnp.mean(per_patch)
  if mask is None:
    raise ValueError("reconstruction_mse: masked_only=True needs a mask")
  mask = _f32(mask)
  return jnp.sum(per_patch * mask) / _normaliser(jnp.sum(mask), axis_name, 1.0)


def total_loss(
    pred: Predictions,
    labels: Optional[Labels],
    reconstruction_targets: Optional[tuple[jax.Array, jax.Array]],
    masks: Optional[tuple[jax.Array, jax.Array]],
    loss_config: LossConfig,
    axis_name: Optional[str] = None,
    include: Optional[tuple[str, ...]] = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Weighted sum of every term that the inputs allow (and `include` names, when given).

  A supervised term is computed when `labels` is given and its prediction field
  is not None; a reconstruction term when `reconstruction_targets` =
  (image_patches [B, Ni, Pi], lidar_patches [B, Nl, Pl]) is given and
  `pred.reconstruction_*` is not None. `masks` = (mask_image [B, Ni],
  mask_lidar [B, Nl]) (1 = removed); with `masks=None` the reconstruction is
  averaged over all tokens (nothing was masked). `axis_name`: the data axis
  when called per device (see the module docstring). `include` (e.g.
  `stage_terms(...)`) restricts the terms to those names; the others are not
  computed and their labels are not read.

  Returns:
    (total, terms): total is sum_i weight_i * term_i with weights from the
    LossConfig field of the same name; terms holds every computed term
    unweighted, keyed by those names, plus 'total'.
  """
  terms: dict[str, jax.Array] = {}
  if include is not None:
    unknown = sorted(set(include) - set(SUPERVISED_TERMS + RECONSTRUCTION_TERMS))
    if unknown:
      raise ValueError(f"total_loss: unknown term(s) {unknown} in include")
    wanted = lambda name: name in include  # noqa: E731
  else:
    wanted = lambda name: True  # noqa: E731
  if labels is not None:
    if pred.waypoints is not None and wanted("waypoints"):
      terms["waypoints"] = waypoint_l1(pred.waypoints, labels.waypoints)
    if pred.depth is not None and wanted("depth"):
      terms["depth"] = depth_l1(pred.depth, labels.depth)
    if pred.semantics is not None and wanted("semantics"):
      terms["semantics"] = semantic_ce(pred.semantics, labels.semantics)
    if pred.bev is not None and wanted("bev"):
      terms["bev"] = bev_ce(pred.bev, labels.bev, loss_config.bev_class_weights, axis_name)
    if pred.heatmap is not None and wanted("detection_heatmap"):
      terms["detection_heatmap"] = centernet_focal(
          pred.heatmap, labels.heatmap, loss_config.focal_alpha, loss_config.focal_beta, axis_name
      )
    if pred.yaw_class is not None and wanted("detection_yaw"):
      terms["detection_yaw"] = yaw_ce_at_centres(pred.yaw_class, labels.yaw_class, labels.center_mask, axis_name)
    if pred.box_regression is not None and wanted("detection_regression"):
      terms["detection_regression"] = regression_l1_at_centres(
          pred.box_regression, labels.box_regression, labels.center_mask, axis_name
      )
  if reconstruction_targets is not None:
    fields = (("reconstruction_image", pred.reconstruction_image), ("reconstruction_lidar", pred.reconstruction_lidar))
    for index, (name, reconstruction) in enumerate(fields):
      if reconstruction is None or not wanted(name):
        continue
      mask = None if masks is None else masks[index]
      terms[name] = reconstruction_mse(
          reconstruction,
          reconstruction_targets[index],
          mask,
          masked_only=loss_config.reconstruct_masked_only and mask is not None,
          norm_pix=loss_config.norm_pix_loss,
          axis_name=axis_name,
      )
  total = jnp.zeros((), jnp.float32)
  for name, value in terms.items():
    total = total + getattr(loss_config, name) * value
  terms["total"] = total
  return total, terms
