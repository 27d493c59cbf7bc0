"""What each row's driving network costs, beside how it drives: the paper's Fig. "pvp" (complexity against performance).

    python -m experiments.bench_model --variants --configs cpu,paper --json results/complexity
    complexity = load_complexity("results")                       # {preset: record} of results/complexity/*.json
    scores = report.undamaged_scores(study, records, "patch")     # {row: (seeds, DS, interval)}
    complexity_table(study, scores, complexity)                   # markdown, one line per row
    plot_complexity(study, scores, complexity, "patch", path)     # DS against parameters and against frames/s

A complexity record (`results/complexity/<preset>.json`, schema
COMPLEXITY_SCHEMA) is what `experiments.bench_model --variants --json DIR`
measured for every variant of `mfjax.configs.VARIANTS` at one preset: the
driving network's parameters and the MAE decoder's on top (counted with
`jax.eval_shape`), the GFLOP per frame XLA's cost analysis counts for the
driving forward pass at the first batch size, and its latency in ms (median
over calls, random weights) at each batch size, with the machine and the fp32
matmul peak measured in the same run. Parameters and FLOPs are properties of
the code; the latency is of that machine at that hour, so the tables give the
peak beside it and only ratios between rows measured in one run mean much.

A study's complexity table has one line per trained row whose network is its
variant at the study's preset (a row that overrides `model.*` fields is left
out, and named): its mean DS over seeds at mask ratio 0 under one damage mode
with the 95 % interval of `report.driving_table` (`report.undamaged_scores`
gives them), and its variant's size and speed at the study's preset and,
where a record for it is committed, at the `paper` preset (which no study
trains on two cores: sizes only, no DS).
"""

from __future__ import annotations

import glob
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Optional

from mfjax.eval import stats
from mfjax.exceptions import ComplexityRecordError
from mfjax.study.spec import Row, Study

COMPLEXITY_SCHEMA = 1
COMPLEXITY_DIR = "complexity"  # under the results root
PAPER_PRESET = "paper"
NOTES_START = "Measured: "  # the line after a complexity table (and a blank line): where and how it was measured
_ROW_KEYS = ("variant", "driving_params", "total_params", "gflop_per_frame")


def complexity_record(preset: str, rows: Sequence[Mapping], batches: Sequence[int], repeats: int, peak_flops: float,
                      provenance: Mapping) -> dict:
  """The record `bench_model --variants --json` writes: `rows` are `bench_variants`' (variant_table's keys, plus
  `gflop_per_frame` and `ms_b<batch>` per batch)."""
  keep = (*_ROW_KEYS, "tables", *(f"ms_b{b}" for b in batches))
  return {"schema": COMPLEXITY_SCHEMA, "kind": "complexity", "preset": preset, "batches": list(batches),
          "repeats": repeats, "peak_gflops": peak_flops / 1e9, "provenance": dict(provenance),
          "rows": [{k: r[k] for k in keep} for r in rows]}


def read_complexity(path: str) -> dict:
  """A complexity record, checked: its schema, its keys, one finite positive size and latency per row and batch.
  ComplexityRecordError names the file and what is wrong."""
  try:
    with open(path) as f:
      record = json.load(f)
  except json.JSONDecodeError as error:
    raise ComplexityRecordError(f"{path} is not valid JSON ({error}); measure it again with `python -m "
                                f"experiments.bench_model --variants --json {os.path.dirname(path) or '.'}`") from None

  def fail(what: str):
    raise ComplexityRecordError(f"{path}: {what}")

  if not isinstance(record, dict) or record.get("kind") != "complexity":
    fail("not a complexity record (no \"kind\": \"complexity\")")
  if record.get("schema") != COMPLEXITY_SCHEMA:
    fail(f"schema {record.get('schema')}, this mfjax reads {COMPLEXITY_SCHEMA}")
  missing = [k for k in ("preset", "batches", "repeats", "peak_gflops", "provenance", "rows") if k not in record]
  if missing:
    fail(f"lacks {missing}")
  if os.path.splitext(os.path.basename(path))[0] != record["preset"]:
    fail(f"holds preset {record['preset']!r}, so it belongs in {record['preset']}.json")
  seen = set()
  for k, row in enumerate(record["rows"]):
    needed = (*_ROW_KEYS, *(f"ms_b{b}" for b in record["batches"]))
    lacking = [key for key in needed if key not in row]
    if lacking:
      fail(f"row {k} ({row.get('variant', '?')}) lacks {lacking}")
    bad = [key for key in needed[1:] if not (isinstance(row[key], (int, float)) and math.isfinite(row[key])
                                              and row[key] > 0)]
    if bad:
      fail(f"row {k} ({row['variant']}): {bad} not finite and positive")
    if row["variant"] in seen:
      fail(f"variant {row['variant']!r} twice")
    seen.add(row["variant"])
  return record


