"""A GIF of the expert driving one env, top-down (`mfjax.sim.render.expert_rollout_gif`).

    python -m experiments.render_rollout --out rollout.gif --world cpu
    python -m experiments.render_rollout --out sparse.gif --world cpu --set world.traffic.num_vehicles=4
"""

from __future__ import annotations

import argparse

from mfjax.configs import Config, evaluation_config
from mfjax.sim.render import expert_rollout_gif

from . import config_flags


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", default="rollout.gif")
  config_flags.add_world(parser, "cpu")
  config_flags.add_set(parser, "world.traffic.num_vehicles=4", "overrides of the world")
  parser.add_argument("--steps", type=int, default=600, help="sim steps (20 Hz)")
  parser.add_argument("--stride", type=int, default=5, help="keep every n-th step as a frame")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  world = evaluation_config(Config(), args.world, args.set, sections=("world",)).world
  expert_rollout_gif(args.out, world, args.steps, args.stride, args.seed)


if __name__ == "__main__":
  main()
