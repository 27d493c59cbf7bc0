"""Env steps/s of the driving world (no sensors) for batch 1, 16, 64, 256.

    python -m experiments.bench_env [--world paper] [--steps 100] [--no-expert]
    python -m experiments.bench_env --world cpu --lane-search   # share of a step the outside-lanes search costs
    python -m experiments.bench_env --world cpu --set world.traffic.num_vehicles=64

For each batch size B a rollout of `steps` steps of `DrivingEnv` under jit +
vmap + lax.scan (random actions, so every code path runs) is compiled once,
run once to warm up, then timed `repeats` times; the median wall time gives
B * steps / t env steps/s. All batch sizes are measured in the same process,
one after the other.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from mfjax.configs import Config, WorldConfig, evaluation_config
from mfjax.sim import outside_lanes
from mfjax.sim.env import DrivingEnv

from . import config_flags


def benchmark_env(world: WorldConfig | str = "paper", batch_sizes=(1, 16, 64, 256), steps: int = 100, repeats: int = 3,
                  compute_expert: bool = True, verbose: bool = True) -> dict[int, float]:
  """Returns {batch size: median env steps/s} of `world` (a WorldConfig or a world preset name)."""
  env = DrivingEnv(world, split="train", compute_expert=compute_expert)
  results = {}
  for batch in batch_sizes:

    @jax.jit
    def rollout(rng, batch=batch):
      state = jax.vmap(env.reset)(jax.random.split(rng, batch))

      def body(state, t):
        u = jax.random.uniform(jax.random.fold_in(rng, t), (batch, 3))
        action = jnp.stack([2.0 * u[:, 0] - 1.0, u[:, 1], (u[:, 2] < 0.1).astype(jnp.float32)], -1)
        return jax.vmap(env.step)(state, action), None

      state, _ = jax.lax.scan(body, state, jnp.arange(steps))
      # Reduce every leaf of the final state, so that no part of the step is dead code.
      return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(state) if x.dtype != jnp.uint32)

    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - start
    times = []
    for r in range(repeats):
      start = time.perf_counter()
      jax.block_until_ready(rollout(jax.random.PRNGKey(r + 1)))
      times.append(time.perf_counter() - start)
    # The timed runs include one reset per rollout; it is amortised over `steps` steps.
    results[batch] = batch * steps / float(np.median(times))
    if verbose:
      print(f"batch {batch:4d}: {results[batch]:10.0f} env steps/s  (median of {repeats} x {steps} steps, "
            f"compile + first run {compile_s:.1f} s)", flush=True)
  return results


def benchmark_lane_search(world: WorldConfig | str = "cpu", batch: int = 64, calls: int = 20, repeats: int = 5,
                          verbose: bool = True) -> dict[str, float]:
  """ms per call of one batched `env.step` (no expert) and of the outside-lanes nearest-lane search alone.

  Both are jitted over the same batch of fresh states and timed in the same
  process (median of `repeats` x `calls` calls), so their ratio is the share
  of the step the exact search over every lane segment costs.
  """
  env = DrivingEnv(world, split="eval", compute_expert=False)
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
  step = jax.jit(jax.vmap(env.step))
  action = jnp.tile(jnp.array([0.0, 0.5, 0.0]), (batch, 1))
  search = jax.jit(jax.vmap(lambda w: outside_lanes.nearest_driving_lane(env.towns, w.town, w.ego.box_center(env.config))))

  def median_ms(fn) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
      start = time.perf_counter()
      for _ in range(calls):
        out = fn()
      jax.block_until_ready(out)
      times.append((time.perf_counter() - start) * 1000.0 / calls)
    return float(np.median(times))

  out = {"step_ms": median_ms(lambda: step(state, action)), "lane_search_ms": median_ms(lambda: search(state.pipeline_state))}
  if verbose:
    print(f"{env.config.name}, batch {batch}: env.step {out['step_ms']:.1f} ms, nearest-lane search {out['lane_search_ms']:.1f} ms "
          f"({100.0 * out['lane_search_ms'] / out['step_ms']:.0f} % of the step)", flush=True)
  return out


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  config_flags.add_world(parser, "paper")
  config_flags.add_set(parser, "world.traffic.num_vehicles=64", "overrides of the world")
  parser.add_argument("--batches", default="1,16,64,256")
  parser.add_argument("--steps", type=int, default=100)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--no-expert", action="store_true", help="skip the expert labels in info")
  parser.add_argument("--lane-search", action="store_true", help="time env.step vs its nearest-lane search (batch 64)")
  args = parser.parse_args()
  world = evaluation_config(Config(), args.world, args.set, sections=("world",)).world
  if args.lane_search:
    benchmark_lane_search(world)
    return
  print(f"devices: {jax.devices()}  world: {args.world}  expert labels: {not args.no_expert}")
  benchmark_env(world, tuple(int(b) for b in args.batches.split(",")), args.steps, args.repeats,
                compute_expert=not args.no_expert)


if __name__ == "__main__":
  main()
