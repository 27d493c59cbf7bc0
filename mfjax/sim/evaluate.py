"""Expert evaluation on the long routes of the held-out towns (LongSet6-style).

    python -m mfjax.sim.evaluate --preset paper --routes 6

runs the expert on the `routes` longest routes of every evaluation town, all
routes in parallel (vmap) inside jitted `lax.scan` chunks, with the preset's
full (dense) traffic, until every route has ended. Per route it reports the
route completion RC (%), the infraction counts (detected as the leaderboard
1.0 criteria do, `infractions.py`), the percentage of the route passed
outside the driving lanes or in a wrong lane and how the route ended, plus
the driving score
DS = RC * penalty with the leaderboard 1.0 penalties (REFERENCE.md):
pedestrian 0.5, vehicle 0.6, static 0.65, red light 0.7 per event, times
(1 - outside%/100).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.sim.config import get_world_config
from mfjax.sim import outside_lanes
from mfjax.sim.env import DrivingEnv

STATUS_NAMES = {0: "running", 1: "completed", 2: "deviated", 3: "blocked", 4: "timed_out"}


def driving_score(result: dict) -> float:
  penalty = (0.5 ** result["collisions_pedestrian"] * 0.6 ** result["collisions_vehicle"]
             * 0.65 ** result["collisions_static"] * 0.7 ** result["red_lights"]) * (1.0 - result["outside_pct"] / 100.0)
  return max(result["route_completion"] * penalty, 0.0)


def evaluate_expert(preset: str = "paper", routes: int = 6, seed: int = 0, chunk: int = 1000, max_steps: int | None = None,
                    verbose: bool = True) -> list[dict]:
  """Runs the expert on the longest `routes` routes of each held-out town; returns one dict per route."""
  env = DrivingEnv(preset, split="eval")
  config = env.config
  towns = np.asarray(env.town_choices)
  pairs = [(t, r) for t in towns for r in range(min(routes, env.towns.routes.valid.shape[1])) if bool(env.towns.routes.valid[t, r])]
  town_ids = jnp.asarray([p[0] for p in pairs], jnp.int32)
  route_ids = jnp.asarray([p[1] for p in pairs], jnp.int32)
  keys = jax.random.split(jax.random.PRNGKey(seed), len(pairs))
  state = jax.jit(jax.vmap(env.reset_to))(keys, town_ids, route_ids)
  lengths = np.asarray(env.towns.routes.length[town_ids, route_ids])
  if max_steps is None:
    timeout = config.infractions.timeout_s_per_m * lengths.max() + config.infractions.timeout_base_s
    max_steps = int(np.ceil(timeout / config.dt)) + chunk

  @jax.jit
  def run(state):
    def body(s, _):
      return jax.vmap(env.step)(s, s.info["expert_action"]), None
    return jax.lax.scan(body, state, None, length=chunk)[0]

  start, steps = time.time(), 0
  while steps < max_steps:
    state = run(state)
    steps += chunk
    done = np.asarray(state.done) > 0
    if verbose:
      rc = np.asarray(state.metrics["route_completion"])
      print(f"  step {steps:6d}  done {done.sum()}/{len(done)}  mean RC {rc.mean():.1f}%  ({time.time() - start:.0f} s)", flush=True)
    if done.all():
      break
  inf = jax.tree.map(np.asarray, state.pipeline_state.infractions)
  completion = np.asarray(state.metrics["route_completion"])
  results = []
  for i, (t, r) in enumerate(pairs):
    result = {
        "town": int(t), "route": int(r), "length_m": float(lengths[i]), "route_completion": float(completion[i]),
        "collisions_vehicle": int(inf.collisions_vehicle[i]), "collisions_pedestrian": int(inf.collisions_pedestrian[i]),
        "collisions_static": int(inf.collisions_static[i]), "red_lights": int(inf.red_lights[i]),
        "outside_pct": float(outside_lanes.outside_pct(float(inf.lanes.wrong_m[i]), float(inf.lanes.passed_m[i]))),
        "status": STATUS_NAMES[int(inf.status[i])], "time_s": float(inf.end_time[i]),
    }
    result["collision_free"] = result["collisions_vehicle"] + result["collisions_pedestrian"] + result["collisions_static"] == 0
    result["driving_score"] = driving_score(result)
    results.append(result)
  return results


def summarise(results: list[dict]) -> dict:
  return {
      "routes": len(results),
      "mean_route_completion": float(np.mean([r["route_completion"] for r in results])),
      "distance_completion": float(sum(r["route_completion"] * r["length_m"] for r in results) / sum(r["length_m"] for r in results)),
      "collision_free_fraction": float(np.mean([r["collision_free"] for r in results])),
      "mean_driving_score": float(np.mean([r["driving_score"] for r in results])),
      "red_lights": int(sum(r["red_lights"] for r in results)),
      "mean_length_m": float(np.mean([r["length_m"] for r in results])),
  }


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--preset", default="paper")
  parser.add_argument("--routes", type=int, default=6, help="longest routes per held-out town")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args()
  get_world_config(args.preset)
  results = evaluate_expert(args.preset, args.routes, args.seed)
  for r in results:
    print(f"town {r['town']} route {r['route']}: {r['length_m']:.0f} m  RC {r['route_completion']:.1f}%  "
          f"coll v/p/s {r['collisions_vehicle']}/{r['collisions_pedestrian']}/{r['collisions_static']}  "
          f"red {r['red_lights']}  outside {r['outside_pct']:.1f}%  {r['status']} at {r['time_s']:.0f} s  DS {r['driving_score']:.1f}")
  print(summarise(results))


if __name__ == "__main__":
  main()
