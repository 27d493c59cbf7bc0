"""`DrivingEnv`: the driving world as a stateless brax `Env`.

    env = DrivingEnv("tiny")                    # or a WorldConfig; split="train" | "eval" | "all"
    state = env.reset(rng)                      # brax State; the world is state.pipeline_state
    state = env.step(state, action)             # action [3]: steer [-1, 1], throttle [0, 1], brake [0, 1]

* `state.pipeline_state` is the `WorldState`; the towns are static data held by
  the env (`env.towns`, stacked [T, ...]) and indexed by `world.town`.
* `state.obs` is `observation_fn(world, towns)`, a dict of arrays. The default
  (`default_observation`) is {"speed": [1] m/s, "target_point": [2] m in the
  ego frame (x forward, y left, rear axle origin), "command": [] int32 CARLA
  road option}; sensors (next issue) plug in their own function, which
  indexes the stacked towns with `world.town`.
* `state.metrics` (keys fixed at reset, `METRIC_KEYS`, float32 scalars): the
  step's infraction events (collision_vehicle / _pedestrian / _static,
  red_light: counts registered this step; outside_lanes_m (route metres
  passed outside the lanes or in a wrong lane), route_passed_m (route metres
  passed, as the leaderboard's outside-lanes test counts them), driven_m
  (odometer), progress_m: metres this step; route_deviation, blocked, timeout,
  completed: 1 on the step the route ends so), plus route_completion
  (percent, current) and speed (m/s).
* `state.info` (`INFO_KEYS`): the expert's action [3] and waypoints [4, 2]
  (the labels, for the state *after* the step), the target point [2] and
  command, and the scenario rng for auto-reset.
* `state.done` is 1 once the route ends (completed, deviation, blocked,
  timeout); collisions do not end it (as in CARLA).
* `state.reward` = progress_m - 10 (collisions + red lights) - 0.5 outside_lanes_m,
  a simple shaped reward; the driving score itself is computed from metrics.
"""

from __future__ import annotations

from typing import Callable, Optional

import brax.envs
import jax
import jax.numpy as jnp
from brax.envs.base import State

from mfjax.sim import expert as expert_lib, geometry, infractions as inf_lib, town_gen, world as world_lib
from mfjax.configs.world import WorldConfig, get_world_config
from mfjax.sim.town import Town
from mfjax.sim.world import WorldState

METRIC_KEYS = ("collision_vehicle", "collision_pedestrian", "collision_static", "red_light", "outside_lanes_m",
               "route_passed_m", "driven_m", "progress_m", "route_deviation", "blocked", "timeout", "completed", "route_completion", "speed")
INFO_KEYS = ("expert_action", "expert_waypoints", "target_point", "command", "scenario_rng")

ObservationFn = Callable[[WorldState, Town], dict]


def target_point_ego(world: WorldState) -> jax.Array:
  """[2] m, the route planner's target point in the ego frame."""
  return geometry.to_local(world.progress.target_point, world.ego.position, world.ego.yaw)


def default_observation(world: WorldState, towns: Town) -> dict:
  """Ego speed [1] m/s, target point [2] m (ego frame) and command [] int32."""
  del towns
  return {"speed": world.ego.speed[None], "target_point": target_point_ego(world), "command": world.progress.command}


class DrivingEnv(brax.envs.Env):
  """Procedural towns, traffic and infractions as a pure-JAX brax env (see module docstring)."""

  def __init__(self, config: WorldConfig | str = "tiny", split: str = "train",
               observation_fn: Optional[ObservationFn] = None, compute_expert: bool = True, **unused):
    del unused  # brax.envs.create passes extra keyword arguments through
    self.config = get_world_config(config) if isinstance(config, str) else config.validate()
    self.towns = town_gen.build_towns(self.config)
    c = self.config
    choices = {"train": range(c.num_train_towns), "eval": range(c.num_train_towns, c.num_towns), "all": range(c.num_towns)}
    if split not in choices:
      raise ValueError(f"split must be one of {sorted(choices)}, got {split!r}")
    self.split = split
    self.town_choices = jnp.asarray(list(choices[split]), jnp.int32)
    self.observation_fn = observation_fn or default_observation
    self.compute_expert = compute_expert

  # -- brax API ---------------------------------------------------------------
  def reset(self, rng: jax.Array) -> State:
    return self.reset_to(rng)

  def reset_to(self, rng: jax.Array, town: jax.Array | None = None, route: jax.Array | None = None,
               route_length_m: jax.Array | float | None = None) -> State:
    """Reset with an optional fixed town index (into all towns), route index and route-length cap (m).

    With `route_length_m`, only the first min(cap, length) m of the route count
    (completion, the 'completed' end, the timeout); see `world.reset_world`.

    `rng` may be a raw uint32 key (`jax.random.PRNGKey`, brax's convention) or
    a typed key (`jax.random.key`); the world keeps raw keys.
    """
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
      rng = jax.random.key_data(rng)
    rng_world, rng_next = jax.random.split(rng)
    world = world_lib.reset_world(self.towns, rng_world, self.config, self.town_choices, town=town, route=route,
                                  route_length_m=route_length_m)
    metrics = {key: jnp.zeros(()) for key in METRIC_KEYS}
    metrics["route_completion"] = world.progress.completion
    return State(pipeline_state=world, obs=self.observation_fn(world, self.towns), reward=jnp.zeros(()),
                 done=jnp.zeros(()), metrics=metrics, info=self._info(world, rng_next))

  def step(self, state: State, action: jax.Array) -> State:
    world, events = world_lib.step_world(self.towns, state.pipeline_state, action, self.config)
    metrics = {key: jnp.asarray(events.get(key, 0.0), jnp.float32) for key in METRIC_KEYS}
    metrics["route_completion"] = world.progress.completion
    metrics["speed"] = world.ego.speed
    penalties = (metrics["collision_vehicle"] + metrics["collision_pedestrian"] + metrics["collision_static"]
                 + metrics["red_light"])
    reward = metrics["progress_m"] - 10.0 * penalties - 0.5 * metrics["outside_lanes_m"]
    done = (world.infractions.status != inf_lib.RUNNING).astype(jnp.float32)
    info = dict(state.info)
    info.update(self._info(world, state.info["scenario_rng"]))
    return state.replace(pipeline_state=world, obs=self.observation_fn(world, self.towns), reward=reward, done=done,
                         metrics=metrics, info=info)

  def _info(self, world: WorldState, scenario_rng: jax.Array) -> dict:
    if self.compute_expert:
      plan = expert_lib.expert_plan(self.towns, world, self.config)
      action, waypoints = plan.action, plan.waypoints
    else:
      action = jnp.zeros(3)
      waypoints = jnp.zeros((self.config.expert.waypoint_count, 2))
    return {"expert_action": action, "expert_waypoints": waypoints, "target_point": target_point_ego(world),
            "command": world.progress.command, "scenario_rng": scenario_rng}

  @property
  def observation_size(self):
    state = jax.eval_shape(self.reset, jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: x.shape, state.obs)

  @property
  def action_size(self) -> int:
    return 3

  @property
  def backend(self) -> str:
    return "mfjax"


brax.envs.register_environment("mfjax_driving", DrivingEnv)
