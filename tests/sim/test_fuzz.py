"""Env fuzz: random actions with NaN / +-inf / out-of-range values over every world preset and town.

For each preset (`tiny`, `cpu`, `paper`) one jitted lax.scan drives a vmapped
batch of envs (env b in town b mod num_towns, so every town of the preset is
driven, a random route each) with random actions: a sweeping steer (even envs)
or about straight ahead (odd envs), random throttle and brake, and each
component replaced, with probability 0.1, by NaN, +inf, -inf, +-1e30 or +-3. Steps per preset (BATCH x STEPS):

  tiny   224 x 300 = 67 200
  cpu    128 x 250 = 32 000
  paper   48 x 200 =  9 600   (fewer: its 64 cars and 32 pedestrians per env cost the most)
  total            = 108 800 env-steps.

Checked on every step of every env:
  * every floating leaf of the brax State (world, obs, metrics, info) is finite;
  * the ego (rear axle and the 4 corners of its box) stays inside its town's bounds;
  * the infraction counters never decrease, and each equals the sum of the per-step
    metric events;
  * collisions (pedestrian, vehicle, layout) equal an independent recount: the
    per-step contacts (the ego box against every vehicle and pedestrian box after
    the step, and whether a static obstacle stopped the ego) fed to the plain-Python
    CollisionTest port of test_collisions.py, gated by the route still running;
  * red lights equal a recount of `infractions.red_lights_crossed` (the per-step
    crossing signal) under the "last registered light is not counted again" rule;
  * the route status is one of RUNNING..TIMED_OUT, leaves RUNNING at most once and
    then never changes, `done` and `end_time` agree with it, and exactly one end
    event (completed / route_deviation / blocked / timeout) fires on that step.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_collisions import ReferenceCollisionTest

from mfjax.sim import DrivingEnv, collisions, dynamics, geometry, infractions as inf_lib

RUNS = {"tiny": (224, 300), "cpu": (128, 250), "paper": (48, 200)}  # preset: (BATCH, STEPS)
FUZZ = np.array([np.nan, np.inf, -np.inf, 1e30, -1e30, 3.0, -3.0], np.float32)
COUNTERS = ("collisions_pedestrian", "collisions_vehicle", "collisions_static", "red_lights")
EVENTS = ("collision_pedestrian", "collision_vehicle", "collision_static", "red_light")
ENDS = {inf_lib.COMPLETED: "completed", inf_lib.DEVIATED: "route_deviation", inf_lib.BLOCKED: "blocked",
        inf_lib.TIMED_OUT: "timeout"}


class Recount(ReferenceCollisionTest):
  """The CollisionTest port with this world's actor ids (N vehicles, then the pedestrians) and float32 time."""

  def __init__(self, num_vehicles):
    super().__init__()
    self.num_vehicles = num_vehicles

  def update(self, location, time):
    # time - collision_time in float32, as the jitted rule computes it (exact at the 5 s boundary).
    self.registered = [site for site in self.registered if np.linalg.norm(np.subtract(location, site)) <= 5.0]
    if self.last_id is not None and np.float32(time) - np.float32(self.collision_time) > 5.0:
      self.last_id = None

  def tick(self, time, location, vehicles, pedestrians, layout):
    for j in np.flatnonzero(pedestrians):
      self.event("pedestrian", self.num_vehicles + int(j), location, time)
    for i in np.flatnonzero(vehicles):
      self.event("vehicle", int(i), location, time)
    if layout:
      self.event("layout", "layout", location, time)
    self.update(location, time)


def _fuzz_actions(rng, t, phase):
  """[B, 3] random actions, each component replaced by a FUZZ value with probability 0.1."""
  k1, k2, k3, k4, k5 = jax.random.split(rng, 5)
  batch = phase.shape[0]
  # Odd envs steer about straight ahead (down the start lane, across a junction's stop line, into a wall),
  # even ones sweep (off the road, into walls and traffic).
  sweep = (jnp.arange(batch) % 2 == 0).astype(jnp.float32)
  steer = sweep * jnp.sin(0.05 * t + phase) + (0.3 * sweep + 0.02) * jax.random.normal(k1, (batch,))
  throttle = jax.random.uniform(k2, (batch,), maxval=1.2)
  brake = (jax.random.uniform(k3, (batch,)) < 0.1).astype(jnp.float32)
  action = jnp.stack([steer, throttle, brake], -1)
  fuzz = jnp.asarray(FUZZ)[jax.random.randint(k4, (batch, 3), 0, FUZZ.shape[0])]
  return jnp.where(jax.random.uniform(k5, (batch, 3)) < 0.1, fuzz, action)


