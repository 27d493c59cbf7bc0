"""Closed-loop evaluation: every route, repeat and mask ratio of a suite in one compiled, batched loop.

    from mfjax.eval import ExpertAgent, evaluate, get_suite, model_agent
    result = evaluate(ExpertAgent(), get_suite("smoke"), mask_ratio=0.0, repeats=1, world="tiny")
    result["summary"]["0.0"]["ds"], result["routes"][0]["status"]

Batch layout: B = mask ratios x repeats x routes, flattened in that order.
Entry b is reset with `DrivingEnv.reset_to(suite.scenario_key(route, repeat),
town, route, route_length_m=spec.length_m)`, so every mask ratio sees the
same traffic, and it renders under its route's weather preset.
The env is `DrivingEnv(world, split='eval')`. Its own observation is the
cheap default (speed, target point, command). The camera and LiDAR are
rendered by the loop (`sensing.make_route_sensor_fn`) only on decision
frames, because the network acts on every 2nd frame (action repeat 2);
rendering inside env.step would cost twice as much.

One decision = sensors (if the agent uses them), one batched `agent.decide`,
then `agent.decision_frames` frames of per-route `agent.control` + `env.step`
(vmapped). The body is a `lax.scan` over `chunk` decisions, jitted once per
(agent, world, batch, chunk, recording) and cached. A Python loop calls it
until every route has ended; fixed shapes throughout, and ended routes keep
stepping with their progress and infractions frozen by the sim. Every route
ends by its timeout (0.8 s/m * counted length + 5 s), so the loop
terminates.

Per route (`routes` in the result), with the leaderboard record names:
rc, penalty, ds (`metrics.route_score`, with RC snapped to 100 within 10 m
of the counted end), infractions {collisions_pedestrian, collisions_vehicle,
collisions_layout, red_light, stop_infraction (always 0: the world has no stop
signs), route_dev, vehicle_blocked, route_timeout}, outside_pct (% of the
route passed outside the driving lanes or in a wrong lane, the leaderboard's
`OutsideRouteLanesTest` percentage), outside_m and route_passed_m (its two
metre counts), status (completed / deviated /
blocked / timed_out, or running if the loop was cut short), end_time_s,
driven_km (odometer) and completed_km (RC / 100 * counted length).
Per mask ratio (`summary[str(ratio)]`): `metrics.aggregate` over the repeats.
Timing (`timing`): compile_s; wall_s of the loop; env_sim_s_per_wall_s =
B * simulated seconds / wall_s (every env, ended or not, costs the same);
route_sim_s_per_wall_s = sum of route end times / wall_s (useful simulated
driving). `time_split` times the separately jitted parts.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from mfjax.eval import metrics as metrics_lib
from mfjax.eval.sensing import make_route_sensor_fn
from mfjax.eval.suites import Suite
from mfjax.sensors.observe import SensorConfig
from mfjax.sim import infractions as inf_lib, outside_lanes
from mfjax.sim.config import WorldConfig, get_world_config
from mfjax.sim.env import DrivingEnv

STATUS_NAMES = {inf_lib.RUNNING: "running", inf_lib.COMPLETED: "completed", inf_lib.DEVIATED: "deviated",
                inf_lib.BLOCKED: "blocked", inf_lib.TIMED_OUT: "timed_out"}


@flax.struct.dataclass
class LoopCarry:
  """Everything the compiled loop carries; leaves have a leading [B]."""

  env_state: State  # brax State of each route (pipeline_state is the WorldState)
  agent_state: Any  # the agent's state pytree
  conditions: jax.Array  # [B] int32, weather * 6 + daylight of each route


@dataclasses.dataclass(frozen=True)
class Episode:
  """One batch entry: a suite route in one repeat at one mask ratio."""

  spec: Any  # suites.RouteSpec
  repeat: int
  mask_ratio: float


def as_world(world: WorldConfig | str) -> WorldConfig:
  return get_world_config(world) if isinstance(world, str) else world.validate()


@functools.lru_cache(maxsize=8)
def eval_env(world: WorldConfig, compute_expert: bool) -> DrivingEnv:
  """The cached evaluation env (split 'eval'); compute_expert only when an agent reads info['expert_action']."""
  return DrivingEnv(world, split="eval", compute_expert=compute_expert)


class Loop:
  """The compiled pieces of one (agent, world, chunk, recording) combination; see the module docstring."""

  def __init__(self, agent, world: WorldConfig, chunk: int, record: tuple[int, ...] = (), record_every: int = 1):
    if chunk < 1 or record_every < 1 or chunk % record_every:
      raise ValueError(f"Loop: need chunk >= 1 decisions divisible by record_every >= 1, got {chunk}, {record_every}")
    self.agent, self.world, self.chunk = agent, world, chunk
    self.record, self.record_every = tuple(record), record_every
    self.env = eval_env(world, agent.uses_expert)
    self.sensor_fn = (make_route_sensor_fn(SensorConfig(agent.model_config), world) if agent.uses_sensors else None)
    self.reset = jax.jit(self._reset)
    self.observe = jax.jit(self._observe)
    self.decide = jax.jit(agent.decide)
    self.act = jax.jit(self._act)
    self.run = jax.jit(self._run)
    self._executables: dict = {}

  def compiled(self, params, carry: LoopCarry):
    """(executable of `run` for these argument shapes, compile seconds: 0 when it was cached)."""
    leaves, tree = jax.tree.flatten((params, carry))
    key = (tree, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
    if key in self._executables:
      return self._executables[key], 0.0
    start = time.perf_counter()
    executable = self.run.lower(params, carry).compile()
    self._executables[key] = executable
    return executable, time.perf_counter() - start

  @property
  def decision_s(self) -> float:
    """Simulated seconds per decision."""
    return self.agent.decision_frames * self.world.dt

  def _reset(self, keys, towns, routes, lengths, ratios, conditions, agent_keys) -> LoopCarry:
    env_state = jax.vmap(self.env.reset_to)(keys, towns, routes, lengths)
    agent_state = jax.vmap(self.agent.init)(agent_keys, ratios)
    return LoopCarry(env_state=env_state, agent_state=agent_state, conditions=conditions)

  def _observe(self, carry: LoopCarry) -> dict:
    if self.sensor_fn is None:
      return carry.env_state.obs
    return jax.vmap(self.sensor_fn, in_axes=(0, None, 0))(carry.env_state.pipeline_state, self.env.towns, carry.conditions)

  def _act(self, params, carry: LoopCarry) -> LoopCarry:
    """`decision_frames` frames of control + env.step."""

    def frame(c: LoopCarry, _):
      action, agent_state = jax.vmap(self.agent.control, in_axes=(None, 0, 0))(params, c.agent_state, c.env_state)
      return c.replace(env_state=jax.vmap(self.env.step)(c.env_state, action), agent_state=agent_state), None

    return jax.lax.scan(frame, carry, None, length=self.agent.decision_frames)[0]

  def _decision(self, params, carry: LoopCarry):
    obs = self._observe(carry)
    agent_state, outputs = self.agent.decide(params, carry.agent_state, obs)
    recorded = None
    if self.record:
      idx = jnp.asarray(self.record)
      recorded = {"world": jax.tree.map(lambda x: x[idx], carry.env_state.pipeline_state),
                  "expert_waypoints": carry.env_state.info["expert_waypoints"][idx],
                  "outputs": jax.tree.map(lambda x: x[idx], outputs)}
    carry = self._act(params, carry.replace(agent_state=agent_state))
    return carry, recorded

  def _run(self, params, carry: LoopCarry):
    """`chunk` decisions; returns (carry, recordings [chunk / record_every, R, ...] or None)."""
    if not self.record:
      return jax.lax.scan(lambda c, _: (self._decision(params, c)[0], None), carry, None, length=self.chunk)

    def block(c, _):
      c, recs = jax.lax.scan(lambda c, _: self._decision(params, c), c, None, length=self.record_every)
      return c, jax.tree.map(lambda x: x[0], recs)

    return jax.lax.scan(block, carry, None, length=self.chunk // self.record_every)


@functools.lru_cache(maxsize=16)
def get_loop(agent, world: WorldConfig, chunk: int, record: tuple[int, ...] = (), record_every: int = 1) -> Loop:
  """The cached `Loop` (the agent's params are not part of the key)."""
  return Loop(agent, world, chunk, record, record_every)


def episodes(suite: Suite, world: WorldConfig, mask_ratios: Sequence[float], repeats: int) -> list[Episode]:
  """The batch: mask ratios x repeats x routes, in that order."""
  if repeats < 1:
    raise ValueError(f"repeats must be >= 1, got {repeats}")
  for ratio in mask_ratios:
    if not 0.0 <= float(ratio) < 1.0:
      raise ValueError(f"mask ratios must be in [0, 1), got {ratio}")
  specs = suite.routes(world)
  return [Episode(spec, e, float(ratio)) for ratio in mask_ratios for e in range(repeats) for spec in specs]


def initial_carry(loop: Loop, suite: Suite, batch: Sequence[Episode],
                  initial_state_fn: Optional[Callable[[State], State]] = None) -> LoopCarry:
  keys = jnp.stack([suite.scenario_key(ep.spec.index, ep.repeat) for ep in batch])
  agent_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
  i32 = lambda values: jnp.asarray(values, jnp.int32)  # noqa: E731
  f32 = lambda values: jnp.asarray(values, jnp.float32)  # noqa: E731
  carry = loop.reset(keys, i32([ep.spec.town for ep in batch]), i32([ep.spec.route for ep in batch]),
                     f32([ep.spec.length_m for ep in batch]), f32([ep.mask_ratio for ep in batch]),
                     i32([ep.spec.conditions for ep in batch]), agent_keys)
  if initial_state_fn is not None:  # test and scenario hook: edit each route's first state
    carry = carry.replace(env_state=jax.jit(jax.vmap(initial_state_fn))(carry.env_state))
  return carry


def route_results(suite: Suite, batch: Sequence[Episode], world_state) -> list[dict]:
  """Per-route records (module docstring) from the batched final WorldState."""
  w = jax.tree.map(np.asarray, world_state)
  inf = w.infractions
  lengths = w.route_length.astype(np.float64)
  status = inf.status.astype(int)
  counts = {
      "collisions_pedestrian": inf.collisions_pedestrian, "collisions_vehicle": inf.collisions_vehicle,
      "collisions_layout": inf.collisions_static, "red_light": inf.red_lights,
      "stop_infraction": np.zeros_like(inf.red_lights),
      "route_dev": (status == inf_lib.DEVIATED).astype(int), "vehicle_blocked": (status == inf_lib.BLOCKED).astype(int),
      "route_timeout": (status == inf_lib.TIMED_OUT).astype(int),
  }
  outside_pct = outside_lanes.outside_pct(inf.lanes.wrong_m.astype(np.float64), inf.lanes.passed_m.astype(np.float64))
  score = metrics_lib.route_score(w.progress.completion.astype(np.float64), counts, outside_pct,
                                  lengths - w.progress.progress_m)
  results = []
  for b, ep in enumerate(batch):
    rc = float(score["rc"][b])
    results.append({
        "suite": suite.tag, "index": ep.spec.index, "town": ep.spec.town, "route": ep.spec.route,
        "conditions": ep.spec.conditions, "weather": ep.spec.weather, "daylight": ep.spec.daylight,
        "mask_ratio": ep.mask_ratio, "repeat": ep.repeat, "length_m": float(lengths[b]),
        "full_length_m": ep.spec.full_length_m, "rc": rc, "penalty": float(score["penalty"][b]),
        "ds": float(score["ds"][b]), "infractions": {name: int(v[b]) for name, v in counts.items()},
        "outside_pct": float(outside_pct[b]), "outside_m": float(inf.lanes.wrong_m[b]),
        "route_passed_m": float(inf.lanes.passed_m[b]), "status": STATUS_NAMES[int(status[b])],
        "end_time_s": float(inf.end_time[b]) if status[b] != inf_lib.RUNNING else float(w.time[b]),
        "driven_km": float(inf.driven_m[b]) / 1000.0, "completed_km": rc / 100.0 * float(lengths[b]) / 1000.0,
    })
  return results


def summarise(results: Sequence[dict], mask_ratios: Sequence[float], repeats: int) -> dict:
  """`metrics.aggregate` per mask ratio, keyed by str(ratio)."""
  out = {}
  for ratio in mask_ratios:
    rows = [r for r in results if r["mask_ratio"] == float(ratio)]
    out[str(float(ratio))] = metrics_lib.aggregate(rows, repeats)
  return out


def evaluate(agent, suite: Suite, mask_ratio: float | Sequence[float] = 0.0, repeats: int = 1,
             world: WorldConfig | str = "cpu", *, params: Any = None, chunk_s: float = 10.0,
             max_time_s: Optional[float] = None, record: Sequence[int] = (), record_every: int = 5,
             initial_state_fn: Optional[Callable[[State], State]] = None, verbose: bool = False) -> dict:
  """Drives `agent` on every route of `suite` (x repeats x mask ratios) in one batch until all have ended.

  Args:
    agent: an `agents` agent; its params are `params` or else `agent.params`.
    suite: the route suite.
    mask_ratio: one ratio or a sequence of ratios in [0, 1) (sensor damage).
    repeats: evaluations per ratio (different traffic, same routes).
    world: a WorldConfig or a world preset name.
    chunk_s: simulated seconds per compiled call.
    max_time_s: stop after this much simulated time (default: the longest
      route's timeout + one chunk); routes still running then report
      status 'running'.
    record: batch indices (module docstring layout) whose frames are kept.
    record_every: keep every n-th decision of the recorded routes.
    initial_state_fn: optional State -> State applied to each route's first
      state (for scripted scenarios).
    verbose: print progress per chunk.

  Returns:
    dict(suite, world, agent, mask_ratios, repeats, routes [list of per-route
    dicts], summary {str(ratio): aggregate}, timing {...}, recordings (None
    or {"batch_index": [...], "world", "expert_waypoints", "outputs"} with a
    leading time axis, numpy)).
  """
  world = as_world(world)
  ratios = [float(mask_ratio)] if np.ndim(mask_ratio) == 0 else [float(r) for r in mask_ratio]
  params = agent.params if params is None else params
  batch = episodes(suite, world, ratios, repeats)
  getattr(agent, "check_ratios", lambda _: None)(ratios)  # e.g. 'token' damage must leave a token visible
  decision_s = agent.decision_frames * world.dt
  chunk = max(record_every, int(round(chunk_s / decision_s)) // record_every * record_every)
  record = tuple(int(i) for i in record)
  if any(not 0 <= i < len(batch) for i in record):
    raise ValueError(f"record indices {record} out of range for a batch of {len(batch)}")
  loop = get_loop(agent, world, chunk, record, record_every if record else 1)
  carry = initial_carry(loop, suite, batch, initial_state_fn)
  lengths = np.array([ep.spec.length_m for ep in batch])
  timeout = world.infractions.timeout_s_per_m * lengths.max() + world.infractions.timeout_base_s
  max_time_s = timeout + chunk * decision_s if max_time_s is None else float(max_time_s)

  compiled, compile_s = loop.compiled(params, carry)
  start, sim_s, recordings = time.perf_counter(), 0.0, []
  while sim_s < max_time_s - 1e-9:
    carry, recs = compiled(params, carry)
    sim_s += chunk * decision_s
    if recs is not None:
      recordings.append(jax.tree.map(np.asarray, recs))
    done = np.asarray(carry.env_state.done) > 0
    if verbose:
      rc = np.asarray(carry.env_state.pipeline_state.progress.completion)
      print(f"  sim {sim_s:6.0f} s  ended {int(done.sum())}/{len(done)}  mean RC {rc.mean():5.1f}%  "
            f"({time.perf_counter() - start:.0f} s)", flush=True)
    if done.all():
      break
  wall_s = time.perf_counter() - start
  results = route_results(suite, batch, carry.env_state.pipeline_state)
  route_sim_s = float(sum(r["end_time_s"] for r in results))
  timing = {"compile_s": compile_s, "wall_s": wall_s, "sim_s": sim_s, "batch": len(batch),
            "decisions": int(round(sim_s / decision_s)), "env_sim_s_per_wall_s": len(batch) * sim_s / max(wall_s, 1e-9),
            "route_sim_s_per_wall_s": route_sim_s / max(wall_s, 1e-9)}
  out = {"suite": suite.describe(world), "world": world.name, "agent": agent_description(agent),
         "mask_ratios": ratios, "repeats": repeats, "routes": results, "summary": summarise(results, ratios, repeats),
         "timing": timing, "recordings": None}
  if recordings:
    out["recordings"] = {"batch_index": list(record),
                         **jax.tree.map(lambda *xs: np.concatenate(xs, 0), *recordings)}
  return out


def agent_description(agent) -> dict:
  desc = {"name": agent.name, "type": type(agent).__name__, "decision_frames": agent.decision_frames}
  if agent.model_config is not None:
    desc["config"] = agent.model_config.name
    desc["controller"] = dataclasses.asdict(agent.controller)
    desc["damage"] = agent.damage
  return desc


def time_split(agent, suite: Suite, mask_ratio: float | Sequence[float] = 0.0, repeats: int = 1,
               world: WorldConfig | str = "cpu", *, params: Any = None, decisions: int = 20, trials: int = 3) -> dict:
  """Where a decision's time goes: sensors, model (damage + network), controller + sim, and the fused loop.

  Each part is jitted on its own over the full batch and timed over
  `decisions` calls (median of `trials`); the fused loop runs `decisions`
  decisions in one call. Returns ms per decision for the batch and the
  fused sim-s per wall-s.
  """
  world = as_world(world)
  ratios = [float(mask_ratio)] if np.ndim(mask_ratio) == 0 else [float(r) for r in mask_ratio]
  params = agent.params if params is None else params
  batch = episodes(suite, world, ratios, repeats)
  loop = get_loop(agent, world, decisions)
  carry = initial_carry(loop, suite, batch)

  def median_ms(fn) -> float:
    fn()  # compile / warm
    times = []
    for _ in range(trials):
      start = time.perf_counter()
      fn()
      times.append((time.perf_counter() - start) * 1000.0 / decisions)
    return float(np.median(times))

  obs = loop.observe(carry)
  state = {"carry": carry}

  def sensors():
    for _ in range(decisions):
      out = loop.observe(state["carry"])
    jax.block_until_ready(out)

  def model():
    for _ in range(decisions):
      out = loop.decide(params, state["carry"].agent_state, obs)
    jax.block_until_ready(out)

  def control_sim():
    c = state["carry"]
    for _ in range(decisions):
      c = loop.act(params, c)
    jax.block_until_ready(c)

  def fused():
    jax.block_until_ready(loop.run(params, state["carry"]))

  parts = {"sensors_ms": median_ms(sensors) if agent.uses_sensors else 0.0, "model_ms": median_ms(model),
           "control_sim_ms": median_ms(control_sim), "fused_ms": median_ms(fused)}  # fused: `decisions` per call
  total = parts["sensors_ms"] + parts["model_ms"] + parts["control_sim_ms"]
  decision_s = agent.decision_frames * world.dt
  return {
      "batch": len(batch), "decisions": decisions, "trials": trials, "decision_s": decision_s, **parts,
      "parts_sum_ms": total,
      "fraction": {k: parts[k] / max(total, 1e-9) for k in ("sensors_ms", "model_ms", "control_sim_ms")},
      "env_sim_s_per_wall_s": len(batch) * decision_s / (parts["fused_ms"] / 1000.0),
      "per_route_ms": parts["fused_ms"] / len(batch),
  }


def worst_case_wall_s(suite: Suite, world: WorldConfig | str, num_ratios: int, repeats: int, per_route_decision_ms: float,
                      decision_s: float = 0.1) -> float:
  """Wall seconds if every route times out: batch * timeout / decision_s * per-route ms."""
  world = as_world(world)
  specs = suite.routes(world)
  timeout = world.infractions.timeout_s_per_m * max(s.length_m for s in specs) + world.infractions.timeout_base_s
  return num_ratios * repeats * len(specs) * math.ceil(timeout / decision_s) * per_route_decision_ms / 1000.0
