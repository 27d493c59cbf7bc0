"""Configuration dataclasses for mfjax: one tree, `Config`, for the network, its training and its world.

Every config is a frozen dataclass: hashable, so a whole `Config` can be a
static argument of `jax.jit`, and comparable, so tests can check presets.
Sizes are data: the presets in `presets.py` are instances of these classes,
never code paths. The world the run drives in (`world`, a `WorldConfig`,
`world.py`) and the PID that turns the model's waypoints into controls
(`controller`, a `ControllerConfig`, `controller.py`) are sections of the
tree like the others, so `apply_overrides` reaches them with the same
dotted names (`world.traffic.num_vehicles=32`, `controller.turn_kp=1.0`).

Frames and units used throughout mfjax:
  * vehicle frame: x forward, y left, z up, metres, origin at the rear axle
    centre on the ground;
  * angles in radians inside code, degrees only in config fields whose name
    ends in `_deg`;
  * images are [H, W, C] (NHWC with a batch axis in front).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from typing import Literal, Optional

from mfjax.configs.controller import ControllerConfig
from mfjax.configs.world import WORLD_PRESETS, WorldConfig
from mfjax.exceptions import ConfigError

TRUNK_STRIDE = 8  # px (camera) or cells (LiDAR BEV) per trunk feature cell: MaskFuser's stem and two stride-2 stages


def _check(condition: bool, message: str) -> None:
  if not condition:
    raise ConfigError(message)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
  """The stitched 3-camera range view (TransFuser 2022 rig).

  Three pinhole cameras share one optical centre at `position` and look at
  `yaws_deg` (vehicle frame, positive = left). Each camera image is
  `camera_width_px` wide and covers `camera_fov_deg` horizontally; the three
  are placed side by side (left, front, right) and the centre `width` columns
  are kept. Rows are centred on the horizon with the same focal length.
  """

  height: int = 160  # px, rows of the stitched view
  width: int = 704  # px, columns of the stitched, centre-cropped view
  camera_width_px: float = 320.0  # px, one camera's width before stitching
  camera_fov_deg: float = 60.0  # horizontal field of view of one camera
  yaws_deg: tuple[float, ...] = (60.0, 0.0, -60.0)  # left, front, right
  position: tuple[float, float, float] = (1.3, 0.0, 2.3)  # m, vehicle frame

  @property
  def focal_px(self) -> float:
    """Focal length in px, the same for rows and columns."""
    return 0.5 * self.camera_width_px / math.tan(math.radians(0.5 * self.camera_fov_deg))

  @property
  def crop_offset_px(self) -> float:
    """Columns dropped on the left of the stitched strip by the centre crop."""
    return 0.5 * (len(self.yaws_deg) * self.camera_width_px - self.width)

  def validate(self) -> None:
    _check(self.height > 0 and self.width > 0, f"camera: height/width must be > 0, got {self.height}x{self.width}")
    _check(0.0 < self.camera_fov_deg < 180.0, f"camera.camera_fov_deg must be in (0, 180), got {self.camera_fov_deg}")
    _check(
        self.crop_offset_px >= 0.0,
        f"camera.width={self.width} is wider than the stitched strip "
        f"({len(self.yaws_deg)} x camera_width_px={self.camera_width_px})",
    )


@dataclasses.dataclass(frozen=True)
class LidarConfig:
  """LiDAR input: the BEV grid it is featurised on, and the raw point budget.

  The BEV grid is TransFuser's: square, `bev_size` cells at
  `pixels_per_meter`, covering x in [0, bev_size / ppm] metres ahead of the
  LiDAR mount and y in +-bev_size / (2 ppm). Row 0 is the farthest row (up is
  forward), column 0 the leftmost (y > 0).
  """

  bev_size: int = 256  # cells per side
  pixels_per_meter: float = 8.0  # cells per metre
  position: tuple[float, float, float] = (1.3, 0.0, 2.5)  # m, vehicle frame
  encoder: Literal["histogram", "pillars"] = "histogram"
  histogram_split_height: float = 0.2  # m above ground between the 2 channels
  histogram_max_count: int = 5  # counts are clipped here, then divided by it
  max_points: int = 8192  # fixed-size point cloud for the pillar encoder
  pillar_features: int = 32  # learned channels; +1 occupancy channel (33 in the paper)

  @property
  def range_m(self) -> float:
    """Metres covered ahead (and side to side) by the BEV grid."""
    return self.bev_size / self.pixels_per_meter

  @property
  def input_channels(self) -> int:
    """Channels of the BEV tensor that enters the LiDAR branch."""
    return 2 if self.encoder == "histogram" else self.pillar_features + 1

  def validate(self) -> None:
    _check(self.bev_size > 0 and self.bev_size % 32 == 0, f"lidar.bev_size must be a positive multiple of 32, got {self.bev_size}")
    _check(self.pixels_per_meter > 0, f"lidar.pixels_per_meter must be > 0, got {self.pixels_per_meter}")
    _check(self.encoder in ("histogram", "pillars"), f"lidar.encoder must be 'histogram' or 'pillars', got {self.encoder!r}")
    _check(self.max_points > 0, f"lidar.max_points must be > 0, got {self.max_points}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Sizes and switches of the MaskFuser network (paper Sec. III) and of its baselines.

  `architecture` picks the network `mfjax.models.build_model` builds:
  'maskfuser' (two RegNet stages, early fusion after each, unified tokens and
  a late-fusion encoder) or 'transfuser' (TransFuser 2022: all four RegNet
  stages, `early_fusion` after each of them, pooled-sum late fusion,
  `late_fusion` must be 'cnn'). For 'transfuser', `early_fusion='plain'` is
  TransFuser's own GPT fusion (`gpt_*` fields), 'mbt' puts MBT between every
  CNN block and 'none' is Late TransFuser.
  """

  architecture: Literal["maskfuser", "transfuser"] = "maskfuser"
  # Modalities: 'camera_lidar' is MaskFuser; 'camera' the image-only variant, whose
  # LiDAR branch reads a fixed coordinate grid instead of LiDAR (Latent TransFuser).
  modalities: Literal["camera_lidar", "camera"] = "camera_lidar"
  # CNN trunks (RegNetY-style). Both branches use the same widths.
  stem_width: int = 32
  stage_widths: tuple[int, int] = (72, 216)  # channels after stage 1 and 2
  stage_depths: tuple[int, int] = (2, 5)  # blocks per stage (RegNetY-3.2GF)
  group_width: int = 24  # channels per group of the 3x3 grouped conv
  grouped_conv: Literal["native", "dense"] = "native"  # 'dense' is faster on XLA CPU, same params
  se_ratio: float = 0.25  # squeeze-excitation ratio; 0 disables it
  norm_groups: int = 8  # GroupNorm groups (the paper disables batch norm)
  feature_dim: int = 512  # channels of both final maps
  # Early fusion, after stage 1 and 2.
  early_fusion: Literal["none", "plain", "mbt"] = "mbt"
  mbt_dim: int = 512  # hidden width of the MBT transformers
  mbt_heads: int = 4
  mbt_column_layers: int = 2  # self-attention layers along each image column
  mbt_decoder_layers: int = 1  # polar-query cross-attention layers
  mbt_fusion_layers: int = 1  # self-attention layers over [BEV(camera), BEV(LiDAR)]
  max_depth: float = 32.0  # m; MBT depth ranges are fractions of it
  mbt_depth_fractions: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.625), (0.625, 0.95))
  mbt_depth_bins: tuple[int, int] = (25, 13)  # polar depth bins per stage
  mbt_polar_columns: tuple[int, int] = (176, 176)  # polar columns per stage
  # Cells per side of the BEV grid the fusion attention runs on; 0 = the full
  # LiDAR map of that stage (the paper's N*), smaller = average-pooled tokens.
  mbt_fusion_grid: tuple[int, int] = (0, 0)
  plain_layers: int = 1  # TransFuser-style attention layers per stage
  plain_image_anchors: tuple[int, int] = (5, 22)  # pooled image grid for 'plain'
  plain_bev_anchors: tuple[int, int] = (8, 8)  # pooled BEV grid for 'plain'
  # The 4-stage TransFuser trunk (architecture='transfuser'): RegNetY-3.2GF stages 3 and 4
  # after `stage_widths` / `stage_depths`, and its fusion after each stage.
  deep_stage_widths: tuple[int, int] = (576, 1512)  # channels after stage 3 and 4
  deep_stage_depths: tuple[int, int] = (13, 1)  # blocks per stage
  gpt_layers: int = 4  # TransFuser's n_layer (train.py default) per fusion stage
  gpt_heads: int = 4  # n_head
  gpt_dropout: float = 0.1  # embd/attn/resid pdrop; active only with a 'dropout' rng
  gpt_image_anchors: tuple[int, int] = (5, 22)  # img_vert/horz_anchors
  gpt_bev_anchors: tuple[int, int] = (8, 8)  # lidar_vert/horz_anchors
  deep_mbt_depth_fractions: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.95), (0.0, 0.95))  # stages 3, 4
  deep_mbt_depth_bins: tuple[int, int] = (15, 8)  # polar depth bins at stages 3 and 4
  target_point_channel: bool = True  # TransFuser draws the target point into the LiDAR input (3rd channel)
  join_widths: tuple[int, ...] = (256, 128, 64)  # TransFuser's `join` MLP; the last is the GRU hidden size
  # Late fusion.
  # 'swin_separate': one shifted-window encoder per modality over its token grid (paper Table III).
  late_fusion: Literal["cnn", "vit_separate", "vit_shared", "swin_separate"] = "vit_shared"
  patch_size: int = 4  # feature-map cells per token side
  token_dim: int = 512
  vit_layers: int = 4
  vit_heads: int = 4
  swin_window: int = 4  # token cells per window side of the Swin late fusion (shift = window // 2)
  mlp_ratio: float = 4.0
  decoder_dim: int = 512  # MAE decoder width
  decoder_layers: int = 4
  decoder_heads: int = 4
  # What the MAE decoder reconstructs (it sets the width of the reconstruction heads, so it is a
  # network field): 'pixels' = the raw camera pixels and LiDAR BEV histogram under each token (the
  # paper's choice); 'tokens' = the tokeniser's own patch embeddings, stop-gradient (the paper's
  # "ablationrec" alternative; `mfjax.models.maskfuser.reconstruction_targets`).
  reconstruction_target: Literal["pixels", "tokens"] = "pixels"
  # Heads.
  num_waypoints: int = 4
  waypoint_hidden: int = 256  # z in R^256, the GRU hidden state
  waypoint_token_dim: int = 32  # per-token projection before flattening into z
  head_channels: int = 64  # channels of the convolutional perception decoders
  perception_stride: int = 1  # depth/semantics output = image size / stride
  bev_label_size: int = 64  # BEV segmentation and detection output, cells per side
  num_semantic_classes: int = 7
  num_bev_classes: int = 3
  num_yaw_bins: int = 12
  dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype; params stay float32

  @property
  def token_px(self) -> int:
    """Side of one token's patch in camera px or LiDAR BEV cells: TRUNK_STRIDE * patch_size (paper: 32)."""
    return TRUNK_STRIDE * self.patch_size

  def validate(self) -> None:
    _check(self.modalities in ("camera_lidar", "camera"), f"model.modalities must be 'camera_lidar' or 'camera', got {self.modalities!r}")
    _check(self.architecture in ("maskfuser", "transfuser"),
           f"model.architecture must be 'maskfuser' or 'transfuser', got {self.architecture!r}")
    _check(self.early_fusion in ("none", "plain", "mbt"), f"model.early_fusion must be none|plain|mbt, got {self.early_fusion!r}")
    _check(
        self.late_fusion in ("cnn", "vit_separate", "vit_shared", "swin_separate"),
        f"model.late_fusion must be cnn|vit_separate|vit_shared|swin_separate, got {self.late_fusion!r}",
    )
    if self.architecture == "transfuser":
      _check(self.late_fusion == "cnn",
             f"model.architecture='transfuser' pools and sums its final maps: model.late_fusion must be 'cnn', got {self.late_fusion!r}")
      for width in self.deep_stage_widths:
        _check(width % self.group_width == 0, f"model.group_width={self.group_width} does not divide deep stage width {width}")
        _check(width % self.norm_groups == 0, f"model.norm_groups={self.norm_groups} does not divide deep stage width {width}")
      for width in (*self.stage_widths, *self.deep_stage_widths):
        _check(width % self.gpt_heads == 0, f"model.gpt_heads={self.gpt_heads} does not divide stage width {width}")
      _check(min(self.deep_stage_depths) > 0, f"model.deep_stage_depths must be > 0, got {self.deep_stage_depths}")
      _check(self.gpt_layers > 0, f"model.gpt_layers must be > 0, got {self.gpt_layers}")
      _check(0.0 <= self.gpt_dropout < 1.0, f"model.gpt_dropout must be in [0, 1), got {self.gpt_dropout}")
      _check(len(self.join_widths) > 0 and min(self.join_widths) > 0, f"model.join_widths must be positive widths, got {self.join_widths}")
      for lo, hi in self.deep_mbt_depth_fractions:
        _check(0.0 <= lo < hi <= 1.0, f"model.deep_mbt_depth_fractions must be increasing in [0, 1], got {self.deep_mbt_depth_fractions}")
    _check(self.swin_window > 0, f"model.swin_window must be > 0, got {self.swin_window}")
    for name in ("token_dim", "mbt_dim", "decoder_dim"):
      heads = {"token_dim": self.vit_heads, "mbt_dim": self.mbt_heads, "decoder_dim": self.decoder_heads}[name]
      _check(getattr(self, name) % heads == 0, f"model.{name}={getattr(self, name)} is not divisible by its {heads} heads")
    for width in (self.stem_width, *self.stage_widths):
      _check(width % self.norm_groups == 0, f"model.norm_groups={self.norm_groups} does not divide channel width {width}")
    for width in self.stage_widths:
      _check(width % self.group_width == 0, f"model.group_width={self.group_width} does not divide stage width {width}")
    _check(self.feature_dim % self.norm_groups == 0, f"model.norm_groups={self.norm_groups} does not divide feature_dim={self.feature_dim}")
    for lo, hi in self.mbt_depth_fractions:
      _check(0.0 <= lo < hi <= 1.0, f"model.mbt_depth_fractions must be increasing in [0, 1], got {self.mbt_depth_fractions}")
    _check(self.dtype in ("float32", "bfloat16"), f"model.dtype must be float32 or bfloat16, got {self.dtype!r}")
    _check(self.grouped_conv in ("native", "dense"), f"model.grouped_conv must be native or dense, got {self.grouped_conv!r}")
    _check(self.reconstruction_target in ("pixels", "tokens"),
           f"model.reconstruction_target must be 'pixels' or 'tokens', got {self.reconstruction_target!r}")


