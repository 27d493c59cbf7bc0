"""Benchmark (not a test): where the test suite's time goes, per test and in all, from a compile report.

    MFJAX_TEST_COMPILE_REPORT=/tmp/report.jsonl python -m pytest -q
    python -m experiments.suite_report /tmp/report.jsonl --top 25

`tests/conftest.py` appends one JSON line per test to the report: its wall
time and what JAX measured while it ran (`trace_s`: Python tracing to jaxprs,
`lower_s`: jaxpr to StableHLO, `compile_s` and `compiles`: XLA compiles,
`cache_hits`: programs read back from the persistent cache, `programs`: the
name and seconds of each XLA compile of 0.5 s or more) and `cpu_s`, the CPU
seconds of the worker's threads and of the subprocesses it waited for. This
prints the slowest tests with those columns, the totals over the suite (each
worker's share, what share of the tests' time is compiling, what share is
running), and with `--programs N` the N program names whose compiles cost the most in all, with the test files
that compiled them. Subprocess tests show their wall time only (their
compiles happen in another process).
"""

from __future__ import annotations

import argparse
import collections
import json

COLUMNS = ("wall_s", "cpu_s", "trace_s", "lower_s", "compile_s", "compiles", "cache_hits")


def read_report(path: str) -> list[dict]:
  """The report's rows, one per test (the last row wins for a test that appears twice)."""
  rows = {}
  with open(path) as f:
    for number, line in enumerate(f, 1):
      try:
        row = json.loads(line)
      except json.JSONDecodeError as error:
        raise ValueError(f"{path}:{number} is not a JSON line: {error}") from None
      rows[row["test"]] = row
  return list(rows.values())


def format_report(rows: list[dict], top: int) -> str:
  """A table of the `top` slowest tests and one of the totals, as text."""
  rows = sorted(rows, key=lambda r: -r["wall_s"])
  header = (f"{'wall s':>8} {'cpu s':>7} {'trace s':>8} {'lower s':>8} {'compile s':>9} {'compiles':>8} "
            f"{'hits':>5}  test")
  lines = [header]
  for r in rows[:top]:
    lines.append(f"{r['wall_s']:8.1f} {r.get('cpu_s', 0):7.1f} {r.get('trace_s', 0):8.1f} {r.get('lower_s', 0):8.1f} "
                 f"{r.get('compile_s', 0):9.1f} {r.get('compiles', 0):8d} {r.get('cache_hits', 0):5d}  {r['test']}")
  totals = {c: sum(r.get(c, 0) for r in rows) for c in COLUMNS}
  wall = totals["wall_s"]
  lines.append("")
  lines.append(f"{len(rows)} tests, {wall:.0f} s of test time summed over workers")
  per_worker = collections.defaultdict(float)
  for r in rows:
    per_worker[r.get("worker", "main")] += r["wall_s"]
  if len(per_worker) > 1:  # how evenly the schedule split the work
    lines.append("  per worker: " + ", ".join(f"{w} {s:.0f} s" for w, s in sorted(per_worker.items())))
  for c in ("trace_s", "lower_s", "compile_s"):
    lines.append(f"  {c}: {totals[c]:.0f} s ({100 * totals[c] / max(wall, 1e-9):.0f} %)")
  if totals["cpu_s"]:  # reports written before the column have none
    cores = totals["cpu_s"] / max(wall, 1e-9)
    lines.append(f"  CPU: {totals['cpu_s']:.0f} s ({cores:.2f} cores busy on average per worker)")
  lines.append(f"  compiles: {totals['compiles']}, persistent-cache hits: {totals['cache_hits']}")
  return "\n".join(lines)


def format_programs(rows: list[dict], top: int) -> str:
  """The `top` program names by summed compile seconds: seconds, compiles, and the test files that compiled them."""
  seconds: dict = {}
  files: dict = {}
  for r in rows:
    for name, s in r.get("programs", []):
      seconds[name] = seconds.get(name, 0.0) + s
      by_file = files.setdefault(name, {})
      test_file = r["test"].split("::")[0]
      by_file[test_file] = by_file.get(test_file, 0) + 1
  lines = [f"{'compile s':>9} {'compiles':>8}  program  (test file: compiles)"]
  for name in sorted(seconds, key=lambda n: -seconds[n])[:top]:
    where = ", ".join(f"{f}: {n}" for f, n in sorted(files[name].items(), key=lambda kv: -kv[1]))
    lines.append(f"{seconds[name]:9.1f} {sum(files[name].values()):8d}  {name}  ({where})")
  return "\n".join(lines)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("report", help="the JSON-lines file that MFJAX_TEST_COMPILE_REPORT named")
  parser.add_argument("--top", type=int, default=25, help="how many of the slowest tests to list")
  parser.add_argument("--programs", type=int, default=0, help="how many of the costliest compiled programs to list")
  args = parser.parse_args(argv)
  rows = read_report(args.report)
  print(format_report(rows, args.top))
  if args.programs:
    print()
    print(format_programs(rows, args.programs))


if __name__ == "__main__":
  main()