def load_complexity(results_root: str = "results") -> dict[str, dict]:
  """{preset: record} of every results_root/complexity/<preset>.json, each checked (`read_complexity`)."""
  out = {}
  for path in sorted(glob.glob(os.path.join(results_root, COMPLEXITY_DIR, "*.json"))):
    record = read_complexity(path)
    out[record["preset"]] = record
  return out


def _model_overrides(study: Study, row: Row) -> list[str]:
  """The `model.*` overrides any stage of the row is trained with (its network is then not its variant's)."""
  sets = (study.set, row.set, row.pretrain_set, row.imitation_set, row.finetune_set)
  return [o for s in sets for o in s if o.split("=", 1)[0].strip().startswith("model.")]


Score = tuple[int, float, stats.Interval]  # seeds, mean DS over seeds, its 95 % interval (`report.undamaged_scores`)


def complexity_rows(study: Study, scores: Mapping[str, Score], complexity: Mapping[str, dict]) -> list[dict]:
  """One dict per trained row with a score whose network is its variant at the study's preset, in study order:
  row, variant, seeds, ds, ci, and `sizes`: {preset: the variant's record row} for the study's preset and
  `paper`. [] without a record for the study's preset."""
  if study.config not in complexity:
    return []
  by_variant = {p: {r["variant"]: r for r in complexity[p]["rows"]} for p in {study.config, PAPER_PRESET}
                if p in complexity}
  out = []
  for spec in study.rows:
    if not spec.trained or spec.name not in scores or _model_overrides(study, spec):
      continue
    if spec.variant not in by_variant[study.config]:
      continue
    seeds, ds, ci = scores[spec.name]
    out.append({"row": spec.name, "variant": spec.variant, "seeds": seeds, "ds": ds, "ci": ci,
                "sizes": {p: v[spec.variant] for p, v in by_variant.items() if spec.variant in v}})
  return out


def shows_complexity(study: Study, rows: Sequence[dict]) -> bool:
  """Whether a study's complexity table says anything: its rows span at least two networks."""
  return len({r["variant"] for r in rows}) >= 2


def _measured(record: dict) -> str:
  machine = record["provenance"].get("machine", {})
  return (f"`{record['preset']}`: {machine.get('cpu', '?')} ({machine.get('device', '?')}), fp32 matmul peak "
          f"{record['peak_gflops']:.1f} GFLOP/s in the same run, median of {record['repeats']} calls, commit "
          f"{(record['provenance'].get('git_commit') or '?')[:10]}")


def _figure(x: float) -> str:
  """A positive figure at about 3-4 significant digits: 0.219, 47.5, 502.4, 11438."""
  return f"{x:.3f}" if x < 10 else f"{x:.1f}" if x < 1000 else f"{x:.0f}"


def _ms(x: float) -> str:
  return f"{x:.1f}" if x < 1000 else f"{x:.0f}"


