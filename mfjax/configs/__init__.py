"""Configs: frozen dataclasses, the `paper` / `cpu` / `tiny` presets, overrides."""

from mfjax.configs.base import (
    TRUNK_STRIDE,
    CameraConfig,
    Config,
    ConfigError,
    LidarConfig,
    LossConfig,
    ModelConfig,
    OptimizerConfig,
    RolloutConfig,
    TrainConfig,
    config_differences,
    config_from_dict,
    config_to_dict,
)
from mfjax.configs.overrides import apply_overrides
from mfjax.configs.presets import PRESETS, VARIANT_ROWS, VARIANTS, get_config

__all__ = [
    "CameraConfig",
    "Config",
    "ConfigError",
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
    "apply_overrides",
    "config_differences",
    "config_from_dict",
    "config_to_dict",
    "get_config",
]
