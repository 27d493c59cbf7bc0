"""Closed-loop agents: `mfjax.agents.core`'s init / act pair over explicit state pytrees.

An agent is a frozen dataclass. Its fields are static: they are hashable and
form the jit cache key. Its weights are `params`, which is left out of
equality and hashing and is passed to the compiled loop as an argument. It
has two methods:

  init(rng, mask_ratio) -> state                                  one route
  act(params, env_state, obs, state, rng) -> (action, state, aux) batched [B], once per decision

The closed loop (`closed_loop.py`) runs one decision every
`decision_frames` simulator frames: it renders the sensors if
`uses_sensors` (else `obs` is the env's own observation), calls `act` once
on the whole batch (rng None: the agents' randomness is in their state) and
steps every route `decision_frames` frames with the action. `action` is
[B, 3]: steer in [-1, 1] (> 0 left), throttle in [0, 1], brake in [0, 1].
`aux` is a dict of [B, ...] arrays for GIFs; an agent without a network
returns {}.

* `ExpertAgent`: the sim's privileged autopilot, `env_state.info['expert_action']`
  on every frame (20 Hz, no sensors; it needs the env built with
  compute_expert=True, which `uses_expert` asks for).
* `ModelAgent(config, damage='patch')`: any `mfjax.configs` variant, including the baselines
  `transfuser`, `latent_transfuser` and `image_only`. On each decision (every 2nd frame, TransFuser's
  action repeat) it turns the observations into the network's inputs
  (`mfjax.sensors.model_inputs`), applies its damage mode
  (`mfjax.sensors.damage.DAMAGE_MODES`, static: one per agent, so one per
  evaluation) in episode mode at the route's mask ratio
  (`sensing.route_damage`, patch side model.token_px, key from the route's
  key): blanked camera / BEV patches and the LiDAR points inside them, a
  dropped sensor, or, for 'token' (token models only), MAE masking of the
  joint tokens. It then drives with `mfjax.agents.ModelDriver` (the PID of `config.controller`): the network
  in driving mode predicts waypoints [T, 2] (vehicle frame, x forward, y
  left), and `mfjax.control.decision_step` turns them and the route's speed
  into controls, held for the decision's frames. Non-finite predictions
  (NaN params) give a full brake.
* `ScriptedAgent`: open-loop scripted controls for tests and sanity baselines.
  It can take the expert's steering, throttle or brake per channel, or
  constants from its params (`ScriptedPlan`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.agents import ModelDriver
from mfjax.configs import Config
from mfjax.control import ControllerConfig, ControllerState, init_controller
from mfjax.eval.sensing import route_damage, token_segments
from mfjax.sensors.damage import TOKEN_MODES, check_damage, check_token_ratios
from mfjax.sensors.observe import model_inputs

__all__ = ["AGENTS", "ExpertAgent", "ExpertState", "ModelAgent", "ModelAgentState", "ScriptedAgent",
           "ScriptedPlan", "model_agent"]


# ----------------------------------------------------------------------------- expert


@flax.struct.dataclass
class ExpertState:
  """The expert keeps no state of its own; `frame` counts simulator frames."""

  frame: jax.Array  # [] int32


@dataclasses.dataclass(frozen=True)
class ExpertAgent:
  """The sim's privileged autopilot (info['expert_action'] every frame)."""

  name: str = "expert"
  params: Any = dataclasses.field(default=None, compare=False, hash=False, repr=False)

  decision_frames: ClassVar[int] = 1
  uses_sensors: ClassVar[bool] = False
  uses_expert: ClassVar[bool] = True
  model_config: ClassVar[Optional[Config]] = None

  def init(self, rng: jax.Array, mask_ratio: jax.Array) -> ExpertState:
    del rng, mask_ratio  # the expert is privileged: sensor damage does not reach it
    return ExpertState(frame=jnp.zeros((), jnp.int32))

  def act(self, params, env_state, obs, state: ExpertState, rng=None) -> tuple[jax.Array, ExpertState, dict]:
    """Actions [B, 3] = info['expert_action'] of the batch."""
    del params, obs, rng
    return env_state.info["expert_action"], state.replace(frame=state.frame + 1), {}


# ----------------------------------------------------------------------------- scripted


@flax.struct.dataclass
class ScriptedPlan:
  """Params of a `ScriptedAgent`: per channel (steer, throttle, brake) a constant or the expert's value."""

  action: jax.Array  # [3] steer [-1, 1], throttle [0, 1], brake [0, 1], used where use_expert is False
  use_expert: jax.Array  # [3] bool, take the expert's value of that channel instead

  @classmethod
  def make(cls, steer: float | None = 0.0, throttle: float | None = 0.0, brake: float | None = 0.0) -> "ScriptedPlan":
    """None for a channel means: the expert's value."""
    values = (steer, throttle, brake)
    return cls(action=jnp.asarray([0.0 if v is None else v for v in values], jnp.float32),
               use_expert=jnp.asarray([v is None for v in values]))