def complexity_table(study: Study, scores: Mapping[str, Score], complexity: Mapping[str, dict]) -> Optional[str]:
  """Markdown: per row, its undamaged DS with the interval beside the variant's parameters, GFLOP per frame and
  latency at the study's preset (and the paper preset's sizes), then a line of notes (NOTES_START: where it was
  measured); None without a record or a second network."""
  rows = complexity_rows(study, scores, complexity)
  if not shows_complexity(study, rows):
    return None
  own = complexity[study.config]
  presets = [study.config] + ([PAPER_PRESET] if PAPER_PRESET in complexity and study.config != PAPER_PRESET else [])
  columns = []
  for preset in presets:
    batches = complexity[preset]["batches"]
    columns += [f"driving M ({preset})", f"GFLOP / frame ({preset})",
                *(f"ms, batch {b} ({preset})" for b in batches)]
  lines = ["| row | variant | seeds | DS r=0 | 95 % CI | " + " | ".join(columns) + " |",
           "|---|---|---|---|---|" + "---|" * len(columns)]
  for r in rows:
    cells = []
    for preset in presets:
      size = r["sizes"].get(preset)
      batches = complexity[preset]["batches"]
      if size is None:
        cells += ["-"] * (2 + len(batches))
        continue
      cells += [f"{size['driving_params'] / 1e6:.2f}", _figure(size["gflop_per_frame"]),
                *(_ms(size[f"ms_b{b}"]) for b in batches)]
    ci = r["ci"]
    lines.append(f"| {r['row']} | {r['variant']} | {r['seeds']} | {r['ds']:.1f} | [{ci.low:.1f}, {ci.high:.1f}] | "
                 + " | ".join(cells) + " |")
  left_out = [spec.name for spec in study.rows if spec.trained and _model_overrides(study, spec)]
  notes = NOTES_START + "; ".join(_measured(complexity[p]) for p in presets) + "."
  if own["batches"][0] != 1:
    notes += f" GFLOP per frame at batch {own['batches'][0]}."
  if left_out:
    notes += f" Left out (their networks are not their variants'; `model.*` overrides): {', '.join(left_out)}."
  return "\n".join(lines + ["", notes])


def plot_complexity(study: Study, scores: Mapping[str, Score], complexity: Mapping[str, dict], mode: str,
                    path: str) -> Optional[str]:
  """Two panels, as the paper's Fig. "pvp": each row's DS at ratio 0 (95 % interval) against its driving network's
  parameters, and against its frames per second at batch 1, at the study's preset. Hollow: one seed. None
  without a record or a second network."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = complexity_rows(study, scores, complexity)
  if not shows_complexity(study, rows):
    return None
  batch = complexity[study.config]["batches"][0]
  fig, axes = plt.subplots(1, 2, figsize=(11.5, 4.2), sharey=True)
  colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  panels = ((lambda s: s["driving_params"] / 1e6, f"driving network's parameters (M, {study.config} preset)"),
            (lambda s: 1e3 * batch / s[f"ms_b{batch}"],
             f"frames per second at batch {batch} (the benchmark run's machine)"))
  for ax, (x_of, label) in zip(axes, panels):
    for k, r in enumerate(rows):
      x = x_of(r["sizes"][study.config])
      colour = colours[k % len(colours)]
      ci = r["ci"]
      ax.errorbar([x], [r["ds"]], yerr=[[r["ds"] - ci.low], [ci.high - r["ds"]]], marker="o", capsize=3,
                  color=colour, markerfacecolor=colour if r["seeds"] > 1 else "white",
                  label=f"{r['row']} ({r['seeds']} seed{'s' if r['seeds'] > 1 else ''})")
    ax.set_xlabel(label, fontsize=8)
    ax.grid(alpha=0.3)
  axes[0].set_ylabel(f"DS at r = 0 ({mode}), mean over seeds, 95 % CI")
  axes[0].set_ylim(0, 105)
  axes[1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5), frameon=False)
  fig.suptitle(f"study {study.name}: driving score against complexity (hollow: one seed); peak "
               f"{complexity[study.config]['peak_gflops']:.0f} GFLOP/s in the timing run", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path
