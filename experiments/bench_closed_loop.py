"""Closed-loop speed: sim-s per wall-s of a suite with the cpu-preset model, and where a decision's time goes.

    python -m experiments.bench_closed_loop                        # longset6, cpu world, cpu model, 4 mask ratios
    python -m experiments.bench_closed_loop --suite smoke --mask_ratios 0 --decisions 10

Random-init params (speed does not depend on the weights). Every part is
jitted on its own over the whole batch (mask ratios x repeats x routes):
sensors (camera + LiDAR), model (sensor damage + the network), controller
and sim (2 frames of PID + env.step), and the fused loop. Each is reported as
the median over --trials of the ms per decision. It also prints the
worst-case wall time of a full evaluation (every route timing out).
"""

from __future__ import annotations

import argparse


def main(argv=None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--suite", default="longset6")
  parser.add_argument("--world", default="cpu")
  parser.add_argument("--config", default="cpu", help="model preset")
  parser.add_argument("--variant", default="maskfuser")
  parser.add_argument("--mask_ratios", default="0,0.25,0.5,0.75")
  parser.add_argument("--repeats", type=int, default=1)
  parser.add_argument("--decisions", type=int, default=20, help="decisions per timed call")
  parser.add_argument("--trials", type=int, default=3)
  args = parser.parse_args(argv)

  import jax

  from mfjax.configs import get_config
  from mfjax.eval import get_suite, model_agent, time_split
  from mfjax.eval.closed_loop import worst_case_wall_s
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch

  config = get_config(args.config, args.variant)
  inputs, _ = random_batch(jax.random.key(0), config, batch_size=1)
  params = jax.jit(build_model(config).init)({"params": jax.random.key(1), "masking": jax.random.key(2)}, inputs)
  agent = model_agent(config, params)
  suite = get_suite(args.suite)
  ratios = [float(x) for x in args.mask_ratios.split(",")]
  split = time_split(agent, suite, ratios, args.repeats, args.world, decisions=args.decisions, trials=args.trials)
  print(f"devices {jax.devices()}  suite {suite.tag}  world {args.world}  model {args.config}/{args.variant}  "
        f"batch {split['batch']} (ratios {ratios} x repeats {args.repeats})")
  print(f"per decision ({split['decision_s']:.2f} s of sim), ms for the whole batch, median of {args.trials}:")
  for key in ("sensors_ms", "model_ms", "control_sim_ms"):
    print(f"  {key[:-3]:12s} {split[key]:8.1f} ms  ({100 * split['fraction'][key]:.0f} %)")
  print(f"  {'sum':12s} {split['parts_sum_ms']:8.1f} ms;  fused loop {split['fused_ms']:.1f} ms "
        f"({split['per_route_ms']:.1f} ms per route)")
  print(f"sim-s per wall-s (all envs): {split['env_sim_s_per_wall_s']:.2f}")
  worst = worst_case_wall_s(suite, args.world, len(ratios), args.repeats, split["per_route_ms"], split["decision_s"])
  print(f"worst case (every route times out): {worst / 60:.1f} min")
  return split


if __name__ == "__main__":
  main()
