"""A GIF of the expert driving one env, top-down (`mfjax.sim.render.expert_rollout_gif`).

    python -m experiments.render_rollout --out rollout.gif --preset cpu
"""

from __future__ import annotations

import argparse

from mfjax.sim.render import expert_rollout_gif


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", default="rollout.gif")
  parser.add_argument("--preset", default="cpu", help="world preset: paper | cpu | tiny")
  parser.add_argument("--steps", type=int, default=600, help="sim steps (20 Hz)")
  parser.add_argument("--stride", type=int, default=5, help="keep every n-th step as a frame")
  parser.add_argument("--seed", type=int, default=0)
  args = parser.parse_args(argv)
  expert_rollout_gif(args.out, args.preset, args.steps, args.stride, args.seed)


if __name__ == "__main__":
  main()
