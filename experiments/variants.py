"""Every row of the paper's Tables I-III as a config variant, with its paper table and parameter count.

    python -m experiments.variants                     # paper preset, every variant
    python -m experiments.variants --config cpu --variants transfuser maskfuser
    python -m experiments.variants --config cpu --set model.vit_layers=4

Use a variant with `get_config(preset, variant)` or `--variant NAME` on
`experiments.train`, `experiments.pretrain`, `experiments.model_demo` and the
closed-loop benchmark. Parameters are counted from shapes (`jax.eval_shape`),
so even the paper preset lists in seconds; 'driving' is the network that
drives, 'total' adds the MAE decoder and reconstruction heads of the
token-based rows.
"""

from __future__ import annotations

import argparse

from mfjax.configs import VARIANTS

from . import config_flags


def format_table(rows: list[dict]) -> str:
  """The rows of `mfjax.models.variant_table` as a fixed-width text table."""
  header = f"{'variant':20s} {'paper table':15s} {'row':40s} {'arch':10s} {'early':6s} {'late':14s} {'driving M':>10s} {'total M':>9s}"
  lines = [header, "-" * len(header)]
  for r in rows:
    lines.append(f"{r['variant']:20s} {r['tables']:15s} {r['row']:40s} {r['architecture']:10s} {r['early_fusion']:6s} "
                 f"{r['late_fusion']:14s} {r['driving_params'] / 1e6:10.2f} {r['total_params'] / 1e6:9.2f}")
  return "\n".join(lines)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "paper")
  parser.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), help="variants to list (default all)")
  config_flags.add_set(parser, "model.vit_layers=4", "overrides of every variant")
  args = parser.parse_args(argv)
  from mfjax.models import variant_table

  print(f"preset {args.config}")
  print(format_table(variant_table(args.config, args.variants or None, args.set)))


if __name__ == "__main__":
  main()
