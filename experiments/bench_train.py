"""Benchmark (not a test): in-loop training throughput of a preset on this machine.

    python -m experiments.bench_train                  # cpu_2026a (XLA's defaults), cpu, cpu_lowres; both stages
    python -m experiments.bench_train --configs cpu_2026a@xla,cpu@xla,cpu   # and cpu without mfjax's compile options
    python -m experiments.bench_train --configs cpu --stages imitation --repeats 5
    python -m experiments.bench_train --configs cpu --world tiny --set rollout.num_envs=8

For each stage it compiles, once, the same jitted shard_map programs that
`experiments.pretrain` / `experiments.train` run for an iteration (rollout of
rollout.num_envs x rollout.frames_per_iteration frames in the config's world,
or `--world`'s, and replay write, then rollout.updates_per_iteration times a sampled batch
and an update) and, separately, the rollout alone and the update alone on
the same devices. It prints medians of `--repeats` timed calls:

  * train samples/s (global batch x updates / iteration time);
  * the update's FLOPs (as XLA counts them) per second, as a fraction of this
    machine's fp32 matmul peak measured in the same run;
  * rollout frames/s inside the loop (sensors, expert labels, world steps),
    and the share of the iteration the rollout takes.

A preset named `NAME@xla` is compiled with XLA's default options instead of
mfjax's (`mfjax.compile_options`: YNNPACK for single dots only on CPU), so
one run times both; `cpu_2026a@xla` is the preset users trained on CPU
before the `cpu` preset and the options, and `cpu_lowres` is `cpu` at half
the sensor resolution.

With several presets it ends with their train samples/s side by side and
each one's ratio to the first preset's, stage by stage (all from the same
run, so the ratios hold while the machine's load stays steady; the
absolute numbers move with whatever else runs).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from mfjax import compile_options
from mfjax.configs import get_config
from mfjax.models import build_model
from mfjax.synthetic import random_batch
from mfjax.train import create_train_state, data_mesh, make_optimizer, make_update_fn, parallel_update, replicate
from mfjax.train.driving import DrivingWorld
from mfjax.train.rollout import make_rollout

from . import benchmarking, config_flags


def bench_stage(config, stage: str, repeats: int, peak: float, devices=None, options: str = "mfjax") -> dict:
  """One (preset, stage) row; its programs are built with `options` ('mfjax' or 'xla', `mfjax.compile_options`)."""
  with compile_options.choose(options):
    row = _bench_stage(config, stage, repeats, peak, devices)
  return {**row, "preset": config_flags.spec_label(config.name, options), "compile_options": options}


def _bench_stage(config, stage: str, repeats: int, peak: float, devices=None) -> dict:
  mesh = data_mesh(devices)
  model = build_model(config)
  optimizer = make_optimizer(config.optimizer, config.train.steps)
  batch = config.train.batch_size
  inputs, labels = random_batch(jax.random.key(0), config, batch)
  state = jax.jit(lambda x: create_train_state(model, optimizer, x, 0))(inputs)
  update = make_update_fn(model, optimizer, stage, axis_name="data")

  # The update alone, on a fixed batch (what the FLOP count refers to).
  step = parallel_update(update, mesh)
  compiled, flops = benchmarking.compile_with_flops(step, replicate(state, mesh), inputs, labels)
  update_s = benchmarking.median(benchmarking.time_calls(compiled, replicate(state, mesh), inputs, labels, repeats=repeats))

  # The rollout alone (one device's share of envs, unsharded).
  world = DrivingWorld(config)
  loop = world.init_loop(replicate(state, mesh), mesh, seed=0)
  rollout = config.rollout
  record = jax.jit(make_rollout(world.env, world.frame_fn, world.policy_fn, rollout.frames_per_iteration,
                                rollout.action_repeat))
  local = jax.tree.map(lambda x: x[0], (loop.env_state, loop.policy_state))
  rollout_s = benchmarking.median(benchmarking.time_calls(
      lambda: record(state.params, local[0], local[1], jax.random.key(1)), repeats=repeats))
  frames_per_call = rollout.num_envs // mesh.devices.size * rollout.frames_per_iteration

  # The full iteration as the training loop runs it: collect, sample, update (the program timed above).
  iteration = world.loop_programs(step, mesh, loop)
  holder = {"loop": loop}

  def call():
    holder["loop"], metrics = iteration(holder["loop"])
    return metrics

  iteration_s = benchmarking.median(benchmarking.time_calls(call, repeats=repeats))
  updates = rollout.updates_per_iteration
  return {
      "stage": stage, "preset": config.name, "devices": mesh.devices.size, "batch": batch,
      "num_envs": rollout.num_envs, "frames_per_iteration": rollout.num_envs * rollout.frames_per_iteration,
      "updates_per_iteration": updates, "iteration_ms": 1e3 * iteration_s,
      "train_samples_per_s": batch * updates / iteration_s,
      "update_ms": 1e3 * update_s, "update_gflop": flops / 1e9, "update_gflops_per_s": flops / update_s / 1e9,
      "update_peak_fraction": flops / update_s / peak,
      "loop_peak_fraction": flops * updates / iteration_s / peak,
      "rollout_ms": 1e3 * rollout_s, "rollout_frames_per_s": frames_per_call / rollout_s,
      "loop_frames_per_s": rollout.num_envs * rollout.frames_per_iteration / iteration_s,
  }


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_configs(parser, "cpu_2026a@xla,cpu,cpu_lowres",
                           " (NAME@xla: XLA's default compile options); ratios are to the first")
  config_flags.add_world(parser, None, " of every config")
  parser.add_argument("--stages", default="pretrain,imitation")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--devices", type=int)
  config_flags.add_set(parser, "rollout.num_envs=8", "overrides of every config")
  args = parser.parse_args(argv)
  specs = config_flags.preset_specs(args.configs)
  configs = [get_config(name, overrides=args.set, world=args.world) for _, name, _ in specs]
  labels = [label for label, _, _ in specs]  # as the rows name them
  stages = args.stages.split(",")
  peak_before = benchmarking.matmul_peak_flops()
  rows = [bench_stage(config, stage, args.repeats, peak_before, args.devices, options)
          for config, (_, _, options) in zip(configs, specs) for stage in stages]
  peak_after = benchmarking.matmul_peak_flops()
  print(f"fp32 matmul peak: {peak_before / 1e9:.1f} GFLOP/s before, {peak_after / 1e9:.1f} after "
        "(fractions use the first)")
  print("| preset | stage | batch | iteration ms | train samples/s | update ms | update GFLOP | GFLOP/s | of peak "
        "| loop of peak | rollout frames/s | rollout share |")
  print("|---|---|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    share = r["rollout_ms"] * r["devices"] / r["iteration_ms"] if r["devices"] == 1 else float("nan")
    print(f"| {r['preset']} | {r['stage']} | {r['batch']} | {r['iteration_ms']:.0f} | {r['train_samples_per_s']:.2f} | "
          f"{r['update_ms']:.0f} | {r['update_gflop']:.1f} | {r['update_gflops_per_s']:.1f} | "
          f"{100 * r['update_peak_fraction']:.1f} % | {100 * r['loop_peak_fraction']:.1f} % | "
          f"{r['rollout_frames_per_s']:.0f} | {100 * share:.0f} % |")
  if len(configs) > 1:
    base = {r["stage"]: r["train_samples_per_s"] for r in rows if r["preset"] == labels[0]}
    print(f"\ntrain samples/s side by side (median of {args.repeats} iterations each; ratio to {labels[0]}):")
    print("| stage | " + " | ".join(labels) + " | "
          + " | ".join(f"{label} / {labels[0]}" for label in labels[1:]) + " |")
    print("|---" * (2 * len(configs)) + "|")
    for stage in stages:
      rate = {r["preset"]: r["train_samples_per_s"] for r in rows if r["stage"] == stage}
      print(f"| {stage} | " + " | ".join(f"{rate[label]:.2f}" for label in labels) + " | " +
            " | ".join(f"{rate[label] / base[stage]:.1f}x" for label in labels[1:]) + " |")
  print(json.dumps({"peak_gflops": [peak_before / 1e9, peak_after / 1e9], "rows": rows}))


if __name__ == "__main__":
  jnp.zeros(())  # initialise the backend before timing
  main()
