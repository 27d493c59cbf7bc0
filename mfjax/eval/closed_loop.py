"""Closed-loop evaluation: every route, repeat and mask ratio of a suite in one compiled, batched loop.

    from mfjax.eval import ExpertAgent, evaluate, get_suite, model_agent
    result = evaluate(ExpertAgent(), get_suite("smoke"), mask_ratio=0.0, repeats=1, world="tiny")
    result["summary"]["0.0"]["ds"], result["routes"][0]["status"]

Episodes: mask ratios x repeats x routes, flattened in that order (the
episode index). Episode e is reset with `DrivingEnv.reset_to(
suite.scenario_key(route, repeat), town, route, route_length_m=spec.length_m)`
and `agent.init(fold_in(key, 1), ratio)`, so every mask ratio sees the same
traffic; it renders under its route's weather preset. Everything an episode's
reset reads is one row of `EpisodeInputs`, so its randomness depends on the
episode alone, never on where or when it runs.

The slot pool. A fixed batch of B slots (`slots`, default min(episodes, 48))
runs a compiled chunk of decisions; between chunks the host harvests every
slot whose episode has ended (or reached `max_time_s`) and refills it with
the next pending episode: `Loop.refill` resets all B slots from their
`EpisodeInputs` and keeps the fresh state only where the mask is set. Shapes
do not change while episodes are pending, so the run compiles `run` once and
`refill` once. Once none is pending and at most half the slots are live
(pools of `compact_min_slots` or more), the live slots are gathered into a
batch half as wide, which costs one more compile of `run` and halves the
network's work from there on; it repeats down to the recorded slots. Ended routes
keep stepping until harvested with their progress, infractions and end time
frozen by the sim (`infractions.update_infractions`, `world.step` only update
while the status is RUNNING), so a result read at harvest equals the result
at the end, and per-episode results do not depend on B or on the order.
`slots=None` is the fixed batch without refills (B = every episode; the run
lasts as long as the longest episode). The queue runs recorded episodes
first (they take slots 0..R-1, which the compiled chunk records), then the
others in episode order.

The env is `DrivingEnv(world, split='eval')`. Its own observation is the
cheap default (speed, target point, command). The camera and LiDAR are
rendered by the loop (`sensing.make_route_sensor_fn`) only on decision
frames, because the network acts on every 2nd frame (action repeat 2);
rendering inside env.step would cost twice as much.

One decision = sensors (if the agent uses them), one batched `agent.act`
(`mfjax.agents.core`'s interface), then `agent.decision_frames` frames of
`env.step` (vmapped) with its actions. The body is a `lax.scan` over `chunk` decisions, jitted once per
(agent, world, chunk, recorded slots) with mfjax's compile options
(`mfjax.compile_options`) and cached. Every route ends by its
timeout (0.8 s/m * counted length + 5 s), so the loop terminates.

Per route (`routes` in the result, in episode order), with the leaderboard
record names: rc, penalty, ds (`metrics.route_score`, with RC snapped to 100
within 10 m of the counted end), infractions {collisions_pedestrian,
collisions_vehicle, collisions_layout, red_light, stop_infraction (always 0:
the world has no stop signs), route_dev, vehicle_blocked, route_timeout},
outside_pct (% of the route passed outside the driving lanes or in a wrong
lane, the leaderboard's `OutsideRouteLanesTest` percentage), outside_m and
route_passed_m (its two metre counts), status (completed / deviated /
blocked / timed_out, or running if the episode was cut at `max_time_s`),
end_time_s, driven_km (odometer) and completed_km (RC / 100 * counted
length). Per mask ratio (`summary[str(ratio)]`): `metrics.aggregate` over
the repeats. Timing (`timing`): compile_s; wall_s of the loop; slots (B),
widths (B and each compacted width), episodes, chunks, refills; slot_sim_s =
the sum over chunks of the batch width x simulated seconds;
env_sim_s_per_wall_s = slot_sim_s / wall_s (every slot, live or not, costs
the same network time); route_sim_s_per_wall_s = sum of episode end times /
wall_s (useful simulated driving); dead_fraction = 1 - route-s / slot-s, the share of the network's
work spent on slots whose episode had ended (or that were empty);
chunk_wall_s, the wall seconds of each chunk. `Loop.observe`, `.act` and
`.step` are the parts of a decision jitted on their own
(`experiments/bench_closed_loop.py --split` times them).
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

from mfjax import compile_options
from mfjax.eval import metrics as metrics_lib
from mfjax.eval.sensing import make_route_sensor_fn
from mfjax.eval.suites import Suite
from mfjax.sensors.observe import SensorConfig
from mfjax.sim import infractions as inf_lib, outside_lanes
from mfjax.configs.world import WorldConfig, get_world_config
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
  """One episode: a suite route in one repeat at one mask ratio (add per-episode fields here and in `inputs`)."""

  spec: Any  # suites.RouteSpec
  repeat: int
  mask_ratio: float


@flax.struct.dataclass
class EpisodeInputs:
  """Everything a slot's reset reads, one row per episode (leaves [N] or [N, 2] for the keys)."""

  key: jax.Array  # [N, 2] uint32, suite.scenario_key(route, repeat): the env's reset key
  agent_key: jax.Array  # [N, 2] uint32, fold_in(key, 1): the agent's init key (sensor damage)
  town: jax.Array  # [N] int32
  route: jax.Array  # [N] int32
  length_m: jax.Array  # [N] float32, the counted route length
  mask_ratio: jax.Array  # [N] float32
  conditions: jax.Array  # [N] int32, weather * 6 + daylight

  def take(self, rows) -> "EpisodeInputs":
    """The rows `rows` ([B] int), as numpy."""
    return jax.tree.map(lambda x: np.asarray(x)[np.asarray(rows)], self)


