"""Benchmark (not a test): what XLA CPU's optimisation level costs in compile time and buys in run time.

    python -m experiments.bench_compile_flags                       # tiny config, levels 0,1,3
    python -m experiments.bench_compile_flags --config cpu --set train.batch_size=8
    python -m experiments.bench_compile_flags --levels 0,1 --scan_steps 20 --repeats 3
    python -m experiments.bench_compile_flags --levels 0,1 --programs init,update --extra xla_cpu_use_fusion_emitters=false

For each backend optimisation level (`xla_backend_optimization_level`, LLVM's
-O level; XLA's default is 3), passed per program as `jax.jit(...,
compiler_options=...)` so that every level is measured side by side in one
process, it compiles and runs three programs of the preset's model:

- `init`: `create_train_state` (Flax's initialisers and the optimizer state),
- `update`: one imitation update (`make_update_fn`, as training runs it),
- `scan`: `--scan_steps` of those updates inside one `lax.scan`.

and prints compile seconds and the median run time over `--repeats` calls
(ms per update for `update` and `scan`). `--expensive_passes off` adds
`xla_llvm_disable_expensive_passes` to every level (the test suite's
setting). Each `--extra KEY=VALUE[,KEY=VALUE...]` adds a row per level and
program with those XLA debug options on top (values `true`/`false`, integers or
strings, as `compiler_options` takes them). This is how the test suite's flags
were chosen (tests/conftest.py: -O0 for one-shot programs, -O1 for long scans).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from mfjax.configs import get_config
from mfjax.models import build_model
from mfjax.train import create_train_state, init_train_state, make_optimizer, make_update_fn, synthetic_batch_fn

from . import config_flags


def _compile_and_time(fn, args, options, repeats):
  start = time.perf_counter()
  compiled = jax.jit(fn, compiler_options=options).lower(*args).compile()
  compile_s = time.perf_counter() - start
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - start)
  return compile_s, float(np.median(times))


def _parse_extra(text: str) -> dict:
  """'xla_a=false,xla_b=2' -> {'xla_a': False, 'xla_b': 2}: JSON values (true/false, numbers), else strings."""
  options = {}
  for item in filter(None, text.split(",")):
    key, sep, value = item.partition("=")
    if not sep or not key.startswith("xla_"):
      raise SystemExit(f"--extra wants xla_KEY=VALUE[,...], got {item!r}")
    try:
      options[key] = json.loads(value)
    except ValueError:
      options[key] = value
  return options


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  config_flags.add_config(parser, "tiny")
  config_flags.add_set(parser, "train.batch_size=8")
  parser.add_argument("--levels", default="0,1,3", help="comma-separated xla_backend_optimization_level values")
  parser.add_argument("--scan_steps", type=int, default=20)
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--expensive_passes", choices=("on", "off"), default="off")
  parser.add_argument("--programs", default="init,update,scan", help="which of init,update,scan to compile")
  parser.add_argument("--extra", action="append", default=[], help="xla_KEY=VALUE[,...]: another row set")
  args = parser.parse_args(argv)

  config = get_config(args.config, overrides=args.set)
  model = build_model(config)
  optimizer = make_optimizer(config.optimizer, 1000)
  inputs, labels = synthetic_batch_fn(config)(0)
  ids = np.arange(inputs.batch_size, dtype=np.int32)
  update = make_update_fn(model, optimizer, "imitation")
  state = create_train_state(model, optimizer, inputs, 0)

  def init_fn(inputs):
    return init_train_state(model, optimizer, inputs, jax.random.key(0))

  def scan_fn(state, inputs, labels):
    def body(state, _):
      state, metrics = update(state, inputs, labels, ids)
      return state, metrics["total"]
    return jax.lax.scan(body, state, None, length=args.scan_steps)

  print(f"{args.config} preset, batch {inputs.batch_size}, backend {jax.default_backend()}, "
        f"expensive LLVM passes {args.expensive_passes}, {args.repeats} repeats")
  extras = [{}] + [_parse_extra(text) for text in args.extra]
  wanted = set(args.programs.split(","))
  programs = [p for p in (("init", init_fn, (inputs,), 0),
                          ("update", lambda s, i, l: update(s, i, l, ids), (state, inputs, labels), 1),
                          ("scan", scan_fn, (state, inputs, labels), args.scan_steps)) if p[0] in wanted]
  print("| level | extra options | program | compile s | run ms (median) | ms per update |")
  print("|---|---|---|---|---|---|")
  for level in (int(x) for x in args.levels.split(",")):
    for extra in extras:
      options = {"xla_backend_optimization_level": level}
      if args.expensive_passes == "off":
        options["xla_llvm_disable_expensive_passes"] = True
      options.update(extra)
      label = ", ".join(f"{k}={v}" for k, v in extra.items()) or "-"
      for name, fn, fn_args, updates in programs:
        compile_s, run_s = _compile_and_time(fn, fn_args, options, args.repeats)
        per_update = f"{1000 * run_s / updates:.0f}" if updates else "-"
        print(f"| {level} | {label} | {name} | {compile_s:.1f} | {1000 * run_s:.0f} | {per_update} |", flush=True)


if __name__ == "__main__":
  main()
