"""Benchmark (not a test): how many HLO instructions one training update lowers to, by part, without compiling.

    python -m experiments.hlo_ops                          # tiny preset, both stages, batch 4
    python -m experiments.hlo_ops --config cpu --batch 16

XLA CPU's compile time and its per-step overhead for small models both grow
with the number of instructions, not with FLOPs. This lowers (traces, does
not compile) the update the training loop runs (`make_update_fn`: forward,
every loss, backward, the optimizer, the finite check) and counts the
instructions of its HLO before optimisation, grouped by the first Flax module
of each instruction's `op_name` (or, outside the network, by the primitive:
that is where the optimizer and the step's bookkeeping show). It takes
seconds where a compile takes a minute, so it is the quick check after a
change meant to cut kernels; `experiments.profile_train` counts the kernels
of the compiled program and times them.
"""

from __future__ import annotations

import argparse
import collections
import re

import jax
import jax.numpy as jnp

from mfjax.configs import get_config
from mfjax.models import build_model
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, make_optimizer, make_update_fn

from . import config_flags

_OP_NAME = re.compile(r'op_name="([^"]*)"')
_TRANSFORMS = ("jvp", "transpose", "jit(", "vmap", "checkpoint", "remat", "pjit")


def part_of(op_name: str) -> str:
  """'jit(update)/jvp(MaskFuser)/encoder/block0/...' -> 'encoder'; 'jit(update)/add' -> 'add'."""
  names = [p for p in op_name.split("/")[1:] if p and not p.startswith(_TRANSFORMS) and "MaskFuser" not in p
           and "TransFuser" not in p]
  return names[0] if names else "(unnamed)"


def count_ops(config, stage: str, batch: int) -> tuple[int, collections.Counter]:
  """(instructions of the lowered update's HLO, Counter part -> instructions)."""
  model = build_model(config)
  inputs, labels = random_batch(jax.random.key(0), config, batch)
  optimizer = make_optimizer(config.optimizer, config.train.steps)
  state = jax.eval_shape(lambda: create_train_state(model, optimizer, inputs, 0))
  update = make_update_fn(model, optimizer, stage)
  text = jax.jit(update).lower(state, inputs, labels, jnp.arange(batch)).as_text(dialect="hlo", debug_info=True)
  parts: collections.Counter = collections.Counter()
  total = 0
  for line in text.splitlines():
    if " = " not in line or line.lstrip().startswith(("HloModule", "//")):
      continue
    total += 1
    match = _OP_NAME.search(line)
    parts[part_of(match.group(1)) if match else "(no metadata: parameters, constants)"] += 1
  return total, parts


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "tiny")
  parser.add_argument("--variant", default="maskfuser")
  parser.add_argument("--batch", type=int, default=4)
  parser.add_argument("--stages", default="pretrain,imitation")
  parser.add_argument("--top", type=int, default=12, help="parts listed per stage")
  config_flags.add_set(parser, "model.vit_layers=2")
  args = parser.parse_args(argv)
  config = get_config(args.config, args.variant, args.set)
  for stage in args.stages.split(","):
    total, parts = count_ops(config, stage, args.batch)
    print(f"{args.config} {args.variant} {stage} batch {args.batch}: {total} HLO instructions (before optimisation)")
    for name, n in parts.most_common(args.top):
      print(f"  {n:7d}  {name}")


if __name__ == "__main__":
  main()
