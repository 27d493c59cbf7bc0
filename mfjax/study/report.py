"""A study's tables and figures, from its committed cell records alone (`results/<study>/*.json`).

    report = build_report(study, records)        # {'markdown': ..., 'figures': [...]}
    write_report(study, "results")               # results/<study>/REPORT.md and figures/*.png
    readme = refresh_tables(readme, "results")   # the tables after `<!-- STUDY MODE -->` lines, rebuilt

What it shows, per damage mode of the study:
- **Beside the paper**: one line per row, its mean DS and its difference
  from the reference per mask ratio, with the paper's numbers in
  parentheses (`summary_table`), for the README.
- **Driving score** per row and mask ratio: the mean over training seeds of
  each seed's DS (every route and repeat), the std over seeds (n = seeds;
  "-" for one seed), and a 95 % interval from the two-level bootstrap of
  `mfjax.eval.stats.seeds_routes_mean_ci` (routes, then seeds). RC and IS
  beside it, and the paper's DS under the modes that read its masking
  ratio (`PAPER_READINGS`).
- **Differences** of every row from the study's `reference` row, paired over
  the shared routes: `seeds_routes_difference_ci`, with the paper's
  difference (`Row.paper_difference`) under the modes that read its masking
  ratio. With one seed per row an interval covers the route and traffic
  noise only, never the spread between training runs; the table says how
  many seeds each side has.
- **What damage costs** (for a study with ratios above 0): each row's DS
  at ratio r minus its DS at 0, paired over routes *and* seeds (the same
  trained model at both ratios), with the share of the score kept, and
  that change minus the reference row's: the paper's "keeps more of its
  score" question, apart from which row drives better undamaged. First
  one line per row beside the paper's (`change_summary_table`), then at
  length.
- The **open-loop proxy** per row and ratio (mean +- std over seeds).
- **Complexity** (where `results/complexity/<preset>.json` is committed and
  the rows span two networks or more): each row's undamaged DS beside its
  driving network's parameters, GFLOP per frame and latency, at the study's
  preset and the paper's (`mfjax.study.complexity`), drawn as the paper's
  Fig. "pvp".
- Figures: DS against the mask ratio with the 95 % intervals as error bars;
  every row's difference from the reference row with its interval and the
  paper's difference beside it (a forest plot); the training losses of
  every row per stage (each seed thin, the mean over seeds thick), which
  for a study whose rows differ in the pretraining mask ratio is the
  paper's mask-ratio convergence figure.
"""

from __future__ import annotations

import glob
import os
import re
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np

from mfjax.eval import stats
from mfjax.study.cell import read_record
from mfjax.study.complexity import NOTES_START, complexity_table, load_complexity, plot_complexity
from mfjax.study.spec import STAGES, Row, Study, load_study

OPEN_LOOP_METRICS = ("waypoint_l1_m", "bev_miou", "semantics_miou", "depth_l1_m")  # mfjax.eval.open_loop's
DS_RANGE = (0.0, 100.0)  # a driving score's range: the seed-spread correction is clipped to it
# The damage modes that read the paper's Table II "masking ratio" (BUILD_NOTES "Damage modes": input patches or MAE
# tokens); its DS are shown beside ours under these only (the paper has no camera-drop or LiDAR-drop scores).
PAPER_READINGS = ("patch", "token")
CURVE_TERMS = 6  # loss terms drawn per stage, in this order of preference
_PREFERRED_TERMS = ("total", "waypoints", "reconstruction_image", "reconstruction_lidar", "bev", "semantics", "depth",
                    "detection_heatmap")


def load_records(study: Study, results_root: str = "results") -> list[dict]:
  """Every cell record of the study under results_root/<study>/, checked; ValueError names a stray one."""
  records = [read_record(p) for p in sorted(glob.glob(os.path.join(results_root, study.name, "*.json")))]
  names = {c.name for c in study.cells()}
  for r in records:
    if r["study"] != study.name or r["cell"] not in names:
      raise ValueError(f"results/{study.name}/{r['cell']}.json is not a cell of study {study.name!r} as it is now "
                       f"(its cells: {sorted(names)})")
    changed = recipe_differences(study, r)
    if changed:
      raise ValueError(f"results/{study.name}/{r['cell']}.json was made with another recipe than "
                       f"studies/{study.name}.toml holds now ({'; '.join(changed)}); move it away or restore the file")
  return records


_RECIPE_ROW_FIELDS = ("variant", "pretrain", "set", "pretrain_set", "imitation_set", "finetune_steps", "finetune_set")


