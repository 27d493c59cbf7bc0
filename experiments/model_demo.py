"""Demo of the MaskFuser network on a synthetic batch: shapes, a short fit, pictures.

    python -m experiments.model_demo                      # cpu preset
    python -m experiments.model_demo --config tiny --steps 10
    python -m experiments.model_demo --set model.early_fusion=plain
"""

from __future__ import annotations

import argparse

from mfjax.configs import VARIANTS, get_config
from mfjax.demo import run_model_demo


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--config", default="cpu", help="preset: paper, cpu or tiny (default cpu)")
  parser.add_argument("--variant", default="maskfuser", choices=sorted(VARIANTS), help="ablation variant")
  parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="dotted config overrides")
  parser.add_argument("--steps", type=int, default=30, help="pretraining steps on one synthetic batch")
  parser.add_argument("--batch_size", type=int, default=4)
  parser.add_argument("--out_dir", default="outputs/model_demo")
  args = parser.parse_args(argv)
  config = get_config(args.config, args.variant, args.set)
  run_model_demo(config, steps=args.steps, batch_size=args.batch_size, out_dir=args.out_dir)


if __name__ == "__main__":
  main()
