"""Configs: frozen dataclasses, the `paper` / `cpu` / `tiny` presets, overrides."""

from mfjax.configs.base import (
    CameraConfig,
    Config,
    ConfigError,
    LidarConfig,
    LossConfig,
    ModelConfig,
    OptimizerConfig,
    TrainConfig,
)
from mfjax.configs.overrides import apply_overrides
from mfjax.configs.presets import PRESETS, VARIANTS, get_config

__all__ = [
    "CameraConfig",
    "Config",
    "ConfigError",
    "LidarConfig",
    "LossConfig",
    "ModelConfig",
    "OptimizerConfig",
    "PRESETS",
    "TrainConfig",
    "VARIANTS",
    "apply_overrides",
    "get_config",
]
