"""mfjax.sim: a pure-JAX driving world (procedural towns, traffic, infractions, expert) as a brax env.

See README.md in this folder for the module layout.
"""

from mfjax.configs.world import WORLD_PRESETS, EgoConfig, ExpertConfig, InfractionConfig, TrafficConfig, WorldConfig, get_world_config
from mfjax.sim.dynamics import EgoState, step_ego
from mfjax.sim.env import INFO_KEYS, METRIC_KEYS, DrivingEnv, default_observation
from mfjax.sim.expert import ExpertOutput, expert_plan
from mfjax.sim.geometry import boxes_overlap
from mfjax.sim.town import Town, stack_towns, take_town
from mfjax.sim.town_gen import build_town, build_towns
from mfjax.sim.world import WorldState, reset_world, step_world
from mfjax.sim.wrappers import FreshAutoResetWrapper, create_env

__all__ = [
    "DrivingEnv", "EgoConfig", "EgoState", "ExpertConfig", "ExpertOutput", "FreshAutoResetWrapper", "INFO_KEYS",
    "InfractionConfig", "METRIC_KEYS", "Town", "TrafficConfig", "WORLD_PRESETS", "WorldConfig", "WorldState",
    "boxes_overlap", "build_town", "build_towns", "create_env", "default_observation", "expert_plan",
    "get_world_config", "reset_world", "stack_towns", "step_ego", "step_world", "take_town",
]
