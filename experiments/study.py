"""Run a study (a paper table as data, studies/<name>.toml) cell by cell, or report it from its results.

    python -m experiments.study --list                         # the studies and their cells
    python -m experiments.study main --dry_run                 # what would run, with each stage's overrides
    python -m experiments.study main                           # every unfinished cell, in file order
    python -m experiments.study main --rows maskfuser --seeds 0
    python -m experiments.study main --cells transfuser-s1
    python -m experiments.study main --report                  # results/main/REPORT.md + figures, from results alone
    python -m experiments.study main --report --readme README.md   # ... and README's tables of `main`

A cell (row x seed) trains its stages (runs/study/<study>/<cell>/, out of
git), evaluates them in closed loop and open loop, and writes
results/<study>/<cell>.json, small enough to commit. Each finished stage's
driving model and each finished damage mode's closed loop are kept in
results/<study>/<cell>/ (commit it too): on a machine without the runs, the
cell resumes from there. Rerunning skips finished cells and finished steps
of a cell, and resumes a killed training from its latest checkpoint. A stage
whose recipe (config, and pretraining for imitation) matches a stage another
cell of any study has finished is taken from that cell's run or stored model
instead of trained again. See mfjax/study and BUILD_NOTES "Studies".
"""

from __future__ import annotations

import argparse
import sys
import time

from . import config_flags


def _names(text: str) -> list[str]:
  return [x.strip() for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
  return [int(x) for x in _names(text)]


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("study", nargs="?", help="a study name (studies/<name>.toml) or a .toml path")
  parser.add_argument("--list", action="store_true", help="list the studies and their cells")
  parser.add_argument("--rows", type=_names, default=None, help="only these rows (comma-separated)")
  parser.add_argument("--seeds", type=_ints, default=None, help="only these seeds (comma-separated)")
  parser.add_argument("--cells", type=_names, default=None, help="only these cells, e.g. maskfuser-s0,expert")
  parser.add_argument("--report", action="store_true", help="build results/<study>/REPORT.md from the results")
  parser.add_argument("--readme", default=None, metavar="PATH",
                      help="with --report: also rebuild this study's tables in PATH (after `<!-- STUDY MODE -->` lines)")
  parser.add_argument("--dry_run", action="store_true", help="print the cells and their stages; run nothing")
  parser.add_argument("--runs_root", default="runs/study", help="where cells train (default runs/study)")
  parser.add_argument("--results_root", default="results", help="where cell records go (default results)")
  parser.add_argument("--progress", action="store_true", help="training progress bars")
  config_flags.add_compile_cache(parser)
  args = parser.parse_args(argv)

  from mfjax.study import load_study, record_path, study_names

  if args.list:
    for name in study_names():
      study = load_study(name)
      cells = study.cells()
      print(f"{name}: {study.description.strip().splitlines()[0] if study.description else ''}")
      print(f"  {len(cells)} cells: {', '.join(c.name for c in cells)}")
    return 0
  if not args.study:
    parser.error("name a study (or --list)")
  study = load_study(args.study)
  if args.readme and not args.report:
    parser.error("--readme goes with --report")
  if args.report:
    from mfjax.study import write_report

    report = write_report(study, args.results_root)
    print(report["markdown"])
    print(f"wrote {args.results_root}/{study.name}/REPORT.md and {len(report['figures'])} figures")
    if args.readme:
      import os

      from mfjax.study.report import refresh_tables

      with open(args.readme) as f:
        text = f.read()
      tmp = f"{args.readme}.partial"
      with open(tmp, "w") as f:
        f.write(refresh_tables(text, args.results_root, only=study.name))
      os.replace(tmp, args.readme)
      print(f"rebuilt {study.name}'s tables in {args.readme}")
    return 0
  cells = ([study.cell(n) for n in args.cells] if args.cells else study.cells(args.rows, args.seeds))
  if args.dry_run:
    import os

    from mfjax.study import CellRecordError
    from mfjax.study.cell import lent_runs, stored_progress

    for cell in cells:
      done = os.path.exists(record_path(study, cell, args.results_root))
      stored, agents = ([], []) if done else stored_progress(study, cell, args.results_root)
      print(f"{cell.name}: {'done' if done else 'to run'}"
            + (f" (closed loop stored for {', '.join(agents)})" if agents else ""))
      try:
        lent = {} if done else lent_runs(study, cell, args.runs_root, args.results_root)
      except CellRecordError as error:
        print(f"  refused: {error}")
        continue
      for stage in study.stage_steps(cell.row):
        source = (" (stored)" if stage in stored else f" (trained in {lent[stage][1]})" if stage in lent else "")
        print(f"  {stage}: --config {study.config} --variant {cell.row.variant} --set "
              + " ".join(study.overrides(cell.row, stage, cell.seed)) + source)
    return 0
  from mfjax import compile_cache
  from mfjax.study import run_cell

  compile_cache.enable(args.compile_cache)  # the cells of a row, and resumed sessions, compile the same programs
  for cell in cells:
    start = time.perf_counter()
    run_cell(study, cell, args.runs_root, args.results_root, progress=args.progress,
             log=lambda m: print(f"[{time.strftime('%H:%M:%S')}] {m}", flush=True))
    print(f"[{time.strftime('%H:%M:%S')}] {cell.name}: {time.perf_counter() - start:.0f} s in this process", flush=True)
  return 0


if __name__ == "__main__":
  from mfjax.errors import one_line_errors
  from mfjax.exceptions import NonFiniteError, RunLockedError, TrainingInterrupted
  from mfjax.study import CellRecordError

  sys.exit(one_line_errors(main, "python -m experiments.study",
                           expected=(CellRecordError, RunLockedError, NonFiniteError, TrainingInterrupted),
                           stopped=(TrainingInterrupted,)))