@jax.jit
def _agent_keys(keys: jax.Array) -> jax.Array:
  return jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)


@jax.jit
def _take_slots(carry, keep: jax.Array):
  """The carry's slots `keep` ([B'] int) in that order: one compiled gather (indexing eagerly compiles one per leaf)."""
  return jax.tree.map(lambda x: x[keep], carry)


def inputs(suite: Suite, batch: Sequence[Episode]) -> EpisodeInputs:
  """The `EpisodeInputs` of `batch` (numpy leaves)."""
  keys = np.stack([np.asarray(suite.scenario_key(ep.spec.index, ep.repeat)) for ep in batch])
  agent_keys = np.asarray(_agent_keys(jnp.asarray(keys)))
  return EpisodeInputs(
      key=keys, agent_key=agent_keys, town=np.asarray([ep.spec.town for ep in batch], np.int32),
      route=np.asarray([ep.spec.route for ep in batch], np.int32),
      length_m=np.asarray([ep.spec.length_m for ep in batch], np.float32),
      mask_ratio=np.asarray([ep.mask_ratio for ep in batch], np.float32),
      conditions=np.asarray([ep.spec.conditions for ep in batch], np.int32))


def as_world(world: WorldConfig | str) -> WorldConfig:
  return get_world_config(world) if isinstance(world, str) else world.validate()


@functools.lru_cache(maxsize=8)
def eval_env(world: WorldConfig, compute_expert: bool) -> DrivingEnv:
  """The cached evaluation env (split 'eval'); compute_expert only when an agent reads info['expert_action']."""
  return DrivingEnv(world, split="eval", compute_expert=compute_expert)


