"""Bootstrap 95 % intervals for a closed-loop run's scores, paired differences between mask ratios or two models.

    python -m experiments.results_ci results/cpu_fast_aug_imitation/results.json
    python -m experiments.results_ci RESULTS.json --agent model-run-600 --key rc --baseline 0
    python -m experiments.results_ci NEW.json --agent model-b-900 \
        --versus results/cpu_2026a_imitation/results.json:model-cpu_imitation-600

Reads the per-episode rows of `experiments.closed_loop`'s results.json and,
for each agent and mask ratio, prints the mean of `--key` (ds, rc or
penalty) with its percentile-bootstrap interval over the suite's routes
(each route the mean over its repeats), and the paired difference to the
`--baseline` ratio over the same routes and repeats (mfjax.eval.stats).
With `--versus FILE:AGENT` it prints instead, per mask ratio, both agents'
means and the paired difference (this run's agent minus FILE's) over the
routes both were scored on; the two must share the suite (tag and seed),
the world, the repeats and the ratio's routes. Markdown, to paste beside
the run's results.md.
"""

from __future__ import annotations

import argparse
import json

from mfjax.eval.report import episode_differences, read_agent_results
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


def versus_table(result: dict, name: str, other: dict, other_name: str, key: str, level: float, resamples: int) -> str:
  """Per mask ratio: both agents' means and mean(result - other) over shared routes, paired."""
  mismatch = episode_differences(result, other)
  if mismatch:
    raise ValueError(f"{name} and {other_name} were not scored on the same episodes: " + ", ".join(mismatch))
  mine, theirs = per_route(result["routes"], key), per_route(other["routes"], key)
  shared = [r for r in mine if r in theirs]
  if not shared:
    raise ValueError(f"{name} and {other_name} share no mask ratio ({sorted(mine)} vs {sorted(theirs)})")
  pct = f"{100 * level:g} %"
  lines = [f"| mask ratio | routes x repeats | {other_name} {key} [{pct} CI] | {name} {key} [{pct} CI] | "
           f"{name} minus {other_name} [{pct} CI, paired] |", "|---|---|---|---|---|"]
  for ratio in shared:
    a, b = theirs[ratio], mine[ratio]
    lines.append(f"| {ratio:g} | {len(b)} x {result['repeats']} | {mean_ci(a, level, resamples)} | "
                 f"{mean_ci(b, level, resamples)} | {paired_difference_ci(a, b, level, resamples)} |")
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
  parser.add_argument("--versus", metavar="FILE:AGENT",
                      help="compare --agent (one) with AGENT of another results.json, paired over shared routes")
  args = parser.parse_args(argv)
  with open(args.results) as f:
    results = json.load(f)
  agents = args.agent or list(results)
  missing = [a for a in agents if a not in results]
  if missing:
    parser.error(f"no agent {missing} in {args.results}; it holds {list(results)}")
  if args.versus is None:
    print(table(results, agents, args.key, args.baseline, args.level, args.resamples))
    return
  if len(agents) != 1:
    parser.error(f"--versus compares one agent: name it with --agent (this file holds {list(results)})")
  try:
    other_name, other = read_agent_results(args.versus)
    print(versus_table(results[agents[0]], agents[0], other, other_name, args.key, args.level, args.resamples))
  except ValueError as error:
    parser.error(str(error))


if __name__ == "__main__":
  main()
