"""The agent interface: a pair of pure functions, `init` and `act`, that every rollout drives with.

An agent is a frozen dataclass (hashable: it is a static argument of the
jitted loop) with

  init(rng, ...) -> agent_state
  act(params, env_state, obs, agent_state, rng) -> (action [B, 3], agent_state, aux)

`act` runs once per decision on a batch of B envs (leaves [B, ...]); the
rollout then steps every env `decision_frames` simulator frames with the
returned action. `params` are the agent's weights (None for agents without
any), `env_state` the envs' brax `State` (privileged: only the expert and
the speedometer read it), `obs` what the rollout rendered for this decision
(the closed loop's sensor dict, in-loop training's recorded frame) and
`rng` a key, or None where the rollout draws none (closed-loop agents keep
their randomness in their state). `action` is steer in [-1, 1] (> 0 left),
throttle in [0, 1], brake in [0, 1]; `aux` a dict of [B, ...] named
intermediates (what the network saw and predicted, for GIFs), {} for an
agent without a network. `init`'s arguments are the rollout's episode
inputs: a route key and mask ratio per episode in evaluation
(`mfjax.eval.agents`), one key and the number of envs in training
(`mfjax.train.behaviour`).

The same pair drives in-loop training (`mfjax.train.rollout.make_rollout`
calls `act` once per recorded frame and repeats the action
`rollout.action_repeat` times in the env) and closed-loop evaluation
(`mfjax.eval.closed_loop`, once per decision, the action held for
`agent.decision_frames` frames).
"""

from __future__ import annotations

from typing import Any, Protocol

import jax


class Agent(Protocol):
  """What a rollout needs of an agent (see the module docstring)."""

  decision_frames: int  # simulator frames each action is held for

  def act(self, params: Any, env_state: Any, obs: Any, agent_state: Any,
          rng: jax.Array | None) -> tuple[jax.Array, Any, dict]:
    ...
