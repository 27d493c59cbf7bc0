"""Configs: one frozen dataclass tree (network, training, world, controller), the `paper` / `cpu` / `tiny` presets, overrides."""

from mfjax.configs.base import (
    TRUNK_STRIDE,
    CameraConfig,
    Config,
    LidarConfig,
    LossConfig,
    ModelConfig,
    OptimizerConfig,
    RolloutConfig,
    TrainConfig,
    config_differences,
    config_from_dict,
    config_to_dict,
    initialiser_config,
    upgrade_config_dict,
)
from mfjax.configs.controller import ControllerConfig
from mfjax.configs.overrides import apply_overrides
from mfjax.configs.presets import EVALUATION_SECTIONS, PRESETS, VARIANT_ROWS, VARIANTS, evaluation_config, get_config
from mfjax.configs.world import WORLD_PRESETS, WorldConfig, get_world_config
from mfjax.exceptions import ConfigError

__all__ = [
    "CameraConfig",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "EVALUATION_SECTIONS",
    "LidarConfig",
    "LossConfig",
    "ModelConfig",
    "OptimizerConfig",
    "PRESETS",
    "RolloutConfig",
    "TRUNK_STRIDE",
    "TrainConfig",
    "VARIANTS",
    "VARIANT_ROWS",
    "WORLD_PRESETS",
    "WorldConfig",
    "apply_overrides",
    "config_differences",
    "config_from_dict",
    "config_to_dict",
    "evaluation_config",
    "get_config",
    "get_world_config",
    "upgrade_config_dict",
]