def recipe_differences(study: Study, record: dict) -> list[str]:
  """What of a cell's recipe (budget, preset, overrides, evaluation, the row's training fields) the study file
  now says otherwise than the record, as 'field: record -> now'."""
  import dataclasses
  import json

  row = study.row(record["row"])
  spec = record["spec"]
  defaults = {f.name: f.default for f in dataclasses.fields(Row)}  # a field a record predates had its default
  now = {"config": study.config, "budget": study.stage_steps(row), "set": list(study.set),
         "evaluation": json.loads(json.dumps(dataclasses.asdict(study.evaluation))),
         **{f"row.{k}": json.loads(json.dumps(getattr(row, k))) for k in _RECIPE_ROW_FIELDS}}
  then = {"config": spec["config"], "budget": spec["budget"], "set": spec["set"], "evaluation": spec["evaluation"],
          **{f"row.{k}": spec["row"].get(k, json.loads(json.dumps(defaults[k]))) for k in _RECIPE_ROW_FIELDS}}
  return [f"{k}: {then[k]!r} -> {now[k]!r}" for k in now if then[k] != now[k]]


def _by_row(records: Sequence[dict]) -> dict[str, list[dict]]:
  rows = defaultdict(list)
  for r in records:
    rows[r["row"]].append(r)
  for row in rows.values():
    row.sort(key=lambda r: -1 if r["seed"] is None else r["seed"])
  return rows


def _modes(record: dict, mode: str) -> Optional[dict]:
  """The closed-loop result of `mode` (the expert's one result serves every mode)."""
  closed = record["closed_loop"]
  return closed.get(mode) or (closed.get("none") if record["seed"] is None else None)


def route_matrix(records: Sequence[dict], mode: str, ratio: float, key: str = "ds") -> Optional[np.ndarray]:
  """[seeds, routes] of each record's per-route `key` (mean over repeats) at `ratio`, or None if none has it."""
  out = []
  for r in records:
    result = _modes(r, mode)
    if result is None:
      continue
    by_ratio = stats.per_route(result["routes"], key)
    if float(ratio) in by_ratio:
      out.append(by_ratio[float(ratio)])
  if not out:
    return None
  if len({len(x) for x in out}) != 1:
    raise ValueError(f"{mode} r={ratio}: the seeds of one row hold different numbers of routes")
  return np.stack(out)


def _ratios(study: Study, row_records: Sequence[dict]) -> list[float]:
  return [0.0] if row_records and row_records[0]["seed"] is None else list(study.evaluation.mask_ratios)


def _fmt_std(x: np.ndarray) -> str:
  return f"{x.std(ddof=1):.1f}" if len(x) > 1 else "-"


def _seed_values(records: Sequence[dict], mode: str, ratio: float, key: str) -> list[tuple[Optional[int], float]]:
  """(seed, summary `key`) of each record that has `mode` at `ratio`, in the records' order."""
  out = []
  for r in records:
    result = _modes(r, mode)
    if result is not None and str(float(ratio)) in result["summary"]:
      out.append((r["seed"], result["summary"][str(float(ratio))][key]))
  return out


def _seed_means(records: Sequence[dict], mode: str, ratio: float, key: str) -> np.ndarray:
  """[records with `mode` at `ratio`] their summary `key`, in the records' order."""
  return np.asarray([value for _, value in _seed_values(records, mode, ratio, key)], np.float64)


def _per_seed(records: Sequence[dict], mode: str, ratio: float) -> str:
  """Each seed's DS, "s0 82.8, s1 62.2", in the records' order (`_by_row`'s: by seed); "-" for the expert's record."""
  values = _seed_values(records, mode, ratio, "ds")
  if not values or values[0][0] is None:
    return "-"
  return ", ".join(f"s{seed} {ds:.1f}" for seed, ds in values)


