"""Bootstrap 95 % intervals for a closed-loop run's scores, and paired differences between its mask ratios.

    python -m experiments.results_ci results/shipped_cpu_imitation/results.json
    python -m experiments.results_ci RESULTS.json --agent model-run-600 --key rc --baseline 0

Reads the per-episode rows of `experiments.closed_loop`'s results.json and,
for each agent and mask ratio, prints the mean of `--key` (ds, rc or
penalty) with its percentile-bootstrap interval over the suite's routes
(each route the mean over its repeats), and the paired difference to the
`--baseline` ratio over the same routes and repeats (mfjax.eval.stats).
Markdown, to paste beside the run's results.md.
"""

from __future__ import annotations

import argparse
import json

from mfjax.eval.stats import mean_ci, paired_difference_ci, per_route


def table(results: dict, agents: list[str], key: str, baseline: float, level: float, resamples: int) -> str:
  pct = f"{100 * level:g} %"
  lines = [f"| agent | mask ratio | routes x repeats | mean {key} [{pct} CI] | minus ratio {baseline:g} [{pct} CI, paired] |",
           "|---|---|---|---|---|"]
  for name in agents:
    result = results[name]
    by_ratio = per_route(result["routes"], key)
    base = by_ratio.get(float(baseline))
    for ratio, values in by_ratio.items():
      diff = "-" if base is None or ratio == float(baseline) else str(
          paired_difference_ci(base, values, level, resamples))
      lines.append(f"| {name} | {ratio:g} | {len(values)} x {result['repeats']} | "
                   f"{mean_ci(values, level, resamples)} | {diff} |")
  return "\n".join(lines)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("results", help="results.json of experiments.closed_loop")
  parser.add_argument("--agent", action="append", help="agent row name (default: every agent)")
  parser.add_argument("--key", default="ds", choices=("ds", "rc", "penalty"))
  parser.add_argument("--baseline", type=float, default=0.0, help="mask ratio the differences are taken to")
  parser.add_argument("--level", type=float, default=0.95)
  parser.add_argument("--resamples", type=int, default=10_000)
  args = parser.parse_args(argv)
  with open(args.results) as f:
    results = json.load(f)
  agents = args.agent or list(results)
  missing = [a for a in agents if a not in results]
  if missing:
    parser.error(f"no agent {missing} in {args.results}; it holds {list(results)}")
  print(table(results, agents, args.key, args.baseline, args.level, args.resamples))


if __name__ == "__main__":
  main()