PRETRAIN_OBJECTIVES = ("paper", "all", "reconstruction")


@dataclasses.dataclass(frozen=True)
class LossConfig:
  """Loss weights (paper "Implementation Details"), reconstruction options and the pretraining objective.

  `pretrain_objective` picks the terms of stage 1 (`mfjax.losses.stage_terms`):
    'paper'          masked reconstruction of both sensors plus the perception
                     auxiliaries (depth, semantics, BEV, detection) predicted
                     from the partially visible tokens; no waypoint term, the
                     waypoints are learned in stage 2 (paper Sec. III-C, App.);
    'all'            every term the labels allow, waypoints included;
    'reconstruction' the two reconstruction terms only (no labels read).
  Imitation always uses every supervised term and no reconstruction.
  """

  waypoints: float = 1.0
  depth: float = 1.0
  semantics: float = 1.0
  bev: float = 1.0
  detection_heatmap: float = 0.2
  detection_yaw: float = 0.2
  detection_regression: float = 0.2
  reconstruction_image: float = 1.0  # lambda_1
  reconstruction_lidar: float = 1.0  # lambda_2
  reconstruct_masked_only: bool = True  # MAE: loss on removed tokens only
  norm_pix_loss: bool = False  # MAE's per-patch target normalisation
  bev_class_weights: tuple[float, float, float] = (1.0, 1.0, 3.0)  # other, road, lane marking
  focal_alpha: float = 2.0
  focal_beta: float = 4.0
  depth_max: float = 50.0  # m; depth labels are clipped here and scaled to [0, 1]
  pretrain_objective: Literal["paper", "all", "reconstruction"] = "paper"

  def validate(self) -> None:
    _check(self.pretrain_objective in PRETRAIN_OBJECTIVES,
           f"loss.pretrain_objective must be one of {PRETRAIN_OBJECTIVES}, got {self.pretrain_objective!r}")
    for field in dataclasses.fields(self):
      value = getattr(self, field.name)
      if isinstance(value, float):
        _check(math.isfinite(value) and value >= 0.0, f"loss.{field.name} must be finite and >= 0, got {value}")


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
  """AdamW as in the paper: lr 1e-4, wd 0.01, betas (0.9, 0.999), x0.1 at 30/41."""

  learning_rate: float = 1e-4
  weight_decay: float = 0.01
  b1: float = 0.9
  b2: float = 0.999
  decay_at_fraction: float = 30.0 / 41.0  # of the run's steps
  decay_factor: float = 0.1
  grad_clip_norm: float = 0.0  # 0 disables clipping

  def validate(self) -> None:
    _check(math.isfinite(self.learning_rate) and self.learning_rate > 0,
           f"optimizer.learning_rate must be finite and > 0, got {self.learning_rate}")
    for name in ("weight_decay", "decay_factor", "grad_clip_norm"):
      value = getattr(self, name)
      _check(math.isfinite(value) and value >= 0, f"optimizer.{name} must be finite and >= 0, got {value}")
    for name in ("b1", "b2"):
      value = getattr(self, name)
      _check(0.0 <= value < 1.0, f"optimizer.{name} must be in [0, 1), got {value}")
    _check(0.0 <= self.decay_at_fraction <= 1.0, f"optimizer.decay_at_fraction must be in [0, 1], got {self.decay_at_fraction}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The run: batch, steps, masking, logging and checkpoints (paper: batch 32 x 4 GPUs)."""

  batch_size: int = 128  # global batch, split over the data axis
  steps: int = 100_000  # gradient steps of the run (the lr decay is placed relative to it)
  pretrain_mask_ratio: float = 0.75  # MAE pretraining
  # Imitation, in-loop frames: TransFuser 2022's LiDAR rotation augmentation. With probability
  # `lidar_rotation_prob` a frame's LiDAR, BEV labels, boxes, waypoints and target point are rotated
  # together about the LiDAR mount by an angle drawn uniformly in +-lidar_rotation_deg; the camera is
  # unchanged (`mfjax.sensors.augment`). 0 deg = off.
  lidar_rotation_deg: float = 20.0
  lidar_rotation_prob: float = 0.9  # TransFuser: 1 - inv_augment_prob
  augment_mask_ratio: float = 0.0  # imitation: the masked-augmentation ratio (0 = off)
  augment_damage: str = "patch"  # what the ratio hides: a mode of mfjax.sensors.damage.DAMAGE_MODES
  # 'fixed': every sample at augment_mask_ratio; 'uniform': each sample's ratio uniform in [0, augment_mask_ratio)
  augment_ratio_draw: str = "fixed"
  log_every: int = 50  # steps between metric lines
  checkpoint_every: int = 1000  # steps between checkpoints
  keep_checkpoints: int = 3  # the last k are kept
  seed: int = 0

  def validate(self) -> None:
    _check(self.batch_size > 0, f"train.batch_size must be > 0, got {self.batch_size}")
    _check(self.steps > 0, f"train.steps must be > 0, got {self.steps}")
    for name in ("pretrain_mask_ratio", "augment_mask_ratio"):
      value = getattr(self, name)
      _check(0.0 <= value < 1.0, f"train.{name} must be in [0, 1), got {value}")
    _check(math.isfinite(self.lidar_rotation_deg) and 0.0 <= self.lidar_rotation_deg <= 180.0,
           f"train.lidar_rotation_deg must be in [0, 180], got {self.lidar_rotation_deg}")
    _check(0.0 <= self.lidar_rotation_prob <= 1.0, f"train.lidar_rotation_prob must be in [0, 1], got {self.lidar_rotation_prob}")
    for name in ("log_every", "checkpoint_every", "keep_checkpoints"):
      _check(getattr(self, name) > 0, f"train.{name} must be > 0, got {getattr(self, name)}")
    from mfjax.sensors.damage import DAMAGE_MODES, TOKEN_MODES  # the one damage vocabulary (evaluation and training)

    _check(self.augment_damage in DAMAGE_MODES,
           f"train.augment_damage must be one of {', '.join(DAMAGE_MODES)}, got {self.augment_damage!r}")
    _check(self.augment_ratio_draw in ("fixed", "uniform"),
           f"train.augment_ratio_draw must be 'fixed' or 'uniform', got {self.augment_ratio_draw!r}")
    _check(self.augment_ratio_draw == "fixed" or self.augment_damage not in TOKEN_MODES,
           f"train.augment_ratio_draw='uniform' draws a ratio per sample, which train.augment_damage="
           f"{self.augment_damage!r} cannot take: token masking hides one count of tokens per batch; use 'fixed'")


PRETRAIN_BEHAVIOURS = ("expert", "noisy_expert", "dagger")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  """Training data generated in the loop (mfjax.train.rollout): N envs, K frames, a replay ring, M updates.

  The envs are the training towns of the run's `Config.world`. One iteration
  records K frames from each of the N envs (the behaviour policy
  acts on each frame and holds its action for `action_repeat` 20 Hz sim
  steps, so frames are 10 Hz as TransFuser's agent), writes them to the
  replay ring and then takes M gradient steps on minibatches drawn from it.
  `num_envs` and `replay_capacity` are global and split over the data axis.
  """

  num_envs: int = 32
  frames_per_iteration: int = 2  # K, per env
  action_repeat: int = 2  # sim steps per recorded frame
  updates_per_iteration: int = 1  # M
  replay_capacity: int = 4096  # frames
  warmup_frames: int = 1024  # frames recorded before the first update
  dagger_beta: float = 0.0  # per episode: probability that the learner (model + PID) drives; the expert labels
  action_noise: float = 0.0  # std of Gaussian noise added to the behaviour's steer and throttle
  # Who drives while pretraining frames are recorded (the frames need no expert: the paper adds
  # unlabelled frames). 'expert'; 'noisy_expert' = the expert plus Gaussian noise of std
  # `pretrain_action_noise` on steer and throttle; 'dagger' = per episode the network being pretrained
  # drives (its waypoints through the PID) with probability `pretrain_dagger_beta`. In pretraining these
  # replace `dagger_beta` and `action_noise`, which are imitation's.
  pretrain_behaviour: Literal["expert", "noisy_expert", "dagger"] = "expert"
  pretrain_action_noise: float = 0.2
  pretrain_dagger_beta: float = 0.5

  def validate(self) -> None:
    for name in ("num_envs", "frames_per_iteration", "action_repeat", "updates_per_iteration", "replay_capacity"):
      _check(getattr(self, name) > 0, f"rollout.{name} must be > 0, got {getattr(self, name)}")
    _check(self.warmup_frames >= 0, f"rollout.warmup_frames must be >= 0, got {self.warmup_frames}")
    _check(self.replay_capacity >= self.num_envs * self.frames_per_iteration,
           f"rollout.replay_capacity={self.replay_capacity} must hold one iteration's "
           f"num_envs * frames_per_iteration = {self.num_envs * self.frames_per_iteration} frames")
    _check(0.0 <= self.dagger_beta <= 1.0, f"rollout.dagger_beta must be in [0, 1], got {self.dagger_beta}")
    _check(math.isfinite(self.action_noise) and self.action_noise >= 0.0,
           f"rollout.action_noise must be finite and >= 0, got {self.action_noise}")
    _check(self.pretrain_behaviour in PRETRAIN_BEHAVIOURS,
           f"rollout.pretrain_behaviour must be one of {PRETRAIN_BEHAVIOURS}, got {self.pretrain_behaviour!r}")
    _check(math.isfinite(self.pretrain_action_noise) and self.pretrain_action_noise >= 0.0,
           f"rollout.pretrain_action_noise must be finite and >= 0, got {self.pretrain_action_noise}")
    _check(0.0 <= self.pretrain_dagger_beta <= 1.0,
           f"rollout.pretrain_dagger_beta must be in [0, 1], got {self.pretrain_dagger_beta}")

  def behaviour(self, stage) -> tuple[float, float]:
    """(dagger beta, action noise std) of the behaviour that drives while `stage`'s frames are recorded.

    stage 'pretrain' reads `pretrain_behaviour`; 'imitation' or None (frames recorded outside a
    training stage, e.g. `experiments.record_dataset`) read `dagger_beta` and `action_noise`.
    """
    if stage == "pretrain":
      return {"expert": (0.0, 0.0), "noisy_expert": (0.0, self.pretrain_action_noise),
              "dagger": (self.pretrain_dagger_beta, 0.0)}[self.pretrain_behaviour]
    if stage in ("imitation", None):
      return self.dagger_beta, self.action_noise
    raise ValueError(f"stage must be 'pretrain', 'imitation' or None, got {stage!r}")


@dataclasses.dataclass(frozen=True)
class Config:
  """Everything that defines a run: the network and its sensors, its losses and training, its world and controller.

  `world` is the driving world the run's rollouts use (training towns) and
  the default world of a closed-loop evaluation; `controller` is the PID
  that drives the model's waypoints wherever the model drives (DAgger
  rollouts, `mfjax.eval.model_agent`, `mfjax.agents.ModelDriver`).
  """

  name: str = "paper"
  camera: CameraConfig = CameraConfig()
  lidar: LidarConfig = LidarConfig()
  model: ModelConfig = ModelConfig()
  loss: LossConfig = LossConfig()
  optimizer: OptimizerConfig = OptimizerConfig()
  train: TrainConfig = TrainConfig()
  rollout: RolloutConfig = RolloutConfig()
  world: WorldConfig = WORLD_PRESETS["paper"]
  controller: ControllerConfig = ControllerConfig()

  def validate(self) -> "Config":
    """Checks every field and the shapes they imply; returns self."""
    self.camera.validate()
    self.lidar.validate()
    self.model.validate()
    self.loss.validate()
    self.optimizer.validate()
    self.train.validate()
    self.rollout.validate()
    self.world.validate()
    self.controller.validate()
    m, cam, lid = self.model, self.camera, self.lidar
    _check(self.train.augment_damage != "token" or (m.architecture == "maskfuser" and m.late_fusion != "cnn"),
           f"train.augment_damage='token' masks joint tokens, which model.architecture={m.architecture!r} with "
           f"model.late_fusion={m.late_fusion!r} does not have; use a sensor damage mode such as 'patch'")
    token_px = m.token_px
    _check(
        cam.height % token_px == 0 and cam.width % token_px == 0,
        f"camera {cam.height}x{cam.width} must be divisible by 8*model.patch_size={token_px}",
    )
    _check(lid.bev_size % token_px == 0, f"lidar.bev_size={lid.bev_size} must be divisible by 8*model.patch_size={token_px}")
    _check(
        lid.bev_size % m.bev_label_size == 0,
        f"lidar.bev_size={lid.bev_size} must be a multiple of model.bev_label_size={m.bev_label_size}",
    )
    _check(
        cam.height % m.perception_stride == 0 and cam.width % m.perception_stride == 0,
        f"model.perception_stride={m.perception_stride} must divide the image size {cam.height}x{cam.width}",
    )
    for stage, (grid, stride) in enumerate(zip(m.mbt_fusion_grid, (4, 8))):
      cells = lid.bev_size // stride
      _check(
          grid == 0 or (grid > 0 and cells % grid == 0),
          f"model.mbt_fusion_grid[{stage}]={grid} must be 0 or divide the stage's BEV size {cells}",
      )
    if m.architecture == "transfuser":
      stride = 32  # stem and four stride-2 stages
      _check(cam.height % stride == 0 and cam.width % stride == 0 and lid.bev_size % stride == 0,
             f"model.architecture='transfuser' needs camera {cam.height}x{cam.width} and lidar.bev_size={lid.bev_size} divisible by 32")
      (ih, iw), (bh, bw) = m.gpt_image_anchors, m.gpt_bev_anchors
      _check(
          (cam.height // stride) % ih == 0 and (cam.width // stride) % iw == 0,
          f"model.gpt_image_anchors={m.gpt_image_anchors} must divide the stage-4 image map {cam.height // stride}x{cam.width // stride}",
      )
      _check(
          (lid.bev_size // stride) % bh == 0 and (lid.bev_size // stride) % bw == 0,
          f"model.gpt_bev_anchors={m.gpt_bev_anchors} must divide the stage-4 BEV map {lid.bev_size // stride}",
      )
      if m.early_fusion == "mbt":
        columns = m.mbt_polar_columns[1]  # stages 3 and 4 reuse stage 2's polar columns
        for stage, stride_s in ((3, 16), (4, 32)):
          _check(columns % (cam.width // stride_s) == 0,
                 f"model.mbt_polar_columns[1]={columns} must be a multiple of the stage-{stage} image width {cam.width // stride_s}")
    if m.early_fusion == "mbt":
      max_range = lid.range_m
      _check(
          m.max_depth * m.mbt_depth_fractions[-1][1] <= math.hypot(max_range, max_range / 2) + 1e-6,
          f"model.max_depth={m.max_depth} reaches beyond the BEV grid",
      )
    return self


def initialiser_config(config: Config) -> Config:
  """`config` with the train, loss and rollout sections at their defaults.

  The network reads none of them (only camera, lidar and model decide the
  parameter tree and its initial values; optimizer decides the optimizer
  state), so configs that differ only there share one initialiser
  (`mfjax.train.state.config_initialiser`) and one parameter-shape trace
  (`mfjax.checkpoints.param_shapes`).
  """
  return dataclasses.replace(config, train=TrainConfig(), loss=LossConfig(), rollout=RolloutConfig())


def _as_json(section) -> dict:
  """A config dataclass as the JSON-ready dict it reads back from a file (tuples become lists)."""
  return json.loads(json.dumps(dataclasses.asdict(section)))


def config_to_dict(config: Config) -> dict:
  """A JSON-ready dict of every config field (tuples become lists); `config_from_dict` inverts it."""
  return _as_json(config)


def config_differences(saved: dict, current: dict, sections: Optional[tuple[str, ...]] = None) -> list[str]:
  """Dotted names of every field whose value differs between two config dicts (e.g. 'model.vit_layers: 2 -> 3')."""
  found = []

  def walk(a, b, path):
    if isinstance(a, dict) and isinstance(b, dict):
      for key in sorted(set(a) | set(b)):
        walk(a.get(key), b.get(key), f"{path}.{key}" if path else key)
    elif a != b:
      found.append(f"{path}: {a!r} -> {b!r}")

  for key in sorted(set(saved) | set(current)):
    if sections is None or key in sections:
      walk(saved.get(key), current.get(key), key)
  return found


def upgrade_config_dict(data: dict) -> dict:
  """`data` in the current layout: a config dict without `world` and `controller` sections gets them.

  Such a dict (every run and exported model saved before those sections
  existed, the shipped models among them) names its world preset in
  `rollout.world`: that key becomes `world` = the preset's fields, and
  `controller` = `ControllerConfig()`'s, the constants every run used then.
  Then every field the dict lacks gets its dataclass default (a field added
  since it was saved, such as `train.augment_ratio_draw`: the value every
  run had before), so a run saved before a field existed resumes and
  compares as it did. Fields it has are kept. A copy either way.
  Both `config_from_dict` and the resume comparison
  (`mfjax.train.checkpoint`) read dicts through it.

  Raises ConfigError when `rollout.world` names no world preset.
  """
  data = copy.deepcopy(data)
  if not isinstance(data, dict):
    return data
  if "world" not in data:
    rollout = data.get("rollout")
    name = rollout.pop("world", "paper") if isinstance(rollout, dict) else "paper"  # 'paper': the old field's default
    if name not in WORLD_PRESETS:
      raise ConfigError(f"rollout.world={name!r} is not a world preset; choose one of {sorted(WORLD_PRESETS)}")
    data["world"] = _as_json(WORLD_PRESETS[name])
    data.setdefault("controller", _as_json(ControllerConfig()))
  _fill_missing(config_to_dict(Config()), data)
  return data


def _fill_missing(defaults: dict, values: dict) -> None:
  """Adds to `values` (in place) every key of `defaults` it lacks, recursing into sections present in both.

  With `config_to_dict(Config())` as `defaults`, a field added to mfjax
  after a dict was saved takes its default, the value every run had before
  the field existed. Fields `values` has, known or not, are left as they are.
  """
  for key, default in defaults.items():
    if key not in values:
      values[key] = copy.deepcopy(default)
    elif isinstance(default, dict) and isinstance(values[key], dict):
      _fill_missing(default, values[key])


def config_from_dict(data: dict) -> Config:
  """The inverse of `dataclasses.asdict` for `Config` (JSON lists become tuples); validated.

  A dict of the earlier layout is upgraded first (`upgrade_config_dict`).
  Raises ConfigError naming any unknown section or field (e.g. a run saved by
  a newer mfjax).
  """
  if not isinstance(data, dict):
    raise ConfigError(f"a config must be a dict, got {type(data).__name__}")
  data = upgrade_config_dict(data)

  def build(cls, values: dict, where: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
      raise ConfigError(f"unknown config field(s) {', '.join(where + k for k in unknown)}")
    kwargs = {}
    for name, value in values.items():
      default = getattr(cls(), name)
      if dataclasses.is_dataclass(default):
        kwargs[name] = build(type(default), value, f"{where}{name}.")
      elif isinstance(default, tuple):
        kwargs[name] = _to_tuple(value)
      else:
        kwargs[name] = value
    return cls(**kwargs)

  return build(Config, data, "").validate()


def _to_tuple(value):
  if isinstance(value, list):
    return tuple(_to_tuple(v) for v in value)
  return value