def summary_table(study: Study, records: Sequence[dict], mode: str,
                  differences: Optional[list["Difference"]] = None) -> str:
  """One line per row: its seeds, and per mask ratio its mean DS over seeds and its difference from the reference
  row with the 95 % interval (the tables below), each with the paper's number in parentheses where it has one (its
  DS, or its difference: `Row.paper_difference`). The table to set beside the paper's."""
  rows = _by_row(records)
  ref = study.reference if study.reference in rows else ""
  if differences is None:
    differences = ds_differences(study, records, mode)
  differences = {(spec.name, ratio): ci for spec, ratio, _, _, ci in differences}
  ratios = list(study.evaluation.mask_ratios)
  reads_paper = mode in PAPER_READINGS
  columns = [c for r in ratios for c in [f"DS r={r:g}"] + ([f"minus {ref} r={r:g}"] if ref else [])]
  lines = ["| row | paper | seeds | " + " | ".join(columns) + " |", "|---|---|---|" + "---|" * len(columns)]
  for spec in study.rows:
    recs = rows.get(spec.name)
    if not recs:
      continue
    matrices = [route_matrix(recs, mode, r) if r in _ratios(study, recs) else None for r in ratios]
    if all(m is None for m in matrices):
      continue  # not evaluated under this mode (token masking without joint tokens)
    seeds = "-" if recs[0]["seed"] is None else str(len(recs))
    cells = []
    for ratio, matrix in zip(ratios, matrices):
      paper = spec.paper_score(ratio) if reads_paper else None
      cells.append("-" if matrix is None else
                   f"{_seed_means(recs, mode, ratio, 'ds').mean():.1f}" + ("" if paper is None else f" ({paper:.2f})"))
      if ref:
        ci = differences.get((spec.name, ratio))
        paper = spec.paper_difference(study.row(ref), ratio) if reads_paper and spec.name != ref else None
        cells.append("-" if ci is None else _interval_cell(ci, paper))
    lines.append(f"| {spec.name} | {spec.paper} | {seeds} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def driving_table(study: Study, records: Sequence[dict], mode: str) -> str:
  rows = _by_row(records)
  lines = ["| row | paper | seeds | mask ratio | DS mean | DS std (seeds) | DS per seed | DS 95 % CI | RC | IS | "
           "paper's DS (CARLA) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
  for spec in study.rows:
    recs = rows.get(spec.name, [])
    if not recs:
      lines.append(f"| {spec.name} | {spec.paper} | 0 | - | not run | | | | | | |")
      continue
    for ratio in _ratios(study, recs):
      matrix = route_matrix(recs, mode, ratio)
      if matrix is None:
        continue
      ds, rc, is_ = (_seed_means(recs, mode, ratio, k) for k in ("ds", "rc", "penalty"))
      ci = stats.seeds_routes_mean_ci(matrix, bounds=DS_RANGE)
      paper = spec.paper_score(ratio) if mode in PAPER_READINGS else None
      lines.append(f"| {spec.name} | {spec.paper} | {len(ds)} | {ratio:g} | {ds.mean():.1f} | {_fmt_std(ds)} | "
                   f"{_per_seed(recs, mode, ratio)} | [{ci.low:.1f}, {ci.high:.1f}] | {rc.mean():.1f} | {is_.mean():.3f} | "
                   + ("-" if paper is None else f"{paper:.2f}") + " |")
  return "\n".join(lines)


def difference_table(study: Study, records: Sequence[dict], mode: str,
                     differences: Optional[list["Difference"]] = None) -> str:
  rows = _by_row(records)
  ref = study.reference
  if not ref or ref not in rows:
    return f"(no differences: the reference row {ref!r} has no results)"
  lines = [f"| row minus {ref} | mask ratio | seeds (row / {ref}) | DS difference | 95 % CI | routes | "
           "paper's ΔDS (CARLA) |",
           "|---|---|---|---|---|---|---|"]
  if differences is None:
    differences = ds_differences(study, records, mode)
  for spec, ratio, n_row, n_ref, ci in differences:
    paper = spec.paper_difference(study.row(ref), ratio) if mode in PAPER_READINGS else None
    lines.append(_difference_line(spec, ratio, n_row, n_ref, ci) + (" - |" if paper is None else f" {paper:+.2f} |"))
  return "\n".join(lines)


Difference = tuple[Row, float, int, int, stats.Interval]  # row, ratio, its seeds, the reference's, the interval


def ds_differences(study: Study, records: Sequence[dict], mode: str) -> list[Difference]:
  """(row, ratio, its seeds, the reference's seeds, the DS difference's interval) of every row but the reference,
  paired over routes (`seeds_routes_difference_ci`); [] when the reference row has no results."""
  rows = _by_row(records)
  if not study.reference or study.reference not in rows:
    return []
  return _reference_differences(study, rows, lambda recs: _ratios(study, recs),
                                lambda recs, ratio: route_matrix(recs, mode, ratio), DS_RANGE)


def _difference_line(spec: Row, ratio: float, n_row: int, n_ref: int, ci: stats.Interval) -> str:
  return f"| {spec.name} | {ratio:g} | {n_row} / {n_ref} | {ci.mean:+.1f} | [{ci.low:+.1f}, {ci.high:+.1f}] | {ci.n} |"


def _reference_differences(study: Study, rows: dict[str, list[dict]], ratios_of: Callable, matrix: Callable,
                           bounds: tuple[float, float]) -> list[Difference]:
  """Each row's `matrix(records, ratio)` minus the reference row's, per ratio of `ratios_of(records)`, in study
  order: (row, ratio, the row's seeds, the reference's seeds, the two-level interval: routes paired, seeds drawn
  per row)."""
  ref = rows[study.reference]
  out = []
  for spec in study.rows:
    if spec.name == study.reference or spec.name not in rows:
      continue
    for ratio in ratios_of(rows[spec.name]):
      a, b = matrix(ref, ratio), matrix(rows[spec.name], ratio)
      if a is None or b is None:
        continue
      out.append((spec, ratio, len(b), len(a), stats.seeds_routes_difference_ci(a, b, bounds=bounds)))
  return out


CHANGE_RANGE = (-100.0, 100.0)  # a difference of two driving scores' range


def damage_change_matrix(records: Sequence[dict], mode: str, ratio: float) -> Optional[np.ndarray]:
  """[seeds, routes] of each seed's per-route DS at `ratio` minus its DS at 0 (means over repeats), or None."""
  at_ratio, at_zero = route_matrix(records, mode, ratio), route_matrix(records, mode, 0.0)
  if at_ratio is None or at_zero is None:
    return None
  if at_ratio.shape != at_zero.shape:
    raise ValueError(f"{mode}: a seed has DS at r={ratio} but not at r=0 (or other routes)")
  return at_ratio - at_zero


Changes = dict[tuple[str, float], tuple[int, stats.Interval]]  # (row, ratio) -> its seeds, the change's interval


def damage_changes(study: Study, records: Sequence[dict], mode: str) -> Changes:
  """{(row, ratio): (its seeds, the interval of what damage costs it)} for every trained row and mask ratio above 0:
  DS at r minus DS at 0, paired over routes and seeds (`damage_change_matrix`, `seeds_routes_mean_ci`)."""
  ratios = [r for r in study.evaluation.mask_ratios if r > 0]
  out = {}
  for name, recs in _by_row(records).items():
    if recs[0]["seed"] is None:
      continue
    for ratio in ratios:
      change = damage_change_matrix(recs, mode, ratio)
      if change is not None:
        out[(name, ratio)] = (len(change), stats.seeds_routes_mean_ci(change, bounds=CHANGE_RANGE))
  return out


def change_differences(study: Study, records: Sequence[dict], mode: str) -> list[Difference]:
  """Each trained row's damage change minus the reference row's, per mask ratio above 0 (routes paired, seeds drawn
  per row), as `ds_differences` gives DS differences; [] when the reference row has no results."""
  ratios = [r for r in study.evaluation.mask_ratios if r > 0]
  rows = _by_row(records)
  if not study.reference or study.reference not in rows:
    return []
  return _reference_differences(study, rows, lambda recs: [] if recs[0]["seed"] is None else ratios,
                                lambda recs, ratio: damage_change_matrix(recs, mode, ratio), CHANGE_RANGE)


def damage_tables(study: Study, records: Sequence[dict], mode: str,
                  changes: Optional[Changes] = None, differences: Optional[list[Difference]] = None) -> Optional[str]:
  """What damage costs each row (DS at r minus DS at 0, paired over routes and seeds; the share kept) and how that
  change compares with the reference row's (paired over routes, seeds drawn per row); None without ratios > 0.

  `changes` (`damage_changes`) and `differences` (`change_differences`) are computed here when not given."""
  ratios = [r for r in study.evaluation.mask_ratios if r > 0]
  rows = _by_row(records)
  if not ratios:
    return None
  if changes is None:
    changes = damage_changes(study, records, mode)
  lines = ["| row | seeds | mask ratio | DS at 0 | DS at r | change (r minus 0) | 95 % CI | share kept |",
           "|---|---|---|---|---|---|---|---|"]
  for spec in study.rows:
    recs = rows.get(spec.name, [])
    for ratio in ratios:
      if (spec.name, ratio) not in changes:
        continue
      seeds, ci = changes[(spec.name, ratio)]
      zero, damaged = route_matrix(recs, mode, 0.0).mean(), route_matrix(recs, mode, ratio).mean()
      kept = "-" if zero <= 0 else f"{100.0 * damaged / zero:.0f} %"
      lines.append(f"| {spec.name} | {seeds} | {ratio:g} | {zero:.1f} | {damaged:.1f} | {ci.mean:+.1f} | "
                   f"[{ci.low:+.1f}, {ci.high:+.1f}] | {kept} |")
  ref = study.reference
  if ref in rows:
    if differences is None:
      differences = change_differences(study, records, mode)
    lines += ["", f"| row's change minus {ref}'s | mask ratio | seeds (row / {ref}) | difference | 95 % CI | routes |",
              "|---|---|---|---|---|---|"]
    lines += [_difference_line(*d) for d in differences]
  return "\n".join(lines)


def _paper_change(spec: Row, ratio: float) -> Optional[float]:
  """The paper's DS of a row at `ratio` minus its DS at 0, where it gives both."""
  damaged, zero = spec.paper_score(ratio), spec.paper_score(0.0)
  return None if damaged is None or zero is None else damaged - zero


def change_summary_table(study: Study, records: Sequence[dict], mode: str, changes: Optional[Changes] = None,
                         differences: Optional[list[Difference]] = None) -> Optional[str]:
  """One line per trained row: per mask ratio above 0, what damage costs it (DS at r minus DS at 0, paired over
  routes and seeds) and that change minus the reference row's, each with its 95 % interval and the paper's
  number in parentheses where it gives both scores (`damage_tables` has them at length). None without ratios > 0.

  `changes` (`damage_changes`) and `differences` (`change_differences`) are computed here when not given."""
  ratios = [r for r in study.evaluation.mask_ratios if r > 0]
  if not ratios:
    return None
  rows = _by_row(records)
  ref = study.reference if study.reference in rows else ""
  if changes is None:
    changes = damage_changes(study, records, mode)
  if differences is None:
    differences = change_differences(study, records, mode)
  relative = {(spec.name, ratio): ci for spec, ratio, _, _, ci in differences}
  reads_paper = mode in PAPER_READINGS
  columns = [c for r in ratios for c in [f"change r={r:g}"] + ([f"minus {ref}'s r={r:g}"] if ref else [])]
  lines = ["| row | seeds | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
  for spec in study.rows:
    recs = rows.get(spec.name, [])
    if not any((spec.name, r) in changes for r in ratios):
      continue
    cells = []
    for ratio in ratios:
      paper = _paper_change(spec, ratio) if reads_paper else None
      own = changes.get((spec.name, ratio))
      cells.append("-" if own is None else _interval_cell(own[1], paper))
      if ref:
        theirs = _paper_change(study.row(ref), ratio) if reads_paper and spec.name != ref else None
        paper = None if paper is None or theirs is None else paper - theirs
        ci = relative.get((spec.name, ratio))
        cells.append("-" if ci is None else _interval_cell(ci, paper))
    lines.append(f"| {spec.name} | {len(recs)} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _interval_cell(ci: stats.Interval, paper: Optional[float]) -> str:
  """'+1.2 [-3.4, +5.6]', with ' (+0.78)' for the paper's number where there is one."""
  return f"{ci.mean:+.1f} [{ci.low:+.1f}, {ci.high:+.1f}]" + ("" if paper is None else f" ({paper:+.2f})")


def open_loop_table(study: Study, records: Sequence[dict], mode: str) -> Optional[str]:
  rows = _by_row(records)
  found = [(spec, rows[spec.name]) for spec in study.rows
           if spec.name in rows and any((r.get("open_loop") or {}).get(mode) for r in rows[spec.name])]
  if not found:
    return None
  metrics = None
  lines = []
  for spec, recs in found:
    per_seed = [r["open_loop"][mode] for r in recs if (r.get("open_loop") or {}).get(mode)]
    for ratio in study.evaluation.mask_ratios:
      entries = [p[str(float(ratio))] for p in per_seed if str(float(ratio)) in p]
      if not entries:
        continue
      if metrics is None:
        metrics = [k for k in OPEN_LOOP_METRICS if k in entries[0]]
        lines += ["| row | seeds | mask ratio | " + " | ".join(metrics) + " |", "|---|---|---|" + "---|" * len(metrics)]
      cells = []
      for m in metrics:
        x = np.asarray([np.nan if e[m] is None else e[m] for e in entries], np.float64)
        cells.append(f"{x.mean():.3f}" + (f" +- {x.std(ddof=1):.3f}" if len(x) > 1 else ""))
      lines.append(f"| {spec.name} | {len(entries)} | {ratio:g} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def plot_ds_vs_ratio(study: Study, records: Sequence[dict], mode: str, path: str) -> str:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = _by_row(records)
  fig, ax = plt.subplots(figsize=(6.4, 4.2))
  for k, spec in enumerate(study.rows):
    recs = rows.get(spec.name)
    if not recs:
      continue
    if recs[0]["seed"] is None:
      m = route_matrix(recs, mode, 0.0)
      if m is not None:
        ax.axhline(m.mean(), color="gray", linestyle="--", linewidth=1, label=f"{spec.name} (r = 0)")
      continue
    xs, ys, lo, hi = [], [], [], []
    for ratio in study.evaluation.mask_ratios:
      m = route_matrix(recs, mode, ratio)
      if m is None:
        continue
      ci = stats.seeds_routes_mean_ci(m, bounds=DS_RANGE)
      xs.append(ratio), ys.append(ci.mean), lo.append(ci.mean - ci.low), hi.append(ci.high - ci.mean)
    n = len(recs)
    ax.errorbar(np.asarray(xs) + 0.006 * (k - len(study.rows) / 2), ys, yerr=[lo, hi], marker="o", capsize=3,
                label=f"{spec.name} ({n} seed{'s' if n > 1 else ''})")
  ax.set_xlabel(f"mask ratio ({mode} damage)")
  ax.set_ylabel("driving score")
  ax.set_title(f"study {study.name}: DS vs damage, 95 % bootstrap CI (routes x seeds)", fontsize=9)
  ax.set_ylim(0, 105)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def plot_differences(study: Study, records: Sequence[dict], mode: str, path: str,
                     differences: Optional[list["Difference"]] = None) -> Optional[str]:
  """Each row's DS minus the reference row's per mask ratio, with its 95 % interval (`ds_differences`), and the
  paper's difference where it gives one (`Row.paper_difference`, under PAPER_READINGS): a forest plot, one line per
  row in study order. Hollow markers: rows with one seed (anecdotes). None without differences."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  found = ds_differences(study, records, mode) if differences is None else differences
  if not found:
    return None
  names = [spec.name for spec in study.rows if any(d[0].name == spec.name for d in found)]
  ratios = sorted({d[1] for d in found})
  colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  step = 0.6 / max(len(ratios), 1)
  height = 1.7 + 0.42 * len(names)
  fig, ax = plt.subplots(figsize=(6.8, height))
  ax.axvline(0.0, color="black", linewidth=0.8)
  paper_shown = False
  for spec, ratio, n_row, n_ref, ci in found:
    k = ratios.index(ratio)
    y = names.index(spec.name) + step * (k - (len(ratios) - 1) / 2)
    colour = colours[k % len(colours)]
    ax.errorbar([ci.mean], [y], xerr=[[ci.mean - ci.low], [ci.high - ci.mean]], color=colour, marker="o", capsize=2.5,
                markerfacecolor=colour if n_row > 1 else "white", linewidth=1.2)
    paper = spec.paper_difference(study.row(study.reference), ratio) if mode in PAPER_READINGS else None
    if paper is not None:
      ax.plot([paper], [y], marker="x", color="black", markersize=7, linestyle="none")
      paper_shown = True
  handles = [plt.Line2D([], [], color=colours[k % len(colours)], marker="o", label=f"r = {r:g}")
             for k, r in enumerate(ratios)]
  handles.append(plt.Line2D([], [], color="gray", marker="o", markerfacecolor="white", linestyle="none",
                            label="hollow: one seed"))
  if paper_shown:
    handles.append(plt.Line2D([], [], color="black", marker="x", linestyle="none", label="the paper (CARLA)"))
  seeds = {d[0].name: d[2] for d in found}
  ax.set_yticks(range(len(names)), [f"{n} ({seeds[n]} seed{'s' if seeds[n] > 1 else ''})" for n in names], fontsize=8)
  ax.invert_yaxis()
  ax.set_xlabel(f"DS minus {study.reference}'s ({found[0][3]} seeds), paired over routes; 95 % CI")
  ax.set_title(f"study {study.name}: differences from {study.reference} ({mode} damage)", fontsize=9)
  ax.grid(axis="x", alpha=0.3)
  fig.legend(handles=handles, fontsize=7, loc="lower center", ncol=len(handles), frameon=False)
  fig.tight_layout(rect=(0.0, 0.3 / height, 1.0, 1.0))  # the legend's strip at the bottom
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def _terms(curves: Sequence[Sequence[dict]]) -> list[str]:
  """The loss terms logged in `curves` with a positive value somewhere, at most CURVE_TERMS, total first."""
  logged = {k for curve in curves for row in curve for k, v in row.items() if isinstance(v, (int, float)) and v > 0}
  return [k for k in _PREFERRED_TERMS if k in logged][:CURVE_TERMS]


def plot_training(study: Study, records: Sequence[dict], stage: str, path: str) -> Optional[str]:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = _by_row(records)
  curves = {name: [r["training"][stage] for r in recs if r.get("training", {}).get(stage)] for name, recs in rows.items()}
  curves = {k: v for k, v in curves.items() if v}
  if not curves:
    return None
  terms = _terms([c for v in curves.values() for c in v])
  cols = min(3, len(terms))
  fig, axes = plt.subplots(-(-len(terms) // cols), cols, figsize=(4.2 * cols, 3.0 * -(-len(terms) // cols)), squeeze=False)
  colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  for t, term in enumerate(terms):
    ax = axes[t // cols, t % cols]
    for k, (name, runs) in enumerate(curves.items()):
      colour = colours[k % len(colours)]
      series = [(np.array([r["step"] for r in c if term in r]), np.array([r[term] for r in c if term in r])) for c in runs]
      if len(series) == 1:  # one seed: its curve is the mean
        ax.plot(*series[0], color=colour, linewidth=1.8, label=name)
        continue
      for steps, values in series:
        ax.plot(steps, values, color=colour, linewidth=0.6, alpha=0.5)
      if len(series) > 1 and len({len(s) for s, _ in series}) == 1 and len(series[0][0]):
        ax.plot(series[0][0], np.mean([v for _, v in series], axis=0), color=colour, linewidth=1.8, label=name)
      else:
        ax.plot([], [], color=colour, label=name)
    ax.set_title(term, fontsize=9)
    if all(r[term] > 0 for c in (c for v in curves.values() for c in v) for r in c if term in r):
      ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
  for t in range(len(terms), axes.size):
    axes.flat[t].axis("off")
  axes[0, 0].legend(fontsize=7)
  fig.suptitle(f"study {study.name}: {stage} losses (thin: each seed; thick: mean over seeds)", fontsize=10)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
  return path


def undamaged_scores(study: Study, records: Sequence[dict], mode: str) -> dict[str, tuple[int, float, stats.Interval]]:
  """{row: (seeds, mean DS over seeds, 95 % interval)} of every trained row with results at ratio 0 under `mode`:
  the numbers of `driving_table`'s ratio-0 line."""
  out = {}
  for name, recs in _by_row(records).items():
    matrix = route_matrix(recs, mode, 0.0)
    if recs[0]["seed"] is None or matrix is None:
      continue
    out[name] = (len(matrix), float(_seed_means(recs, mode, 0.0, "ds").mean()),
                 stats.seeds_routes_mean_ci(matrix, bounds=DS_RANGE))
  return out


def complexity_mode(study: Study) -> Optional[str]:
  """The damage mode whose ratio 0 is the undamaged drive (the first that is not a sensor drop), or None."""
  return next((m for m in study.evaluation.damage if not m.endswith("_drop")), None)


def build_report(study: Study, records: Sequence[dict], figures_dir: Optional[str] = None,
                 complexity: Optional[dict[str, dict]] = None) -> dict:
  """{'markdown': the report, 'figures': PNG paths} (figures only when `figures_dir` is given).

  `complexity` ({preset: record}, `complexity.load_complexity`) adds the rows' sizes and speed beside their
  undamaged DS, where it holds the study's preset and the rows span two networks or more."""
  rows = _by_row(records)
  done = sum(len(v) for v in rows.values())
  lines = [f"# Study `{study.name}`", "", study.description.strip(), "",
           f"Preset `{study.config}`; budget {study.pretrain_steps} pretraining + {study.imitation_steps} imitation "
           f"steps per row (rows without pretraining: {study.pretrain_steps + study.imitation_steps} imitation steps); "
           f"closed loop on `{study.evaluation.suite}` in the `{study.evaluation.world}` world, "
           f"{study.evaluation.repeats} repeats, mask ratios {list(study.evaluation.mask_ratios)}. "
           f"Cells finished: {done} of {len(study.cells())}.", ""]
  machines = sorted({(r["provenance"]["machine"]["cpu"], r["provenance"]["machine"]["device"]) for r in records})
  commits = sorted({(r["provenance"]["git_commit"] or "?")[:10] for r in records})
  lines += [f"Machines: {'; '.join(f'{c} ({d})' for c, d in machines) or '-'}. Commits: {', '.join(commits) or '-'}.", ""]
  if any(len([r for r in recs if r["seed"] is not None]) == 1 for recs in rows.values()):
    lines += ["Rows with one seed are anecdotes: their intervals cover route and traffic noise, not the spread "
              "between training runs.", ""]
  figures = []
  if figures_dir:
    os.makedirs(figures_dir, exist_ok=True)
  for mode in study.evaluation.damage:
    differences = ds_differences(study, records, mode)  # one bootstrap for the tables and the figure
    lines += [f"## Damage `{mode}`", "", "### Beside the paper", "",
              "Mean DS over seeds, and the difference from the reference row with its 95 % interval (the tables "
              "below); in parentheses the paper's DS or difference (CARLA) where it gives one.", "",
              summary_table(study, records, mode, differences), "",
              "### Driving score", "", driving_table(study, records, mode), "",
              "### Paired differences", "", difference_table(study, records, mode, differences), ""]
    changes, change_diffs = damage_changes(study, records, mode), change_differences(study, records, mode)
    kept = damage_tables(study, records, mode, changes, change_diffs)  # one bootstrap for both tables
    if kept and records:
      lines += ["### What damage costs", "",
                "Beside the paper: each row's DS at r minus its DS at 0, and that change minus "
                f"{study.reference}'s, with 95 % intervals; in parentheses the paper's, where it gives both scores.",
                "", change_summary_table(study, records, mode, changes, change_diffs), "",
                "At length: each row's DS at a mask ratio minus its DS at 0, paired over routes and seeds (the same "
                f"trained model at both ratios), and the share of its score it keeps; below, that change minus "
                f"{study.reference}'s, where above 0 means the row loses less."
                + (" Under a sensor drop, ratio 0 is the drop alone and r blanks the other sensor's patches."
                   if mode.endswith("_drop") else ""), "", kept, ""]
    ol = open_loop_table(study, records, mode)
    if ol:
      lines += ["### Open-loop proxy", "", ol, ""]
    if figures_dir and records:
      figures.append(plot_ds_vs_ratio(study, records, mode, os.path.join(figures_dir, f"ds_vs_ratio_{mode}.png")))
      lines += [f"![DS vs mask ratio, {mode}](figures/ds_vs_ratio_{mode}.png)", ""]
      forest = plot_differences(study, records, mode, os.path.join(figures_dir, f"differences_{mode}.png"),
                                differences)
      if forest:
        figures.append(forest)
        lines += [f"![differences from {study.reference}, {mode}](figures/differences_{mode}.png)", ""]
  mode = complexity_mode(study) if complexity and study.config in complexity else None
  scores = undamaged_scores(study, records, mode) if mode else {}  # bootstrapped only where a table can follow
  table = complexity_table(study, scores, complexity) if mode else None
  if table:
    lines += ['## Complexity (the paper\'s Fig. "pvp")', "",
              f"Each row's driving score at ratio 0 under `{mode}` damage, beside the size and speed of its driving "
              "network: the forward pass with every head, random weights (`python -m experiments.bench_model "
              "--variants --json results/complexity`).", "", table, ""]
    if figures_dir:
      figures.append(plot_complexity(study, scores, complexity, mode,
                                     os.path.join(figures_dir, f"complexity_{mode}.png")))
      lines += [f"![DS against complexity, {mode}](figures/complexity_{mode}.png)", ""]
  if figures_dir:
    for stage in STAGES:
      fig = plot_training(study, records, stage, os.path.join(figures_dir, f"training_{stage}.png"))
      if fig:
        figures.append(fig)
        lines += [f"![{stage} losses](figures/training_{stage}.png)", ""]
  wall = defaultdict(list)
  for r in records:
    for k, v in r.get("wall_s", {}).items():
      wall[k].append(v)
  if wall:
    lines += ["Wall time per cell (median s): " + ", ".join(f"{k} {np.median(v):.0f}" for k, v in wall.items()), ""]
  return {"markdown": "\n".join(lines), "figures": figures}


# A table of a study's report in another document (the README): the line before it names the study and damage
# mode, and 'cost' for what damage costs (`change_summary_table`) or 'complexity' for the rows' sizes and speed
# (`complexity.complexity_table`) instead of the table beside the paper.
TABLE_MARKER = re.compile(r"<!-- (\w+) (\w+)( cost| complexity)? -->")


def refresh_tables(text: str, results_root: str = "results", only: Optional[str] = None) -> str:
  """`text` with the table after each TABLE_MARKER line rebuilt from the committed records (every study's, or
  study `only`'s): `summary_table`, `change_summary_table` after a 'cost' marker, `complexity_table` (with the
  committed complexity records, and its line of notes) after a 'complexity' marker."""
  lines, out, i = text.split("\n"), [], 0
  complexity = None
  while i < len(lines):
    out.append(lines[i])
    marker = TABLE_MARKER.fullmatch(lines[i])
    i += 1
    if marker is None or (only is not None and marker.group(1) != only):
      continue
    study = load_study(marker.group(1))
    records = load_records(study, results_root)
    if marker.group(3) == " complexity":
      complexity = load_complexity(results_root) if complexity is None else complexity
      table = complexity_table(study, undamaged_scores(study, records, marker.group(2)), complexity)
    else:
      table_of = change_summary_table if marker.group(3) else summary_table
      table = table_of(study, records, marker.group(2))
    out.extend((table or "").split("\n"))
    while i < len(lines) and lines[i].startswith("|"):  # the table as it was
      i += 1
    if (marker.group(3) == " complexity" and i + 1 < len(lines) and lines[i] == ""
        and lines[i + 1].startswith(NOTES_START)):  # ... and its line of notes, after a blank line
      i += 2
  return "\n".join(out)


def write_report(study: Study, results_root: str = "results") -> dict:
  """Writes results_root/<study>/REPORT.md and figures/ from the records there; returns build_report's dict."""
  records = load_records(study, results_root)
  out_dir = os.path.join(results_root, study.name)
  figures_dir = os.path.join(out_dir, "figures")
  os.makedirs(figures_dir, exist_ok=True)
  report = build_report(study, records, figures_dir, load_complexity(results_root))
  tmp = os.path.join(out_dir, ".REPORT.md.partial")
  with open(tmp, "w") as f:
    f.write(report["markdown"])
  os.replace(tmp, os.path.join(out_dir, "REPORT.md"))
  return report
