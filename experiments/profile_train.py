"""Benchmark (not a test): where one training update's time goes, part by part, and how many kernels it runs.

    python -m experiments.profile_train                                  # cpu preset, both stages, batch 16
    python -m experiments.profile_train --configs cpu_2026a,cpu --batch 16,64
    python -m experiments.profile_train --configs cpu --batch 64 --top 20 --keep_trace /tmp/prof
    python -m experiments.profile_train --from_trace /tmp/prof/cpu_b64_imitation --top 20   # no compile
    python -m experiments.profile_train --configs cpu@xla,cpu --batch 64 --stages imitation   # XLA's compile options too

For each (preset, batch, stage) it compiles, on one device, the update that
the training loop runs (`mfjax.train.make_update_fn` under `parallel_update`,
as `experiments.bench_train` times it: forward, every loss, backward, AdamW), counts the kernels of the compiled HLO (instructions
outside fusion bodies that do work: fusions, convolutions, dots, copies,
custom calls; not parameters, constants, tuples or bitcasts) and runs it
`--repeats` times under `jax.profiler.trace`. Each kernel's time is charged
to the part of the network its HLO metadata names (the Flax module path in
`op_name`, else the source file: losses, optimizer, the step's finite
check). It prints median update ms, samples/s, and per part the share of
the traced kernel time and its kernel count; the total number of kernels is
what costs on XLA CPU for small models (a per-kernel overhead), FLOPs what
costs for big ones. With `--top N` it also prints the N slowest kernels
(opcode, output shape, op_name), the time per kernel kind (the HLO name
without its number: `transpose_copy_fusion`, `dot`, `convolution`, ...)
and per module (the first two Flax modules of the op_name, forward and
backward apart). `--keep_trace DIR` keeps each trace with its compiled HLO
and a `profile.json` (the row printed), so `--from_trace` reads the
tables again later without compiling.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile

import jax

from mfjax import compile_options
from mfjax.configs import get_config
from mfjax.models import build_model
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, data_mesh, make_optimizer, make_update_fn, parallel_update, replicate

from . import benchmarking, config_flags

# First module below the network in an op_name -> part of the network.
MODULE_PARTS = {
    "lidar_encoder": "trunks", "image_stem": "trunks", "lidar_stem": "trunks", "image_stage1": "trunks",
    "image_stage2": "trunks", "lidar_stage1": "trunks", "lidar_stage2": "trunks",
    "mbt1": "MBT", "mbt2": "MBT", "plain1": "MBT", "plain2": "MBT",
    "image_project": "tokens", "lidar_project": "tokens", "image_patch_embed": "tokens", "bev_patch_embed": "tokens",
    "token_embedding": "tokens",
    "encoder": "ViT", "image_encoder": "ViT", "bev_encoder": "ViT",
    "decoder": "MAE decoder", "reconstruct_image": "MAE decoder", "reconstruct_lidar": "MAE decoder",
    "decoder_to_heads": "MAE decoder",
    "waypoint_head": "waypoint head",
    "depth_head": "image heads", "semantic_head": "image heads",
    "bev_decoder": "BEV heads", "bev_head": "BEV heads", "detection_head": "BEV heads",
}
SOURCE_PARTS = (("mfjax/losses", "losses"), ("mfjax/encodings/centernet", "losses"), ("optax", "optimizer"),
                ("mfjax/train/step", "step"), ("mfjax/layers/masking", "masking"))
NOT_KERNELS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
               "replica-id"}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*[^=]*?\s([a-z][\w\-]*)\(")


def _unwrap(piece: str) -> str:
  """One op_name piece without its transformation wrappers: 'transpose(jvp(MaskFuser))' -> 'MaskFuser'."""
  return re.sub(r"^.*\(|\)+$", "", piece)


def part_of(metadata: str) -> str:
  """The network part an HLO instruction's metadata string belongs to."""
  name = re.search(r'op_name="([^"]*)"', metadata)
  path = name.group(1) if name else ""
  for piece in map(_unwrap, path.split("/")):
    if piece in MODULE_PARTS:
      return MODULE_PARTS[piece]
  source = re.search(r'source_file="([^"]*)"', metadata)
  source = source.group(1) if source else ""
  for key, part in SOURCE_PARTS:
    if key in source:
      return part
  return "other"


def hlo_kernels(text: str) -> dict[str, str]:
  """{instruction name: part} of every kernel of a compiled HLO module's text (fusion bodies excluded)."""
  bodies = set(re.findall(r"(?:calls|to_apply)=%?([\w.\-]+)", text))
  kernels, computation = {}, None
  for line in text.splitlines():
    header = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)
    if header and not line.startswith(" "):
      computation = header.group(1)
      continue
    if computation is None or computation in bodies:
      continue
    match = _INSTRUCTION.match(line)
    if match and match.group(2) not in NOT_KERNELS:
      kernels[match.group(1)] = part_of(line)
  return kernels


