"""In-loop training's behaviour policy: the expert, the learner (DAgger) or either with action noise.

    policy = BehaviourPolicy(ModelDriver(config), dagger_beta=0.5, action_noise=0.1)
    state = policy.init(rng, num)                                           # BehaviourState, leaves [N, ...]
    actions, state, _ = policy.act(params, env_state, frames, state, rng)   # actions [N, 3]

An agent of `mfjax.agents.core`'s interface, acting once per recorded
frame. Each episode is driven, with probability `dagger_beta` drawn when it
begins, by the learner: the current params' waypoints through TransFuser's
PID (`mfjax.agents.ModelDriver`, on the frame's `SensorInput`, the
waypoints turned back by `to_vehicle` where the frame was rendered
rotated); otherwise by the expert (`info['expert_action']`). Gaussian noise
of standard deviation `action_noise` is added to the steer and throttle of
whoever drives, clipped back into the action box. A new episode (the
previous step's `done`) redraws its driver and resets its controller.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp

from mfjax.agents import ModelDriver


@flax.struct.dataclass
class BehaviourState:
  """Per env: who drives the episode, and the learner's PID controller."""

  learner_drives: jax.Array  # [N] bool, drawn per episode with probability dagger_beta
  controller: Any  # mfjax.control.ControllerState, leaves [N, ...]


@dataclasses.dataclass(frozen=True)
class BehaviourPolicy:
  """Expert or learner per episode, plus action noise (see the module docstring)."""

  driver: ModelDriver
  dagger_beta: float = 0.0  # probability that the learner drives an episode
  action_noise: float = 0.0  # std of the Gaussian noise on steer and throttle
  # [N] env states -> [N, T, 2] -> [N, T, 2]: the predicted waypoints back into the vehicle frame; None: identity.
  to_vehicle: Optional[Callable[[Any, jax.Array], jax.Array]] = None

  def init(self, rng: jax.Array, num: int) -> BehaviourState:
    """`num` envs: drivers drawn from `rng`, fresh controllers."""
    return BehaviourState(learner_drives=jax.random.uniform(rng, (num,)) < self.dagger_beta,
                          controller=self.driver.init(num))

  def act(self, params, env_state, frames, state: BehaviourState,
          rng: jax.Array) -> tuple[jax.Array, BehaviourState, dict]:
    """Actions [N, 3] (steer, throttle, brake) for the frames (SensorInput, Labels) of `env_state`; new state; {}."""
    num = env_state.done.shape[0]
    key_beta, key_noise = jax.random.split(rng)
    # A new episode began where the previous step ended one: redraw the driver, reset its controller.
    new_episode = env_state.done > 0
    fresh = self.driver.init(num)
    controller = jax.tree.map(lambda f, c: jnp.where(new_episode.reshape((-1,) + (1,) * (c.ndim - 1)), f, c),
                              fresh, state.controller)
    learner_drives = jnp.where(new_episode, jax.random.uniform(key_beta, (num,)) < self.dagger_beta,
                               state.learner_drives)
    actions = env_state.info["expert_action"]
    if self.dagger_beta > 0.0:
      inputs, _ = frames
      to_vehicle = None if self.to_vehicle is None else (lambda waypoints: self.to_vehicle(env_state, waypoints))
      learner, controller, _ = self.driver.act(params, inputs, env_state.pipeline_state.ego.speed, controller,
                                               to_vehicle=to_vehicle)
      actions = jnp.where(learner_drives[:, None], learner, actions)
    if self.action_noise > 0.0:
      noise = self.action_noise * jax.random.normal(key_noise, (num, 2))
      actions = jnp.concatenate([jnp.clip(actions[:, :1] + noise[:, :1], -1.0, 1.0),
                                 jnp.clip(actions[:, 1:2] + noise[:, 1:], 0.0, 1.0), actions[:, 2:]], axis=-1)
    return actions, BehaviourState(learner_drives=learner_drives, controller=controller), {}
