"""Env steps/s of the driving world (no sensors) for batch 1, 16, 64, 256.

    python -m experiments.bench_env [--preset paper] [--steps 100] [--no-expert]
    python -m experiments.bench_env --preset cpu --lane-search   # share of a step the outside-lanes search costs
"""

import argparse

import jax

from mfjax.sim.benchmark import benchmark_env, benchmark_lane_search


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--preset", default="paper", help="world preset: paper | cpu | tiny")
  parser.add_argument("--batches", default="1,16,64,256")
  parser.add_argument("--steps", type=int, default=100)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--no-expert", action="store_true", help="skip the expert labels in info")
  parser.add_argument("--lane-search", action="store_true", help="time env.step vs its nearest-lane search (batch 64)")
  args = parser.parse_args()
  if args.lane_search:
    benchmark_lane_search(args.preset)
    return
  print(f"devices: {jax.devices()}  preset: {args.preset}  expert labels: {not args.no_expert}")
  benchmark_env(args.preset, tuple(int(b) for b in args.batches.split(",")), args.steps, args.repeats,
                compute_expert=not args.no_expert)


if __name__ == "__main__":
  main()