def _all_finite(tree):
  leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
  return jnp.all(jnp.stack(leaves))


def _rollout(env, batch, steps, jit):
  """rollout(rng) -> (final State, per-step records [T, B, ...]), jitted by `jit` (one `lax.scan` of `steps` steps)."""
  config, towns = env.config, env.towns
  half = dynamics.ego_half_extent(config)
  corners = jnp.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], jnp.float32) * half[None]

  def record(before, action, state):
    """What the recount needs from one env's step (before -> state under action)."""
    k = before.town
    moved = dynamics.step_ego(before.ego, action, config)
    blocked = collisions.static_overlaps(towns, k, moved.box_center(config), moved.yaw, half)
    w = state.pipeline_state
    ego = w.ego
    center = ego.box_center(config)
    hit_vehicle = geometry.boxes_overlap(center, ego.yaw, half, w.vehicles.position, w.vehicles.yaw,
                                         w.vehicles.half_extent) & w.vehicles.valid
    ped_half = jnp.full(w.pedestrians.position.shape, 0.5 * config.traffic.pedestrian_size_m)
    hit_pedestrian = geometry.boxes_overlap(center, ego.yaw, half, w.pedestrians.position, w.pedestrians.yaw,
                                            ped_half) & w.pedestrians.valid
    crossed = inf_lib.red_lights_crossed(towns, k, before.clock + config.dt, center, ego.yaw, config)
    box = center[None] + corners @ geometry.rotation(ego.yaw).T  # [4, 2]
    lo, hi = towns.bounds[k, :2], towns.bounds[k, 2:]
    on_map = jnp.all((box >= lo[None]) & (box <= hi[None])) & jnp.all((ego.position >= lo) & (ego.position <= hi))
    inf = w.infractions
    return {
        "finite": _all_finite(state), "on_map": on_map, "time": w.time, "center": center,
        "running": before.infractions.status == inf_lib.RUNNING, "blocked": blocked, "hit_vehicle": hit_vehicle,
        "hit_pedestrian": hit_pedestrian, "crossed": crossed,
        "counters": jnp.stack([getattr(inf, name) for name in COUNTERS]),
        "events": jnp.stack([state.metrics[name] for name in EVENTS]),
        "ends": jnp.stack([state.metrics[ENDS[code]] for code in sorted(ENDS)]),
        "monotone": jnp.stack([inf.driven_m, inf.lanes.passed_m, inf.lanes.wrong_m, inf.in_route.off_route_m,
                               w.progress.progress_m, w.progress.completion]),
        "status": inf.status, "done": state.done, "end_time": inf.end_time,
    }

  @jit
  def rollout(rng):
    town = jnp.arange(batch, dtype=jnp.int32) % config.num_towns
    state = jax.vmap(env.reset_to)(jax.random.split(rng, batch), town)
    phase = jax.random.uniform(jax.random.fold_in(rng, 7), (batch,), maxval=6.28)

    def body(state, t):
      action = _fuzz_actions(jax.random.fold_in(rng, t), t.astype(jnp.float32), phase)
      new = jax.vmap(env.step)(state, action)
      return new, jax.vmap(record)(state.pipeline_state, action, new)

    return jax.lax.scan(body, state, jnp.arange(steps))

  return rollout


def _recount_collisions(rec, num_vehicles):
  """[B, 3] (pedestrian, vehicle, layout) registered by the Python CollisionTest port."""
  steps, batch = rec["time"].shape
  out = np.zeros((batch, 3), np.int64)
  for b in range(batch):
    ref = Recount(num_vehicles)
    for t in range(steps):
      run = rec["running"][t, b]
      ref.tick(rec["time"][t, b], rec["center"][t, b], rec["hit_vehicle"][t, b] & run,
               rec["hit_pedestrian"][t, b] & run, rec["blocked"][t, b] & run)
    out[b] = [ref.counts["pedestrian"], ref.counts["vehicle"], ref.counts["layout"]]
  return out


