"""Benchmark (not a test): MaskFuser forward and forward+backward time and FLOPs.

    python -m experiments.bench_model                       # cpu and paper presets
    python -m experiments.bench_model --presets cpu --batch 16

For each preset it times, after a warm-up compile, the driving forward pass
(mask_ratio 0), the imitation gradient (all losses, no masking) and the
pretraining gradient (mask 75 %, MAE decoder, reconstruction + auxiliary
losses). It prints medians, the FLOPs XLA counts for one call, the achieved
FLOP/s, and that as a fraction of this machine's fp32 matmul peak measured in
the same run.
"""

from __future__ import annotations

import argparse

import jax

from mfjax import benchmarking
from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.objective import objective
from mfjax.synthetic import random_batch


def bench_preset(name: str, batch: int, repeats: int, peak: float) -> list[dict]:
  config = get_config(name)
  model = MaskFuser(config)
  inputs, labels = random_batch(jax.random.key(0), config, batch)
  params = jax.jit(lambda x: model.init({"params": jax.random.key(1), "masking": jax.random.key(2)}, x, 0.75, True))(inputs)
  count = sum(x.size for x in jax.tree.leaves(params))
  rng = jax.random.key(3)
  cases = {
      "forward (driving)": jax.jit(lambda p, x: model.apply(p, x)[0]),
      "fwd+bwd imitation": jax.jit(lambda p, x: jax.grad(lambda q: objective(q, model, x, labels, None)[0])(p)),
      "fwd+bwd pretrain 75%": jax.jit(lambda p, x: jax.grad(lambda q: objective(q, model, x, labels, rng, 0.75, True)[0])(p)),
  }
  rows = []
  for case, fn in cases.items():
    compiled, flops = benchmarking.compile_with_flops(fn, params, inputs)
    seconds = benchmarking.median(benchmarking.time_calls(compiled, params, inputs, repeats=repeats))
    rows.append(dict(preset=name, case=case, batch=batch, params_m=count / 1e6, ms=1e3 * seconds, gflop=flops / 1e9,
                     gflops_per_s=flops / seconds / 1e9, peak_fraction=flops / seconds / peak))
  return rows


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--presets", default="cpu,paper", help="comma-separated presets")
  parser.add_argument("--batch", type=int, default=0, help="batch size (default: 16 for cpu/tiny, 1 for paper)")
  parser.add_argument("--repeats", type=int, default=5, help="timed calls per case (median reported)")
  args = parser.parse_args()
  peak = benchmarking.matmul_peak_flops()
  print(f"devices: {jax.devices()}  fp32 matmul peak (2048^2, median): {peak / 1e9:.1f} GFLOP/s")
  print(f"{'preset':7} {'case':22} {'batch':>5} {'params':>8} {'ms (median)':>12} {'GFLOP':>9} {'GFLOP/s':>9} {'of peak':>8}")
  for name in args.presets.split(","):
    batch = args.batch or (1 if name == "paper" else 16)
    for row in bench_preset(name, batch, args.repeats, peak):
      print(f"{row['preset']:7} {row['case']:22} {row['batch']:5d} {row['params_m']:7.1f}M {row['ms']:12.1f} "
            f"{row['gflop']:9.2f} {row['gflops_per_s']:9.1f} {100 * row['peak_fraction']:7.1f}%")


if __name__ == "__main__":
  main()
