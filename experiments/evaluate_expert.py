"""The expert on the longest routes of the held-out towns, at full length, in the preset's dense traffic.

    python -m experiments.evaluate_expert --world paper --routes 6 --seed 0
    python -m experiments.evaluate_expert --world cpu --routes 2
    python -m experiments.evaluate_expert --world cpu --set world.traffic.num_vehicles=16

Drives `mfjax.eval.ExpertAgent` with `mfjax.eval.evaluate` on the suite of
the `--routes` longest routes of every evaluation town (`expert_suite`:
full length, every NPC slot of the world filled, scenario keys from
`--seed`; at --routes 6 --seed 0 these are the routes and keys of
`longset6_full`) until every route has ended. Per route it prints the route
completion RC (%), the infraction counts (the leaderboard 1.0 criteria of
`mfjax.sim.infractions`), the percentage of the route passed outside the
driving lanes or in a wrong lane, how the route ended and its driving score
(`mfjax.eval.metrics.route_score`: leaderboard 1.0 penalties as LongSet6
uses them); then `summarise`: the leaderboard aggregate's mean RC and DS,
the distance-weighted completion and the share of collision-free routes.
"""

from __future__ import annotations

import argparse

import numpy as np

from mfjax import compile_cache
from mfjax.configs import Config, evaluation_config
from mfjax.eval import ExpertAgent, Suite, evaluate

from . import config_flags

COLLISIONS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout")


def expert_suite(routes: int = 6, seed: int = 0) -> Suite:
  """The `routes` longest routes of each held-out town at full length, scenario keys from `seed`."""
  return Suite(name=f"expert_longest{routes}", version=1, routes_per_town=routes, route_length_cap_m=None, seed=seed,
               description=f"the {routes} longest routes of each held-out town at full length (the expert's check)")


def summarise(result: dict) -> dict:
  """The numbers of the expert's check from an `evaluate` result (one mask ratio, one repeat)."""
  routes = result["routes"]
  aggregate = result["summary"][str(float(result["mask_ratios"][0]))]
  lengths = np.array([r["length_m"] for r in routes])  # [R] m
  completion = np.array([r["rc"] for r in routes])  # [R] %
  return {
      "routes": len(routes),
      "mean_route_completion": aggregate["rc"],
      "distance_completion": float(np.sum(completion * lengths) / np.sum(lengths)),
      "collision_free_fraction": float(np.mean([sum(r["infractions"][k] for k in COLLISIONS) == 0 for r in routes])),
      "mean_driving_score": aggregate["ds"],
      "red_lights": int(sum(r["infractions"]["red_light"] for r in routes)),
      "mean_length_m": float(np.mean(lengths)),
  }


def main(argv=None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_world(parser, "paper")
  config_flags.add_set(parser, "world.traffic.num_vehicles=16", "overrides of the world")
  parser.add_argument("--routes", type=int, default=6, help="longest routes per held-out town")
  parser.add_argument("--seed", type=int, default=0, help="scenario keys (traffic and light phases)")
  parser.add_argument("--quiet", action="store_true")
  config_flags.add_compile_cache(parser)
  args = parser.parse_args(argv)
  compile_cache.enable(args.compile_cache)
  world = evaluation_config(Config(), args.world, args.set, sections=("world",)).world
  result = evaluate(ExpertAgent(), expert_suite(args.routes, args.seed), world=world, verbose=not args.quiet)
  for r in result["routes"]:
    n = r["infractions"]
    print(f"town {r['town']} route {r['route']}: {r['length_m']:.0f} m  RC {r['rc']:.1f}%  coll v/p/s "
          f"{n['collisions_vehicle']}/{n['collisions_pedestrian']}/{n['collisions_layout']}  red {n['red_light']}  "
          f"outside {r['outside_pct']:.1f}%  {r['status']} at {r['end_time_s']:.0f} s  DS {r['ds']:.1f}")
  summary = summarise(result)
  print(summary)
  return summary


if __name__ == "__main__":
  main()