def traced_kernel_us(trace_dir: str, kernels: dict[str, str]) -> dict[str, float]:
  """Microseconds per kernel name, summed over the newest perfetto trace in `trace_dir`.

  Names not in `kernels` are dropped.
  """
  files = glob.glob(os.path.join(trace_dir, "**", "*.json.gz"), recursive=True)
  if not files:
    return {}
  with gzip.open(max(files, key=os.path.getmtime), "rt") as f:  # the newest, when a kept directory has several
    events = json.load(f)
  events = events.get("traceEvents", events) if isinstance(events, dict) else events
  total: dict[str, float] = collections.defaultdict(float)
  for event in events:
    name = event.get("name", "")
    if "dur" in event and name in kernels:
      total[name] += float(event["dur"])
  return total


def kernel_kind(name: str) -> str:
  """An HLO instruction's kind: its name without the trailing number ('transpose_copy_fusion.92' -> '..._fusion')."""
  return re.sub(r"(?:[.\-]\d+)+$", "", name)


def module_of(op_name: str, depth: int = 2) -> str:
  """'fwd'/'bwd' and the first `depth` Flax modules below the model of an op_name ('' when it names none)."""
  direction = "bwd" if "transpose(" in op_name else "fwd"
  pieces = [_unwrap(piece) for piece in op_name.split("/")[1:]]  # drop jit(step)
  modules = [piece for piece in pieces[1:]  # pieces[0] is the model; 'MaskFuser._early_fusion' names a method
             if piece and not piece.startswith(("jit(", "vmap")) and "._" not in piece][:depth]
  return f"{direction} {'/'.join(modules)}" if modules else ""


