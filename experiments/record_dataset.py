"""Records driving-world frames to disk shards, for training from a fixed dataset (`--dataset DIR`).

    python -m experiments.record_dataset --config cpu --frames 4096 --out data/cpu_expert
    python -m experiments.record_dataset --config cpu --world tiny --set world.traffic.num_vehicles=4 --out data/sparse
    python -m experiments.train --config cpu --dataset data/cpu_expert

The behaviour is the config's rollout policy (the expert, with
`rollout.action_noise` if set; DAgger needs a learner and is not used here):
`rollout.num_envs` envs in the training towns of the config's world
(`--world` swaps in another world preset), a frame every
`rollout.action_repeat` sim steps, weather and daylight drawn per episode.
Each shard holds `--shard_frames` frames (mfjax.train.dataset). An existing
shard is never overwritten.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from mfjax import compile_cache
from mfjax.configs import get_config
from mfjax.train.dataset import write_shard
from mfjax.train.driving import DrivingWorld
from mfjax.train.parallel import data_mesh
from mfjax.train.rollout import make_rollout

from . import config_flags


def record(config, frames: int, shard_frames: int, out: str, seed: int = 0) -> list[str]:
  """Writes ceil(frames / shard_frames) shards of expert frames to `out`; returns their paths."""
  if config.rollout.dagger_beta > 0:
    raise ValueError("record_dataset drives with the expert; set rollout.dagger_beta=0")
  if os.path.isdir(out) and any(name.startswith("shard_") for name in os.listdir(out)):
    raise FileExistsError(f"{out} already holds shards; choose another --out")
  world = DrivingWorld(config)
  per_call = max(1, shard_frames // config.rollout.num_envs)
  rollout = jax.jit(make_rollout(world.env, world.frame_fn, world.policy_fn, per_call, config.rollout.action_repeat))
  loop = world.init_loop(None, data_mesh(1), seed)
  env_state, policy = jax.tree.map(lambda x: x[0], (loop.env_state, loop.policy_state))
  key, paths, written, start = jax.random.key(seed), [], 0, time.perf_counter()
  while written < frames:
    key, sub = jax.random.split(key)
    env_state, policy, (inputs, labels), _ = rollout(None, env_state, policy, sub)
    count = min(frames - written, inputs.batch_size)
    take = lambda tree: jax.tree.map(lambda x: np.asarray(x[:count]), tree)
    paths.append(write_shard(out, len(paths), take(inputs), take(labels), config))
    written += count
    print(f"  {written}/{frames} frames, {written / (time.perf_counter() - start):.0f} frames/s", flush=True)
  return paths


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "cpu")
  config_flags.add_world(parser, None, " the frames are recorded in")
  config_flags.add_set(parser)
  parser.add_argument("--frames", type=int, default=4096)
  parser.add_argument("--shard_frames", type=int, default=512)
  parser.add_argument("--out", required=True, help="dataset directory (created; never overwritten)")
  parser.add_argument("--seed", type=int, default=0)
  config_flags.add_compile_cache(parser)
  args = parser.parse_args(argv)
  config = get_config(args.config, overrides=args.set, world=args.world)
  if args.frames <= 0 or args.shard_frames <= 0:
    parser.error("--frames and --shard_frames must be > 0")
  compile_cache.enable(args.compile_cache)
  paths = record(config, args.frames, args.shard_frames, args.out, args.seed)
  print(f"wrote {len(paths)} shards to {args.out}")


if __name__ == "__main__":
  import sys

  from .training_cli import one_line_errors

  sys.exit(one_line_errors(main, f"python -m {__spec__.name}"))
