"""Seconds to build a world preset's towns (`mfjax.sim.build_towns`, numpy on the host), per preset.

    python -m experiments.bench_towns [--world cpu] [--set world.grid_size=(5,5)] [--repeats 3]

Every process that drives a world builds its towns once (closed-loop runs,
study cells, training in the loop, each test worker): lanes, routes, the
ground raster and the buildings. Each repeat clears `build_towns`' cache and
builds all of the world's towns again (every world preset in turn when
`--world` is not given); the median is printed with the share
spent painting the ground raster (`town_gen._paint_band`, timed by a wrapper
in the same runs) and a checksum of every town array, which must not change
when the builder is made faster.
"""

from __future__ import annotations

import argparse
import hashlib
import time

import jax
import numpy as np

from mfjax.configs import Config, WorldConfig, evaluation_config
from mfjax.configs.world import WORLD_PRESETS
from mfjax.sim import town_gen

from . import config_flags
from .benchmarking import median


def towns_digest(towns) -> str:
  """sha256 over every leaf of a Town pytree (dtype, shape and bytes), in tree order."""
  digest = hashlib.sha256()
  for leaf in jax.tree.leaves(towns):
    leaf = np.asarray(leaf)
    digest.update(f"{leaf.dtype}{leaf.shape}".encode())
    digest.update(np.ascontiguousarray(leaf).tobytes())
  return digest.hexdigest()


def bench_towns(config: WorldConfig, repeats: int = 3) -> dict:
  """{'build_s': [per repeat], 'paint_s': [per repeat], 'digest': sha256 of the towns} for a world config."""
  paint = town_gen._paint_band
  spent = [0.0]

  def timed_paint(*args, **kwargs):
    start = time.perf_counter()
    try:
      return paint(*args, **kwargs)
    finally:
      spent[0] += time.perf_counter() - start

  build, painted, digest = [], [], None
  town_gen._paint_band = timed_paint
  try:
    for _ in range(repeats):
      town_gen.build_towns.cache_clear()
      spent[0] = 0.0
      start = time.perf_counter()
      towns = town_gen.build_towns(config)
      jax.block_until_ready(towns)
      build.append(time.perf_counter() - start)
      painted.append(spent[0])
      digest = towns_digest(towns)
  finally:
    town_gen._paint_band = paint
  return {"build_s": build, "paint_s": painted, "digest": digest}


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_world(parser, None)
  config_flags.add_set(parser, "world.grid_size=(5,5)", "overrides of the world")
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args(argv)
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  for name in [args.world] if args.world else sorted(WORLD_PRESETS):
    world = evaluation_config(Config(), name, args.set, sections=("world",)).world
    result = bench_towns(world, args.repeats)
    build, paint = median(result["build_s"]), median(result["paint_s"])
    print(f"{name:>6}: {world.num_towns} towns in {build:.2f} s (median of {args.repeats}), "
          f"{paint:.2f} s of it painting the raster ({100 * paint / build:.0f} %); towns sha256 {result['digest'][:16]}")


if __name__ == "__main__":
  main()
