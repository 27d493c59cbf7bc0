"""Benchmark (not a test): MaskFuser forward and forward+backward time and FLOPs.

    python -m experiments.bench_model                       # cpu and paper presets
    python -m experiments.bench_model --configs cpu --batch 16
    python -m experiments.bench_model --variants                  # every row of mfjax.configs.VARIANTS, cpu + paper
    python -m experiments.bench_model --variants maskfuser transfuser --configs cpu
    python -m experiments.bench_model --variants --configs paper --variant_batches 1
    python -m experiments.bench_model --configs cpu --set model.dtype=bfloat16
    python -m experiments.bench_model --configs cpu@xla,cpu --batch 48  # XLA's compile options, then mfjax's
    python -m experiments.bench_model --variants --configs cpu,paper --json results/complexity   # commit these

With --variants (none named = all), one table instead, per preset and
variant: parameters of the driving path and in total (with the MAE decoder;
`mfjax.models.variant_table`), the GFLOP per frame XLA's cost analysis counts
for the driving forward pass (mask ratio 0, every head, at batch 1), and its
latency (median of --repeats calls) at batch 1 and 16. The weights are random
(drawn on the host from the parameter shapes), which does not change the work.
With --json DIR it also writes DIR/<preset>.json per preset once that
preset's table is done (`mfjax.study.complexity`, schema and machine with
it): the complexity record a study's report sets beside its driving scores.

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

from mfjax import compile_options
from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.objective import objective
from mfjax.synthetic import random_batch

from . import benchmarking, config_flags


def bench_preset(name: str, batch: int, repeats: int, peak: float, overrides=(), options: str = "mfjax") -> list[dict]:
  """The three cases of one preset, compiled with `options` ('mfjax' or 'xla', `mfjax.compile_options`)."""
  with compile_options.choose(options):
    rows = _bench_preset(name, batch, repeats, peak, overrides)
  return [dict(row, preset=config_flags.spec_label(name, options)) for row in rows]


def _bench_preset(name: str, batch: int, repeats: int, peak: float, overrides=()) -> list[dict]:
  config = get_config(name, overrides=overrides)
  model = MaskFuser(config)
  inputs, labels = random_batch(jax.random.key(0), config, batch)
  params = jax.jit(lambda x: model.init({"params": jax.random.key(1), "masking": jax.random.key(2)}, x, 0.75, True))(inputs)
  count = sum(x.size for x in jax.tree.leaves(params))
  rng = jax.random.key(3)
  jit = compile_options.jit
  cases = {
      "forward (driving)": jit(lambda p, x: model.apply(p, x)[0]),
      "fwd+bwd imitation": jit(lambda p, x: jax.grad(lambda q: objective(q, model, x, labels, None)[0])(p)),
      "fwd+bwd pretrain 75%": jit(lambda p, x: jax.grad(lambda q: objective(q, model, x, labels, rng, 0.75, True)[0])(p)),
  }
  rows = []
  for case, fn in cases.items():
    compiled, flops = benchmarking.compile_with_flops(fn, params, inputs)
    seconds = benchmarking.median(benchmarking.time_calls(compiled, params, inputs, repeats=repeats))
    rows.append(dict(preset=name, case=case, batch=batch, params_m=count / 1e6, ms=1e3 * seconds, gflop=flops / 1e9,
                     gflops_per_s=flops / seconds / 1e9, peak_fraction=flops / seconds / peak))
  return rows


def random_params(config, inputs):
  """Parameters of `build_model(config)` with the right shapes, drawn on the host (no init compile)."""
  import numpy as np

  from mfjax.models import build_model

  rngs = {"params": jax.random.key(0), "masking": jax.random.key(1)}
  shapes = jax.eval_shape(lambda x: build_model(config).init(rngs, x), inputs)
  gen = np.random.default_rng(0)
  return jax.tree.map(lambda s: jax.numpy.asarray(0.02 * gen.standard_normal(s.shape), s.dtype), shapes)


def bench_variants(preset: str, variants, repeats: int, batches=(1, 16), overrides=()) -> list[dict]:
  """One row per variant: params (driving, total), GFLOP per frame, ms per call at each batch."""
  from mfjax.models import build_model, variant_table
  from mfjax.synthetic import random_sensor_input

  rows = []
  for row in variant_table(preset, variants, overrides):
    config = get_config(preset, row["variant"], overrides)
    model = build_model(config)
    forward = jax.jit(lambda p, x: model.apply(p, x)[0])
    params = None
    for batch in batches:
      inputs = random_sensor_input(jax.random.key(batch), config, batch)
      params = random_params(config, inputs) if params is None else params
      compiled, flops = benchmarking.compile_with_flops(forward, params, inputs)
      seconds = benchmarking.median(benchmarking.time_calls(compiled, params, inputs, repeats=repeats))
      row[f"ms_b{batch}"] = 1e3 * seconds
      if batch == batches[0]:
        row["gflop_per_frame"] = flops / 1e9 / batch
    rows.append(dict(row, preset=preset))
    print(_variant_line(rows[-1], batches), flush=True)
  return rows


def write_complexity(directory: str, preset: str, rows: list[dict], batches, repeats: int, peak: float) -> str:
  """DIR/<preset>.json: the complexity record of `bench_variants`' rows (replaced whole, never half-written)."""
  import os

  from mfjax.integrity import write_json_atomic
  from mfjax.study.cell import provenance
  from mfjax.study.complexity import complexity_record, read_complexity

  os.makedirs(directory, exist_ok=True)
  path = os.path.join(directory, f"{preset}.json")
  write_json_atomic(path, complexity_record(preset, rows, batches, repeats, peak, provenance()))
  read_complexity(path)  # what a report will read
  print(f"wrote {path}")
  return path


