"""Named presets: `paper` (the paper's shapes), `cpu`, `cpu_lowres` and `cpu_2026a` (2-core CPUs), `tiny` (tests).

Presets are data. `get_config(name)` returns a validated `Config`; `world`
swaps in another world preset (`mfjax.configs.world.WORLD_PRESETS`),
`variant` applies one of the paper's ablation settings (`VARIANTS`) on top,
and `overrides` are dotted `field=value` strings (see `overrides.py`). Each
preset's world is the world preset of the same size: `paper` drives in the
`paper` world, `cpu`, `cpu_lowres` and `cpu_2026a` in `cpu`, `tiny` in `tiny`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Optional

from mfjax.configs.base import (
    CameraConfig,
    Config,
    LidarConfig,
    LossConfig,
    ModelConfig,
    OptimizerConfig,
    RolloutConfig,
    TrainConfig,
)
from mfjax.configs.overrides import apply_overrides
from mfjax.configs.world import WORLD_PRESETS, get_world_config
from mfjax.exceptions import ConfigError

# The paper: 3x160x704 image, 256x256 BEV, RegNetY-3.2GF stages 1-2, MBT with
# (25, 176) and (13, 176) polar queries, 5x22 + 8x8 = 174 tokens of 512.
PAPER = Config(name="paper", world=WORLD_PRESETS["paper"])

# The model to train on a 2-core CPU: the same sensors as cpu_2026a (64x256 image,
# 128x128 BEV at 4 px/m) and every part of MaskFuser, sized down where cpu_2026a
# spends its FLOPs (experiments.flop_estimate; BUILD_NOTES "Training speed"):
# narrower trunks and transformers, one MBT column layer, fusion tokens pooled to
# 8x8, depth/semantics predicted at 1/4 of the image, 16 + 16 = 32 tokens of 64,
# and batch 64. `train.steps` is a placeholder for the run length an hour allows.
CPU = Config(
    name="cpu",
    camera=CameraConfig(height=64, width=256, camera_width_px=256 * 320 / 704),
    lidar=LidarConfig(bev_size=128, pixels_per_meter=4.0, max_points=4096, pillar_features=16),
    model=ModelConfig(
        stem_width=16,
        stage_widths=(16, 32),
        stage_depths=(1, 1),
        group_width=8,
        grouped_conv="dense",
        norm_groups=4,
        feature_dim=64,
        mbt_dim=32,
        mbt_heads=2,
        mbt_column_layers=1,
        mbt_depth_bins=(10, 5),
        mbt_polar_columns=(64, 32),
        mbt_fusion_grid=(8, 8),
        plain_image_anchors=(2, 8),
        plain_bev_anchors=(4, 4),
        deep_stage_widths=(64, 128),
        deep_stage_depths=(1, 1),
        gpt_layers=2,
        gpt_image_anchors=(2, 8),
        gpt_bev_anchors=(4, 4),
        deep_mbt_depth_bins=(8, 4),
        join_widths=(64, 32, 32),
        token_dim=64,
        vit_layers=2,
        vit_heads=2,
        decoder_dim=64,
        decoder_layers=1,
        decoder_heads=2,
        waypoint_hidden=128,
        waypoint_token_dim=16,
        head_channels=16,
        perception_stride=4,
        bev_label_size=32,
    ),
    train=TrainConfig(batch_size=64, steps=2000, log_every=20, checkpoint_every=250),
    rollout=RolloutConfig(num_envs=16, frames_per_iteration=2, replay_capacity=2048, warmup_frames=512),
    world=WORLD_PRESETS["cpu"],
)

# `cpu` at half the sensor resolution: a 32x128 stitched image (the same three 60-degree
# cameras) and a 64x64 LiDAR BEV at 2 px/m (still 32 m), the network and recipe of `cpu`
# otherwise, with stage 1's polar columns at the stage-1 image width (32) and stage 2's at 16,
# and tokens of 2x2 feature cells (16 px) so that the token grid, and the patches that masked
# training and patch damage blank, stay `cpu`'s: 2x8 image + 4x4 BEV tokens of the same view.
# Most of `cpu`'s update is MBT stage 1 over 64 image columns and the trunks' layout copies, so
# this one trains faster (BUILD_NOTES "Training speed"). A traffic-light head (0.5 m wide) spans
# about 1.3 px at 20 m here, 2.5 px in `cpu`. Its model, trained as `cpu`'s was, drove better
# without damage and worse at 50-75 % (BUILD_NOTES "The `cpu_lowres`-preset run"), so the
# embedded model stays `cpu`'s.
CPU_LOWRES = dataclasses.replace(
    CPU,
    name="cpu_lowres",
    camera=dataclasses.replace(CPU.camera, height=32, width=128, camera_width_px=128 * 320 / 704),
    lidar=dataclasses.replace(CPU.lidar, bev_size=64, pixels_per_meter=2.0),
    # The TransFuser rows' GPT anchors must divide its stage-4 maps (1x4 image, 2x2 BEV).
    model=dataclasses.replace(CPU.model, mbt_polar_columns=(32, 16), patch_size=2, gpt_image_anchors=(1, 4),
                              gpt_bev_anchors=(2, 2)),
)

# The cpu preset until `cpu` above (the earlier embedded model, now
# mfjax/assets/cpu_2026a_imitation, was trained with it, and its config.json holds these values): 64x256 image, 128x128 BEV
# at 4 px/m (still 32 m), 16 + 16 = 32 tokens of 128, batch 16. Kept for comparisons
# (experiments.bench_train runs it beside `cpu`).
CPU_2026A = Config(
    name="cpu_2026a",
    camera=CameraConfig(height=64, width=256, camera_width_px=256 * 320 / 704),
    lidar=LidarConfig(bev_size=128, pixels_per_meter=4.0, max_points=4096, pillar_features=16),
    model=ModelConfig(
        stem_width=16,
        stage_widths=(24, 48),
        stage_depths=(1, 2),
        group_width=8,
        grouped_conv="dense",
        norm_groups=8,
        feature_dim=128,
        mbt_dim=64,
        mbt_heads=4,
        mbt_depth_bins=(10, 5),
        mbt_polar_columns=(64, 64),
        mbt_fusion_grid=(16, 0),
        plain_image_anchors=(2, 8),
        plain_bev_anchors=(4, 4),
        deep_stage_widths=(96, 192),
        deep_stage_depths=(2, 1),
        gpt_image_anchors=(2, 8),
        gpt_bev_anchors=(4, 4),
        deep_mbt_depth_bins=(8, 4),
        join_widths=(128, 64, 32),
        token_dim=128,
        vit_layers=4,
        vit_heads=4,
        decoder_dim=128,
        decoder_layers=2,
        decoder_heads=4,
        waypoint_token_dim=16,
        head_channels=32,
        perception_stride=2,
        bev_label_size=32,
    ),
    train=TrainConfig(batch_size=16, steps=600, log_every=10, checkpoint_every=100),
    rollout=RolloutConfig(num_envs=16, frames_per_iteration=2, replay_capacity=2048, warmup_frames=512),
    world=WORLD_PRESETS["cpu"],
)

# For tests: 32x128 image, 64x64 BEV at 2 px/m, 4 + 4 = 8 tokens of 32.
TINY = Config(
    name="tiny",
    camera=CameraConfig(height=32, width=128, camera_width_px=128 * 320 / 704),
    lidar=LidarConfig(bev_size=64, pixels_per_meter=2.0, max_points=512, pillar_features=8),
    model=ModelConfig(
        stem_width=8,
        stage_widths=(8, 16),
        stage_depths=(1, 1),
        group_width=8,
        grouped_conv="dense",
        norm_groups=4,
        se_ratio=0.25,
        feature_dim=32,
        mbt_dim=32,
        mbt_heads=2,
        mbt_column_layers=1,
        mbt_depth_bins=(5, 3),
        mbt_polar_columns=(32, 32),
        # Stage 1 pooled to 8 x 8 (128 fusion tokens, not 512), as the cpu preset pools its stage 1:
        # both MBT fusion paths run in the tests, and the 512 x 512 attention, at the suite's -O0 over a third
        # of the update's time, is gone (BUILD_NOTES "Test suite speed").
        mbt_fusion_grid=(8, 0),
        plain_image_anchors=(2, 8),
        plain_bev_anchors=(4, 4),
        deep_stage_widths=(16, 24),
        deep_stage_depths=(1, 1),
        gpt_layers=1,
        gpt_image_anchors=(1, 4),
        gpt_bev_anchors=(2, 2),
        deep_mbt_depth_bins=(3, 2),
        join_widths=(32, 16, 16),
        token_dim=32,
        vit_layers=2,
        vit_heads=2,
        decoder_dim=32,
        decoder_layers=1,
        decoder_heads=2,
        waypoint_hidden=32,
        waypoint_token_dim=8,
        head_channels=16,
        perception_stride=2,
        bev_label_size=16,
    ),
    loss=LossConfig(),
    optimizer=OptimizerConfig(learning_rate=1e-3),
    train=TrainConfig(batch_size=4, steps=4, log_every=1, checkpoint_every=2, keep_checkpoints=2),
    # The in-loop learning test's world: 4 envs, a ring of 64 (its runs differ from the preset only
    # in fields no program reads, so they reuse the programs of the tests that run the preset).
    rollout=RolloutConfig(num_envs=4, frames_per_iteration=1, replay_capacity=64, warmup_frames=56),
    world=WORLD_PRESETS["tiny"],
)

PRESETS: dict[str, Config] = {
    "paper": PAPER, "cpu": CPU, "cpu_lowres": CPU_LOWRES, "cpu_2026a": CPU_2026A, "tiny": TINY,
}

# Every row of the paper's Tables I-III as data: overrides on a preset. Table III
# (ablation) rows are named <early fusion>_<late fusion>; the TransFuser-family
# rows run the 4-stage network (model.architecture='transfuser').
VARIANTS: dict[str, tuple[str, ...]] = {
    "maskfuser": (),
    # Table I / II: TransFuser 2022 as released (GPT fusion after each of 4 RegNet stages).
    "transfuser": ("model.architecture='transfuser'", "model.early_fusion='plain'", "model.late_fusion='cnn'"),
    # Table I: Late TransFuser (no fusion before the pooled sum) and Latent TransFuser (camera only).
    "late_transfuser": ("model.architecture='transfuser'", "model.early_fusion='none'", "model.late_fusion='cnn'"),
    "latent_transfuser": ("model.architecture='transfuser'", "model.early_fusion='plain'", "model.late_fusion='cnn'",
                          "model.modalities='camera'"),
    # Table III, 'CNN' rows: no tokens, so the whole 4-stage trunk with fusion between every CNN
    # block and the pooled sum; x = Late TransFuser, Plain = TransFuser's GPT, MBT = MBT per block.
    "none_cnn": ("model.architecture='transfuser'", "model.early_fusion='none'", "model.late_fusion='cnn'"),
    "plain_cnn": ("model.architecture='transfuser'", "model.early_fusion='plain'", "model.late_fusion='cnn'"),
    "mbt_cnn": ("model.architecture='transfuser'", "model.early_fusion='mbt'", "model.late_fusion='cnn'"),
    # Table III, 'Swin' rows: one shifted-window encoder per modality.
    "none_swin": ("model.early_fusion='none'", "model.late_fusion='swin_separate'"),
    "plain_swin": ("model.early_fusion='plain'", "model.late_fusion='swin_separate'"),
    "mbt_swin": ("model.late_fusion='swin_separate'",),
    # Table III, 'ViT' rows.
    "none_vit_separate": ("model.early_fusion='none'", "model.late_fusion='vit_separate'"),
    "plain_vit_separate": ("model.early_fusion='plain'", "model.late_fusion='vit_separate'"),
    "plain_vit_shared": ("model.early_fusion='plain'",),
    "mbt_vit_separate": ("model.late_fusion='vit_separate'",),
    # MaskFuser with the camera only (its LiDAR branch reads a coordinate grid).
    "image_only": ("model.modalities='camera'",),
}

# Where each variant appears in the paper: table and row label.
VARIANT_ROWS: dict[str, tuple[str, str]] = {
    "maskfuser": ("I, II, III", "MaskFuser (MBT, token, share, ViT)"),
    "transfuser": ("I, II", "TransFuser"),
    "late_transfuser": ("I", "Late TF"),
    "latent_transfuser": ("I (image only)", "Latent TransFuser (camera only)"),
    "none_cnn": ("III", "x / x / x / CNN (= late_transfuser)"),
    "plain_cnn": ("III", "Plain / x / x / CNN (= transfuser)"),
    "mbt_cnn": ("III", "MBT / x / x / CNN"),
    "none_swin": ("III", "x / token / x / Swin"),
    "plain_swin": ("III", "Plain / token / x / Swin"),
    "mbt_swin": ("III", "MBT / token / x / Swin"),
    "none_vit_separate": ("III", "x / token / x / ViT"),
    "plain_vit_separate": ("III", "Plain / token / x / ViT"),
    "plain_vit_shared": ("III", "Plain / token / share / ViT"),
    "mbt_vit_separate": ("III", "MBT / token / x / ViT"),
    "image_only": ("-", "MaskFuser, camera only"),
}


def get_config(name: str = "paper", variant: str = "maskfuser", overrides: Sequence[str] = (),
               world: Optional[str] = None) -> Config:
  """Returns the validated preset `name` in world preset `world`, with an ablation `variant` and `overrides`.

  Args:
    name: one of `PRESETS` ('paper', 'cpu', 'cpu_2026a', 'tiny').
    variant: one of `VARIANTS` ('maskfuser', 'transfuser', 'image_only', ...).
    overrides: dotted assignments such as `"model.vit_layers=2"` or
      `"world.traffic.num_vehicles=8"`, applied after `world`.
    world: one of `WORLD_PRESETS` ('paper', 'cpu', 'tiny') replacing the
      preset's own world section (None: keep it).

  Raises:
    ConfigError: unknown name, variant or world, or a bad override or field value.
  """
  if name not in PRESETS:
    raise ConfigError(f"unknown config {name!r}; choose one of {sorted(PRESETS)}")
  if variant not in VARIANTS:
    raise ConfigError(f"unknown variant {variant!r}; choose one of {sorted(VARIANTS)}")
  config = PRESETS[name] if world is None else dataclasses.replace(PRESETS[name], world=get_world_config(world))
  config = apply_overrides(config, (*VARIANTS[variant], *overrides))
  return config.validate()


EVALUATION_SECTIONS = ("world", "controller")  # what an evaluation may change in a loaded model's config


def evaluation_config(config: Config, world: Optional[str] = None, overrides: Sequence[str] = (),
                      sections: Sequence[str] = EVALUATION_SECTIONS) -> Config:
  """The config a trained model (or the expert) is evaluated with: `config` in world preset `world`, `overrides` on top.

  Args:
    config: a loaded model's config (`mfjax.checkpoints.load_model`), or any
      `Config` when only its world is read (the expert).
    world: one of `WORLD_PRESETS` replacing `config.world` (None: keep it).
    overrides: dotted assignments of the `sections` only, e.g.
      `"world.traffic.num_vehicles=8"`, `"controller.turn_kp=1.0"`: the
      network, its sensors and its training are fixed by the params.
    sections: the top-level sections `overrides` may change.

  Raises:
    ConfigError: an unknown world, an override outside `sections`, or a bad field value.
  """
  if world is not None:
    config = dataclasses.replace(config, world=get_world_config(world))
  return apply_overrides(config, overrides, sections=sections).validate()