class Loop:
  """The compiled pieces of one (agent, world, chunk, recorded slots) combination; see the module docstring.

  `record` are slot indices (the leading axis of the carry) whose frames
  `run` returns every `record_every` decisions.
  """

  def __init__(self, agent, world: WorldConfig, chunk: int, record: tuple[int, ...] = (), record_every: int = 1):
    if chunk < 1 or record_every < 1 or chunk % record_every:
      raise ValueError(f"Loop: need chunk >= 1 decisions divisible by record_every >= 1, got {chunk}, {record_every}")
    self.agent, self.world, self.chunk = agent, world, chunk
    self.record, self.record_every = tuple(record), record_every
    self.env = eval_env(world, agent.uses_expert)
    self.sensor_fn = (make_route_sensor_fn(SensorConfig(agent.model_config), world) if agent.uses_sensors else None)
    self.reset = compile_options.jit(self._reset)
    self.refill = compile_options.jit(self._refill, static_argnames="initial_state_fn")
    self.observe = compile_options.jit(self._observe)
    self.act = compile_options.jit(self._act)
    self.step = compile_options.jit(self._step)
    self.run = compile_options.jit(self._run)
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

  def _reset(self, inputs: EpisodeInputs) -> LoopCarry:
    """Fresh slots from their `EpisodeInputs` rows (leaves [B, ...])."""
    env_state = jax.vmap(self.env.reset_to)(inputs.key, inputs.town, inputs.route, inputs.length_m)
    agent_state = jax.vmap(self.agent.init)(inputs.agent_key, inputs.mask_ratio)
    return LoopCarry(env_state=env_state, agent_state=agent_state, conditions=inputs.conditions)

  def _refill(self, carry: LoopCarry, inputs: EpisodeInputs, fill: jax.Array, initial_state_fn=None) -> LoopCarry:
    """carry with the slots where fill ([B] bool) is set replaced by fresh resets from `inputs`."""
    fresh = self._reset(inputs)
    if initial_state_fn is not None:
      fresh = fresh.replace(env_state=jax.vmap(initial_state_fn)(fresh.env_state))

    def pick(new, old):
      return jnp.where(fill.reshape(fill.shape + (1,) * (new.ndim - 1)), new, old)

    return jax.tree.map(pick, fresh, carry)

  def _observe(self, carry: LoopCarry) -> dict:
    if self.sensor_fn is None:
      return carry.env_state.obs
    return jax.vmap(self.sensor_fn, in_axes=(0, None, 0))(carry.env_state.pipeline_state, self.env.towns, carry.conditions)

  def _act(self, params, carry: LoopCarry, obs: dict):
    """One batched `agent.act`: (actions [B, 3], carry with the new agent state, aux)."""
    action, agent_state, aux = self.agent.act(params, carry.env_state, obs, carry.agent_state, None)
    return action, carry.replace(agent_state=agent_state), aux

  def _step(self, carry: LoopCarry, action: jax.Array) -> LoopCarry:
    """`decision_frames` frames of env.step with the held actions [B, 3]."""

    def frame(env_state, _):
      return jax.vmap(self.env.step)(env_state, action), None

    return carry.replace(env_state=jax.lax.scan(frame, carry.env_state, None, length=self.agent.decision_frames)[0])

  def _decision(self, params, carry: LoopCarry):
    obs = self._observe(carry)
    recorded = None
    if self.record:
      idx = jnp.asarray(self.record)
      recorded = {"world": jax.tree.map(lambda x: x[idx], carry.env_state.pipeline_state),
                  "expert_waypoints": carry.env_state.info["expert_waypoints"][idx]}
    action, carry, aux = self._act(params, carry, obs)
    if self.record:
      recorded["outputs"] = jax.tree.map(lambda x: x[idx], aux)
    return self._step(carry, action), recorded

  def _run(self, params, carry: LoopCarry):
    """`chunk` decisions; returns (carry, recordings [chunk / record_every, R, ...] or None)."""
    if not self.record:
      return jax.lax.scan(lambda c, _: (self._decision(params, c)[0], None), carry, None, length=self.chunk)

    def block(c, _):
      c, recs = jax.lax.scan(lambda c, _: self._decision(params, c), c, None, length=self.record_every)
      return c, jax.tree.map(lambda x: x[0], recs)

    return jax.lax.scan(block, carry, None, length=self.chunk // self.record_every)


def get_loop(agent, world: WorldConfig, chunk: int, record: tuple[int, ...] = (), record_every: int = 1) -> Loop:
  """The cached `Loop` (the agent's params are not part of the key; the compile options in force are)."""
  return _cached_loop(agent, world, chunk, tuple(record), record_every, compile_options.key())


@functools.lru_cache(maxsize=16)
def _cached_loop(agent, world: WorldConfig, chunk: int, record: tuple[int, ...], record_every: int,
                 options: tuple) -> Loop:
  del options  # a key only: Loop reads the options in force when it builds its programs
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
  """The carry of `batch` in slots 0..len(batch)-1 (initial_state_fn: State -> State, applied to each)."""
  rows = inputs(suite, batch)
  carry = loop.reset(rows)
  if initial_state_fn is not None:  # test and scenario hook: edit each route's first state
    carry = loop.refill(carry, rows, np.ones(len(batch), bool), initial_state_fn=initial_state_fn)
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


DEFAULT_SLOTS = 48
# Once no episode is pending and at most half the slots are live, the live slots are gathered into a
# batch half as wide (one more compile of `run` per width), down to the recorded slots; pools narrower
# than this are left alone (a compile costs more than their dead slots).
COMPACT_MIN_SLOTS = 8


def resolve_slots(slots: Optional[int], num_episodes: int, num_recorded: int = 0) -> int:
  """B for `slots`: None means one slot per episode; an int is capped at the episode count."""
  if slots is None:
    return num_episodes
  if int(slots) < 1:
    raise ValueError(f"slots must be >= 1 (or None for one slot per episode), got {slots}")
  if num_recorded > int(slots):
    raise ValueError(f"{num_recorded} recorded episodes need at least as many slots, got slots={slots}")
  return min(int(slots), num_episodes)


def evaluate(agent, suite: Suite, mask_ratio: float | Sequence[float] = 0.0, repeats: int = 1,
             world: WorldConfig | str = "cpu", *, params: Any = None, slots: Optional[int] = DEFAULT_SLOTS,
             chunk_s: float = 5.0, max_time_s: Optional[float] = None, record: Sequence[int] = (),
             record_every: int = 5, initial_state_fn: Optional[Callable[[State], State]] = None,
             compact_min_slots: int = COMPACT_MIN_SLOTS, verbose: bool = False) -> dict:
  """Drives `agent` on every episode of `suite` (routes x repeats x mask ratios) in a pool of slots.

  Args:
    agent: an `agents` agent; its params are `params` or else `agent.params`.
    suite: the route suite.
    mask_ratio: one ratio or a sequence of ratios in [0, 1) (sensor damage).
    repeats: evaluations per ratio (different traffic, same routes).
    world: a WorldConfig or a world preset name.
    slots: B, the compiled batch (capped at the episode count); ended
      episodes are replaced by pending ones between chunks. None: one slot
      per episode and no refills (the whole batch runs until its last
      episode ends).
    chunk_s: simulated seconds per compiled call (rounded to whole decisions,
      a multiple of record_every when recording).
    max_time_s: each episode stops after this much simulated time (default:
      its own timeout + one chunk, which it never reaches); episodes cut
      there report status 'running'.
    record: episode indices (module docstring order) whose frames are kept.
    record_every: keep every n-th decision of the recorded episodes.
    initial_state_fn: optional State -> State applied to each episode's
      first state (for scripted scenarios); hashable, it is a jit static.
    compact_min_slots: with a pool of at least this many slots, once no
      episode is pending and at most half the slots are live, the live
      slots are gathered into a batch half as wide (never below the
      recorded slots), so ended routes stop costing network time.
    verbose: print progress per chunk.

  Returns:
    dict(suite, world, agent, mask_ratios, repeats, routes [per-episode
    dicts, episode order], summary {str(ratio): aggregate}, timing {...},
    recordings (None or {"batch_index": record, "world", "expert_waypoints",
    "outputs"}, leaves [T, R, ...] numpy with R in the order of `record`;
    an episode that ended before the longest recorded one repeats its
    last kept frame)).
  """
  world = as_world(world)
  ratios = [float(mask_ratio)] if np.ndim(mask_ratio) == 0 else [float(r) for r in mask_ratio]
  params = agent.params if params is None else params
  batch = episodes(suite, world, ratios, repeats)
  getattr(agent, "check_ratios", lambda _: None)(ratios)  # e.g. 'token' damage must leave a token visible
  num = len(batch)
  decision_s = agent.decision_frames * world.dt
  chunk = max(record_every, int(round(chunk_s / decision_s)) // record_every * record_every)
  chunk_sim_s = chunk * decision_s
  record = tuple(int(i) for i in record)
  if any(not 0 <= i < num for i in record) or len(set(record)) != len(record):
    raise ValueError(f"record indices {record} must be distinct episode indices in [0, {num})")
  pool = slots is not None
  width = resolve_slots(slots, num, len(record))
  # Slot assignment: without refills episode e sits in slot e; with them the recorded episodes take slots 0..R-1.
  queue = list(range(num)) if not pool else list(record) + [e for e in range(num) if e not in set(record)]
  record_slots = record if not pool else tuple(range(len(record)))
  loop = get_loop(agent, world, chunk, record_slots, record_every if record else 1)
  rows = inputs(suite, batch)
  timeouts = np.array([world.infractions.timeout_s_per_m * ep.spec.length_m + world.infractions.timeout_base_s
                       for ep in batch])
  limit = timeouts + chunk_sim_s if max_time_s is None else np.full(num, float(max_time_s))

  occupant = np.array(queue[:width])  # [B] episode in each slot, -1 = empty
  queue = queue[width:]
  slot_rows = rows.take(occupant)
  carry = loop.reset(slot_rows)
  if initial_state_fn is not None:
    carry = loop.refill(carry, slot_rows, np.ones(width, bool), initial_state_fn=initial_state_fn)
  compiled, compile_s = loop.compiled(params, carry)
  elapsed = np.zeros(width)  # simulated s of each slot's episode
  results: list[Optional[dict]] = [None] * num
  frames: dict[int, list] = {e: [] for e in record}
  chunk_wall, refills, sim_s, slot_sim_s, widths = [], 0, 0.0, 0.0, [width]
  start = time.perf_counter()
  while (occupant >= 0).any():
    tick = time.perf_counter()
    carry, recs = compiled(params, carry)
    done = np.asarray(carry.env_state.done) > 0
    chunk_wall.append(time.perf_counter() - tick)
    sim_s += chunk_sim_s
    slot_sim_s += len(occupant) * chunk_sim_s
    elapsed += chunk_sim_s
    if recs is not None:
      recs = jax.tree.map(np.asarray, recs)
      for j, slot in enumerate(record_slots):
        if occupant[slot] in frames:
          frames[int(occupant[slot])].append(jax.tree.map(lambda x: x[:, j], recs))
    live = occupant >= 0
    ended = live & (done | (elapsed >= limit[np.maximum(occupant, 0)] - 1e-9))
    if ended.any():
      where = np.flatnonzero(ended)
      harvested = jax.tree.map(lambda x: np.asarray(x)[where], carry.env_state.pipeline_state)
      for row, slot in zip(route_results(suite, [batch[occupant[s]] for s in where], harvested), where):
        results[occupant[slot]] = row
      fill = np.zeros(width, bool)
      for slot in where:
        if queue:
          occupant[slot], fill[slot], elapsed[slot] = queue.pop(0), True, 0.0
        else:
          occupant[slot] = -1
      if fill.any():
        slot_rows = rows.take(np.maximum(occupant, 0))
        carry = loop.refill(carry, slot_rows, fill, initial_state_fn=initial_state_fn)
        refills += int(fill.sum())
    live = occupant >= 0
    half = len(occupant) // 2
    if pool and not queue and live.any() and len(occupant) >= compact_min_slots and live.sum() <= half \
        and half >= len(record_slots):
      # Live slots in ascending order: a recorded episode (slots 0..R-1) moves to a lower slot, still < R.
      keep = np.concatenate([np.flatnonzero(live), np.flatnonzero(~live)])[:half]
      carry = _take_slots(carry, keep)
      occupant, elapsed = occupant[keep], elapsed[keep]
      compiled, seconds = loop.compiled(params, carry)
      compile_s += seconds
      widths.append(half)
    if verbose:
      finished = [r for r in results if r is not None]
      rc = np.mean([r["rc"] for r in finished]) if finished else float("nan")
      print(f"  sim {sim_s:6.0f} s  ended {len(finished)}/{num}  live slots {int((occupant >= 0).sum())}/{len(occupant)}  "
            f"pending {len(queue)}  mean RC of ended {rc:5.1f}%  ({time.perf_counter() - start:.0f} s)", flush=True)
  wall_s = time.perf_counter() - start
  route_sim_s = float(sum(r["end_time_s"] for r in results))
  timing = {"compile_s": compile_s, "wall_s": wall_s, "sim_s": sim_s, "batch": width, "slots": width,
            "widths": widths, "slot_sim_s": slot_sim_s,
            "episodes": num, "refill": pool, "refills": refills, "chunks": len(chunk_wall), "chunk_s": chunk_sim_s,
            "decisions": int(round(sim_s / decision_s)), "env_sim_s_per_wall_s": slot_sim_s / max(wall_s, 1e-9),
            "route_sim_s_per_wall_s": route_sim_s / max(wall_s, 1e-9),
            "dead_fraction": 1.0 - route_sim_s / max(slot_sim_s, 1e-9), "chunk_wall_s": chunk_wall}
  out = {"suite": suite.describe(world), "world": world.name, "agent": agent_description(agent),
         "mask_ratios": ratios, "repeats": repeats, "routes": results, "summary": summarise(results, ratios, repeats),
         "timing": timing, "recordings": None}
  if record and any(frames.values()):
    per_episode = [jax.tree.map(lambda *xs: np.concatenate(xs, 0), *frames[e]) for e in record]
    length = max(jax.tree.leaves(p)[0].shape[0] for p in per_episode)
    padded = [jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], length - x.shape[0], 0)], 0), p)
              for p in per_episode]
    out["recordings"] = {"batch_index": list(record), **jax.tree.map(lambda *xs: np.stack(xs, 1), *padded)}
  return out


def agent_description(agent) -> dict:
  desc = {"name": agent.name, "type": type(agent).__name__, "decision_frames": agent.decision_frames}
  if agent.model_config is not None:
    desc["config"] = agent.model_config.name
    desc["controller"] = dataclasses.asdict(agent.controller)
    desc["damage"] = agent.damage
  return desc


def worst_case_wall_s(suite: Suite, world: WorldConfig | str, num_ratios: int, repeats: int, per_route_decision_ms: float,
                      decision_s: float = 0.1) -> float:
  """Wall seconds if every route times out: batch * timeout / decision_s * per-route ms."""
  world = as_world(world)
  specs = suite.routes(world)
  timeout = world.infractions.timeout_s_per_m * max(s.length_m for s in specs) + world.infractions.timeout_base_s
  return num_ratios * repeats * len(specs) * math.ceil(timeout / decision_s) * per_route_decision_ms / 1000.0
