"""A network that drives its predicted waypoints through TransFuser's PID controller.

    driver = ModelDriver(config)                                   # the network of config, config.controller
    controller = driver.init(num)                                  # ControllerState, leaves [B, ...]
    action, controller, predictions = driver.act(params, inputs, speed, controller)

One decision: `build_model(config).apply(params, inputs)` in driving mode
gives waypoints [B, T, 2] (vehicle frame, x forward, y left, metres, 0.5 s
apart), and `mfjax.control.decision_step` turns each env's waypoints and
speed into its controls and holds them for `controller.action_repeat`
simulator frames. Non-finite predictions (NaN params) give a full brake.
The closed-loop model agent (`mfjax.eval.agents.ModelAgent`, damaged
sensors) and in-loop training's behaviour policy (`mfjax.train.behaviour`,
DAgger) both drive with it; `model_inputs` (`mfjax.sensors.observe`) is the
observation -> `SensorInput` step both take.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Optional

import jax
import jax.numpy as jnp

from mfjax.configs import Config
from mfjax.configs.controller import ControllerConfig
from mfjax.control import ControllerState, decision_step, init_controller
from mfjax.models import build_model
from mfjax.types import SensorInput


@dataclasses.dataclass(frozen=True)
class ModelDriver:
  """The network of `config` and TransFuser's PID with `config.controller`'s constants (hashable: a jit static)."""

  config: Config

  @property
  def controller(self) -> ControllerConfig:
    return self.config.controller

  def init(self, num: int) -> ControllerState:
    """Fresh controllers of `num` envs (leaves [num, ...])."""
    return jax.vmap(lambda _: init_controller(self.controller))(jnp.arange(num))

  def predict(self, params: Any, inputs: SensorInput, token_keep: Optional[jax.Array] = None):
    """The network's predictions (`Predictions`, leaves [B, ...]) in driving mode; token_keep [B, N] or None."""
    extra = {} if token_keep is None else {"token_keep": token_keep}
    return build_model(self.config).apply(params, inputs, **extra)[0]

  def control(self, waypoints: jax.Array, speed: jax.Array,
              controller: ControllerState) -> tuple[jax.Array, ControllerState]:
    """Waypoints [B, T, 2] m (vehicle frame) and speeds [B] m/s -> actions [B, 3] and the advanced controllers."""
    return jax.vmap(lambda w, v, c: decision_step(w, v, c, self.controller))(waypoints, speed, controller)

  def act(self, params: Any, inputs: SensorInput, speed: jax.Array, controller: ControllerState,
          token_keep: Optional[jax.Array] = None,
          to_vehicle: Optional[Callable[[jax.Array], jax.Array]] = None) -> tuple[jax.Array, ControllerState, Any]:
    """One decision of B envs: (actions [B, 3], controllers, predictions).

    `to_vehicle` maps the predicted waypoints [B, T, 2] into the vehicle
    frame the PID drives in, where the inputs were rendered in another one
    (training's LiDAR rotation); None: they already are.
    """
    predictions = self.predict(params, inputs, token_keep)
    waypoints = predictions.waypoints if to_vehicle is None else to_vehicle(predictions.waypoints)
    action, controller = self.control(waypoints, speed, controller)
    return action, controller, predictions