@dataclasses.dataclass(frozen=True)
class ScriptedAgent(ExpertAgent):
  """Scripted open-loop controls (params: `ScriptedPlan`); one compile serves every plan.

  Everything but `act` is the expert's: no sensors, no state but the frame count.
  """

  name: str = "scripted"

  def act(self, params: ScriptedPlan, env_state, obs, state: ExpertState, rng=None) -> tuple[jax.Array, ExpertState, dict]:
    """Actions [B, 3]: the plan's constants, or the expert's value per channel."""
    del obs, rng
    action = jnp.where(params.use_expert, env_state.info["expert_action"], params.action)
    return action, state.replace(frame=state.frame + 1), {}


# ----------------------------------------------------------------------------- learned model


@flax.struct.dataclass
class ModelAgentState:
  """A model agent's state for one route (add a leading [B] in the loop)."""

  controller: ControllerState
  waypoints: jax.Array  # [T, 2] m, vehicle frame (x forward, y left), the latest prediction
  damage_key: jax.Array  # [2] uint32, the route's sensor-damage key (episode mode)
  mask_ratio: jax.Array  # [] float32, the damage ratio (patches or tokens, by the agent's damage mode)


@dataclasses.dataclass(frozen=True)
class ModelAgent:
  """A MaskFuser-family network driven by TransFuser's PID controller (see module docstring)."""

  config: Config  # the network and, in `config.controller`, the PID that drives its waypoints
  name: str = "model"
  params: Any = dataclasses.field(default=None, compare=False, hash=False, repr=False)
  damage: str = "patch"  # a mode of mfjax.sensors.damage.DAMAGE_MODES, applied at each route's mask ratio

  uses_sensors: ClassVar[bool] = True
  uses_expert: ClassVar[bool] = False

  def __post_init__(self):
    check_damage(self.damage)
    if self.damage in TOKEN_MODES:
      token_segments(self.config)  # raises for networks without joint tokens

  def check_ratios(self, ratios) -> None:
    """Raises ValueError for ratios the damage mode cannot apply ('token': one must stay visible)."""
    if self.damage in TOKEN_MODES:
      check_token_ratios(self.config, ratios)

  @property
  def controller(self) -> ControllerConfig:
    return self.config.controller

  @property
  def decision_frames(self) -> int:
    return self.controller.action_repeat

  @property
  def model_config(self) -> Config:
    return self.config

  @property
  def patch_px(self) -> int:
    return self.config.model.token_px

  def init(self, rng: jax.Array, mask_ratio: jax.Array) -> ModelAgentState:
    """rng: [2] uint32 route key; mask_ratio: [] in [0, 1]."""
    steps = self.config.model.num_waypoints
    return ModelAgentState(controller=init_controller(self.controller), waypoints=jnp.zeros((steps, 2), jnp.float32),
                           damage_key=jax.random.fold_in(rng, 0xDA4A6E), mask_ratio=jnp.asarray(mask_ratio, jnp.float32))

  @property
  def driver(self) -> ModelDriver:
    return ModelDriver(self.config)

  def inputs(self, state: ModelAgentState, obs: dict):
    """[B] observations -> (damaged SensorInput, image mask [B, h, w], BEV mask [B, s, s], token_keep [B, N] or None)."""
    return route_damage(state.damage_key, model_inputs(obs), state.mask_ratio, self.damage, self.config)

  def act(self, params, env_state, obs: dict, state: ModelAgentState,
          rng=None) -> tuple[jax.Array, ModelAgentState, dict]:
    """One network call on the batch: obs leaves [B, ...] (keys of `sensing.make_route_sensor_fn`) -> actions [B, 3]."""
    del rng
    inputs, _, _, keep = self.inputs(state, obs)
    action, controller, predictions = self.driver.act(params, inputs, env_state.pipeline_state.ego.speed,
                                                      state.controller, token_keep=keep)
    waypoints = predictions.waypoints.astype(jnp.float32)  # [B, T, 2]
    aux = {
        "image": inputs.image,  # [B, H, W, 3], as the network saw it (damaged)
        "lidar_bev": inputs.lidar_bev,  # [B, S, S, 2]
        "waypoints": waypoints,  # [B, T, 2] m, vehicle frame
        "bev": jnp.argmax(predictions.bev, -1).astype(jnp.int8),  # [B, s, s] class
        "semantics": jnp.argmax(predictions.semantics, -1).astype(jnp.int8),  # [B, h, w] class
        "depth": predictions.depth,  # [B, h, w] in [0, 1]
    }
    return action, state.replace(controller=controller, waypoints=waypoints), aux


def model_agent(config: Config, params: Any, name: str = "model", damage: str = "patch") -> ModelAgent:
  """A `ModelAgent` holding `params` (from `mfjax.checkpoints.load_model` or `build_model(config).init`).

  The PID driving its waypoints has `config.controller`'s constants (a loaded
  model's: those it was trained with, or `--set controller.FIELD=VALUE`).
  """
  return ModelAgent(config=config, name=name, params=params, damage=damage)


AGENTS = ("expert", "model", "scripted")