def _variant_header(batches) -> str:
  return (f"{'preset':6} {'variant':20} {'paper table':15} {'driving M':>9} {'total M':>8} {'GFLOP/frame':>11} "
          + " ".join(f"{f'ms b={b}':>10}" for b in batches))


def _variant_line(r: dict, batches) -> str:
  return (f"{r['preset']:6} {r['variant']:20} {r['tables']:15} {r['driving_params'] / 1e6:9.2f} "
          f"{r['total_params'] / 1e6:8.2f} {r['gflop_per_frame']:11.3f} "
          + " ".join(f"{r[f'ms_b{b}']:10.1f}" for b in batches))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_configs(parser, "cpu,paper")
  config_flags.add_set(parser, "model.dtype=bfloat16", "overrides of every config")
  parser.add_argument("--variants", nargs="*", default=None, help="variant table mode: these variants (none = all)")
  parser.add_argument("--batch", type=int, default=0, help="batch size (default: 16 for cpu/tiny, 1 for paper)")
  parser.add_argument("--repeats", type=int, default=5, help="timed calls per case (median reported)")
  parser.add_argument("--variant_batches", default="1,16", help="--variants: the batch sizes timed (default 1,16)")
  parser.add_argument("--json", default=None, metavar="DIR",
                      help="--variants: write DIR/<preset>.json, the complexity record study reports read")
  args = parser.parse_args()
  if args.json and (args.variants is None or args.set):
    parser.error("--json goes with --variants and no --set (a record is of a preset as it is)")
  if args.variants is not None:
    from mfjax.configs import VARIANTS

    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
      parser.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    peak = benchmarking.matmul_peak_flops()
    print(f"devices: {jax.devices()}; fp32 matmul peak (2048^2, median): {peak / 1e9:.1f} GFLOP/s; "
          f"driving forward, random weights, median of {args.repeats} calls")
    batches = tuple(int(b) for b in args.variant_batches.split(","))
    print(_variant_header(batches))
    for name in args.configs.split(","):
      rows = bench_variants(name, args.variants or None, args.repeats, batches, overrides=args.set)
      if args.json:
        write_complexity(args.json, name, rows, batches, args.repeats, peak)
    return
  peak = benchmarking.matmul_peak_flops()
  print(f"devices: {jax.devices()}  fp32 matmul peak (2048^2, median): {peak / 1e9:.1f} GFLOP/s")
  print(f"{'preset':9} {'case':22} {'batch':>5} {'params':>8} {'ms (median)':>12} {'GFLOP':>9} {'GFLOP/s':>9} {'of peak':>8}")
  for _, name, options in config_flags.preset_specs(args.configs):
    batch = args.batch or (1 if name == "paper" else 16)
    for row in bench_preset(name, batch, args.repeats, peak, args.set, options):
      print(f"{row['preset']:9} {row['case']:22} {row['batch']:5d} {row['params_m']:7.1f}M {row['ms']:12.1f} "
            f"{row['gflop']:9.2f} {row['gflops_per_s']:9.1f} {100 * row['peak_fraction']:7.1f}%")


if __name__ == "__main__":
  main()
