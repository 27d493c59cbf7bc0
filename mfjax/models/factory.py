"""One place that turns a config into its network: `build_model(config)`.

Training (`mfjax.train`), the objective, exported driving models and the
closed-loop model agent all build their network here, so every row of the
paper's tables (`mfjax.configs.VARIANTS`) trains and drives through the same
code. Both networks take `(inputs, mask_ratio, reconstruct, mask_noise)` and
return `(Predictions, aux)`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Optional, Union

import numpy as np

from mfjax.configs import Config
from mfjax.models.maskfuser import MaskFuser
from mfjax.models.transfuser import TransFuser

Model = Union[MaskFuser, TransFuser]
ARCHITECTURES = {"maskfuser": MaskFuser, "transfuser": TransFuser}


def build_model(config: Config) -> Model:
  """The Flax module of `config.model.architecture` ('maskfuser' or 'transfuser'), unbound."""
  architecture = config.model.architecture
  if architecture not in ARCHITECTURES:
    raise ValueError(f"model.architecture={architecture!r} has no network; choose one of {sorted(ARCHITECTURES)}")
  return ARCHITECTURES[architecture](config)


def parameter_count(config: Config, reconstruct: bool = False) -> int:
  """Parameters of `build_model(config)`, counted from shapes alone (`jax.eval_shape`: no weights are made).

  reconstruct=False counts the driving network; True adds the MAE decoder
  and reconstruction heads (only networks with a ViT or Swin late fusion
  have them; for the others it is the same count).
  """
  import jax

  from mfjax.synthetic import random_sensor_input

  model = build_model(config)
  masked = reconstruct and config.model.late_fusion != "cnn"
  inputs = jax.eval_shape(lambda: random_sensor_input(jax.random.key(0), config, 1))
  rngs = {"params": jax.random.key(0), "masking": jax.random.key(1)}
  shapes = jax.eval_shape(lambda x: model.init(rngs, x, 0.5 if masked else 0.0, masked), inputs)
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(shapes)))


def variant_table(preset: str = "paper", variants: Optional[Sequence[str]] = None,
                  overrides: Sequence[str] = ()) -> list[dict]:
  """One row per variant of `mfjax.configs.VARIANTS`: where the paper reports it, and its size at `preset` + `overrides`.

  Each row: variant, tables (paper tables), row (the row's label there),
  architecture, early_fusion, late_fusion, modalities, driving_params
  (the network that drives) and total_params (with the MAE decoder, when
  the late fusion has tokens). Counted with `jax.eval_shape`, no weights made.
  """
  from mfjax.configs import VARIANT_ROWS, VARIANTS, get_config

  rows = []
  for variant in VARIANTS if variants is None else variants:
    config = get_config(preset, variant, overrides)
    m = config.model
    tables, row = VARIANT_ROWS[variant]
    rows.append(dict(
        variant=variant, tables=tables, row=row, architecture=m.architecture, early_fusion=m.early_fusion,
        late_fusion=m.late_fusion, modalities=m.modalities, driving_params=parameter_count(config),
        total_params=parameter_count(config, reconstruct=True),
    ))
  return rows