def _recount_red_lights(rec):
  """[B] red lights registered: crossings (route running) of a light other than the last registered one."""
  crossed = rec["crossed"] & rec["running"][..., None]  # [T, B, G]
  steps, batch, _ = crossed.shape
  out = np.zeros(batch, np.int64)
  for b in range(batch):
    last = -1
    for t in np.flatnonzero(crossed[:, b].any(-1)):
      new = np.flatnonzero(crossed[t, b] & (np.arange(crossed.shape[-1]) != last))
      if new.size:
        out[b] += new.size
        last = int(new[-1])
  return out


@pytest.mark.slow(seconds=60)
@pytest.mark.parametrize("preset", list(RUNS))
def test_fuzzed_rollouts_stay_finite_on_the_map_and_count_infractions_exactly(preset, long_run_jit):
  batch, steps = RUNS[preset]
  env = DrivingEnv(preset, split="all", compute_expert=False)
  # 200-300 steps in one scan: at -O1 (`long_run_jit`) the cpu rollout compiled in 7.8 s and ran in 6.8 s, against
  # 4.4 + 14.8 s at the suite's -O0 (BUILD_NOTES "Test suite speed").
  final, rec = jax.tree.map(np.asarray, _rollout(env, batch, steps, long_run_jit)(jax.random.PRNGKey(14)))
  assert np.all(np.bincount(np.arange(batch) % env.config.num_towns) > 0)  # every town driven

  # No non-finite leaf on any step, the ego always inside its town.
  assert rec["finite"].all(), f"non-finite state at (step, env) {np.argwhere(~rec['finite'])[:5].tolist()}"
  assert rec["on_map"].all(), f"ego off the map at (step, env) {np.argwhere(~rec['on_map'])[:5].tolist()}"

  # Counters never decrease and equal the summed per-step events; odometer, route metres, completion too.
  counters = rec["counters"]  # [T, B, 4]
  assert np.all(np.diff(counters, axis=0) >= 0) and np.all(counters[0] >= 0)
  np.testing.assert_array_equal(counters[-1], rec["events"].sum(0).astype(np.int64))
  assert np.all(np.diff(rec["monotone"], axis=0) >= 0)
  assert np.all(rec["events"] <= 1) and np.all(rec["events"][..., :3].sum(-1) <= 1)  # one collision per step at most

  # Independent recounts.
  collided = _recount_collisions(rec, env.config.traffic.num_vehicles)
  np.testing.assert_array_equal(counters[-1, :, :3], collided)
  np.testing.assert_array_equal(counters[-1, :, 3], _recount_red_lights(rec))
  final_inf = final.pipeline_state.infractions
  np.testing.assert_array_equal(np.stack([getattr(final_inf, name) for name in COUNTERS], -1), counters[-1])

  # Route status: a valid code, leaves RUNNING at most once, then fixed; done, end_time and end events agree.
  status = rec["status"]  # [T, B]
  assert np.all((status >= inf_lib.RUNNING) & (status <= inf_lib.TIMED_OUT))
  previous = np.concatenate([np.zeros((1, batch), status.dtype), status[:-1]])
  changed = status != previous
  assert np.all(previous[changed] == inf_lib.RUNNING) and np.all(changed.sum(0) <= 1)
  np.testing.assert_array_equal(rec["done"], (status != inf_lib.RUNNING).astype(np.float32))
  np.testing.assert_array_equal(rec["end_time"] > 0, status != inf_lib.RUNNING)
  ends = rec["ends"]  # [T, B, 4], ENDS in code order
  np.testing.assert_array_equal(ends.sum(-1), changed.astype(np.float32))
  step, env_index = np.nonzero(changed)
  np.testing.assert_array_equal(ends[step, env_index].argmax(-1) + 1, status[step, env_index])
  np.testing.assert_allclose(rec["end_time"][step, env_index], rec["time"][step, env_index])

  # The fuzz did exercise the rules: contacts happened, and routes ended (deviated) except in the paper towns,
  # whose routes random driving does not leave by 30 m within its 10 s.
  totals = counters[-1].sum(0)
  print(f"{preset}: {batch} x {steps} steps, collisions ped/veh/layout {totals[:3].tolist()}, red lights {totals[3]}, "
        f"ended {np.mean(status[-1] != 0):.2f}, statuses {np.bincount(status[-1], minlength=5).tolist()}")
  assert totals[:3].sum() > 0 and (preset == "paper" or np.mean(status[-1] != inf_lib.RUNNING) > 0)