def kernel_rows(text: str, kernels: dict[str, str], per_kernel_us: dict[str, float], repeats: int) -> list[dict]:
  """Every kernel of a compiled HLO text (`hlo_kernels(text)`) with its traced ms per update, slowest first.

  Each row: name, kind (`kernel_kind`), opcode, shape (the output's), part (`part_of`), op_name, ms.
  """
  rows = []
  for line in text.splitlines():
    match = _INSTRUCTION.match(line)
    if not match or match.group(1) not in kernels:
      continue
    name = match.group(1)
    op_name = re.search(r'op_name="([^"]*)"', line)
    shape = re.match(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*(\S+)", line)
    rows.append({"name": name, "kind": kernel_kind(name), "opcode": match.group(2),
                 "shape": shape.group(1) if shape else "", "part": kernels[name],
                 "op_name": op_name.group(1) if op_name else "", "ms": per_kernel_us.get(name, 0.0) / repeats / 1e3})
  return sorted(rows, key=lambda row: -row["ms"])


def totals(rows: list[dict], key) -> list[tuple[str, float, int]]:
  """[(group, ms, kernels)] of `kernel_rows` grouped by key(row), slowest first (ties by name)."""
  groups: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
  for row in rows:
    groups[key(row)][0] += row["ms"]
    groups[key(row)][1] += 1
  return sorted(((k, v[0], int(v[1])) for k, v in groups.items()), key=lambda g: (-g[1], g[0]))


def print_top(rows: list[dict], top: int) -> None:
  """The `top` slowest kernels, then the ms per kernel kind and per module (`--top`)."""
  traced = sum(row["ms"] for row in rows) or float("nan")
  print(f"\n{top} slowest kernels (ms per update)\n| ms | kind | opcode | output | op_name |\n|---|---|---|---|---|")
  for row in rows[:top]:
    print(f"| {row['ms']:.1f} | {row['kind']} | {row['opcode']} | {row['shape']} | {row['op_name'][-100:]} |")
  for title, key in (("kernel kind", lambda row: row["kind"]),
                     ("module", lambda row: module_of(row["op_name"]) or f"(no module) {row['part']}")):
    print(f"\n| {title} | ms | share | kernels |\n|---|---|---|---|")
    for group, ms, count in totals(rows, key)[:top]:
      print(f"| {group} | {ms:.1f} | {100 * ms / traced:.0f} % | {count} |")


def part_table(rows: list[dict]) -> dict[str, dict]:
  """{part: {'ms', 'kernels'}} of `kernel_rows`, slowest part first."""
  return {part: {"ms": ms, "kernels": count} for part, ms, count in totals(rows, lambda row: row["part"])}


def profile(config_name: str, batch: int, stage: str, repeats: int, overrides,
            keep_trace: str = "", label: str = "") -> tuple[dict, list[dict]]:
  """One (preset, batch, stage): its row (update ms, samples/s, FLOPs, kernels, ms per part) and `kernel_rows`."""
  config = get_config(config_name, overrides=(*overrides, f"train.batch_size={batch}"))
  model = build_model(config)
  optimizer = make_optimizer(config.optimizer, config.train.steps)
  inputs, labels = random_batch(jax.random.key(0), config, batch)
  mesh = data_mesh(1)
  state = replicate(jax.jit(lambda x: create_train_state(model, optimizer, x, 0))(inputs), mesh)
  step = parallel_update(make_update_fn(model, optimizer, stage, axis_name="data"), mesh)  # as bench_train times it
  compiled, flops = benchmarking.compile_with_flops(step, state, inputs, labels)
  text = compiled.as_text()
  seconds = benchmarking.median(benchmarking.time_calls(compiled, state, inputs, labels, repeats=repeats))
  with tempfile.TemporaryDirectory() as scratch:
    trace_dir = os.path.join(keep_trace, f"{label or config_name}_b{batch}_{stage}") if keep_trace else scratch
    if keep_trace:
      os.makedirs(trace_dir, exist_ok=True)
      with open(os.path.join(trace_dir, "update.hlo"), "w") as f:
        f.write(text)
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
      for _ in range(repeats):
        benchmarking.block(compiled(state, inputs, labels))
    kernels = hlo_kernels(text)
    rows = kernel_rows(text, kernels, traced_kernel_us(trace_dir, kernels), repeats)
    parts = part_table(rows)
    row = {"preset": label or config_name, "batch": batch, "stage": stage, "repeats": repeats,
           "update_ms": 1e3 * seconds,
           "samples_per_s": batch / seconds, "gflop": flops / 1e9, "gflops_per_s": flops / seconds / 1e9,
           "kernels": len(rows), "traced_ms": sum(p["ms"] for p in parts.values()), "parts": parts}
    if keep_trace:
      with open(os.path.join(trace_dir, "profile.json"), "w") as f:
        json.dump(row, f, indent=1)
  return row, rows


def from_trace(trace_dir: str) -> tuple[dict, list[dict]]:
  """The row and kernel rows of a trace kept by `--keep_trace` (its update.hlo, profile.json and trace)."""
  paths = [os.path.join(trace_dir, name) for name in ("update.hlo", "profile.json")]
  missing = [path for path in paths if not os.path.isfile(path)]
  if missing:
    raise SystemExit(f"--from_trace {trace_dir}: {missing} missing; it is not a directory kept by --keep_trace")
  with open(paths[0]) as f:
    text = f.read()
  with open(paths[1]) as f:
    row = json.load(f)
  kernels = hlo_kernels(text)
  per_kernel = traced_kernel_us(trace_dir, kernels)
  if not per_kernel:
    raise SystemExit(f"--from_trace {trace_dir}: no perfetto trace (*.json.gz) with this HLO's kernels in it")
  return row, kernel_rows(text, kernels, per_kernel, row["repeats"])


def print_row(row: dict, peak: float | None) -> None:
  rate = f" ({100 * row['gflops_per_s'] * 1e9 / peak:.1f} % of peak)" if peak else ""
  print(f"\n{row['preset']} batch {row['batch']} {row['stage']}: update {row['update_ms']:.0f} ms (median of "
        f"{row['repeats']}), {row['samples_per_s']:.1f} samples/s, {row['gflop']:.1f} GFLOP, "
        f"{row['gflops_per_s']:.1f} GFLOP/s{rate}, {row['kernels']} kernels, "
        f"traced kernel time {row['traced_ms']:.0f} ms")
  print("| part | ms | share | kernels |\n|---|---|---|---|")
  for part, v in row["parts"].items():
    share = v["ms"] / row["traced_ms"] if row["traced_ms"] else float("nan")
    print(f"| {part} | {v['ms']:.1f} | {100 * share:.0f} % | {v['kernels']} |")


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_configs(parser, "cpu")
  parser.add_argument("--batch", default="16", help="comma-separated batch sizes")
  parser.add_argument("--stages", default="pretrain,imitation")
  parser.add_argument("--repeats", type=int, default=3)
  config_flags.add_set(parser, "model.vit_layers=2", "overrides of every config")
  parser.add_argument("--keep_trace", default="", help="keep each trace, its HLO and profile.json under this directory")
  parser.add_argument("--top", type=int, default=0, help="also print the N slowest kernels, ms per kind and per module")
  parser.add_argument("--from_trace", default="", help="print the tables of a --keep_trace directory; no compile")
  args = parser.parse_args(argv)
  if args.from_trace:
    row, kernels = from_trace(args.from_trace)
    print_row(row, None)
    print_top(kernels, args.top or 20)
    return
  peak = benchmarking.matmul_peak_flops()
  print(f"fp32 matmul peak in this run: {peak / 1e9:.1f} GFLOP/s")
  rows = []
  for label, name, options in config_flags.preset_specs(args.configs):
    for batch in (int(b) for b in args.batch.split(",")):
      for stage in args.stages.split(","):
        with compile_options.choose(options):
          row, kernels = profile(name, batch, stage, args.repeats, args.set, args.keep_trace, label)
        rows.append(row)
        print_row(row, peak)
        if args.top:
          print_top(kernels, args.top)
  print(json.dumps({"peak_gflops": peak / 1e9, "rows": rows}))


if __name__ == "__main__":
  main()
