"""Metrics of a run: one JSON object per logged step in RUN/metrics.jsonl, and loss-curve plots."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np


class MetricsWriter:
  """Appends {'step': ..., name: value, ...} lines to RUN/metrics.jsonl (append mode, so resumes continue it)."""

  def __init__(self, run_dir: str):
    os.makedirs(run_dir, exist_ok=True)
    self.path = os.path.join(run_dir, "metrics.jsonl")

  def write(self, step: int, metrics: dict[str, Any]) -> dict[str, float]:
    row = {"step": int(step), **{name: float(np.asarray(value)) for name, value in metrics.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    return row


def read_metrics(path: str) -> list[dict]:
  """The rows of a metrics.jsonl file (later rows win for a repeated step, as after a resume)."""
  rows: dict[int, dict] = {}
  with open(path) as f:
    for line in f:
      if line.strip():
        row = json.loads(line)
        rows[row["step"]] = row
  return [rows[step] for step in sorted(rows)]


NOT_LOSSES = ("step", "samples_per_s", "frames_per_s", "grad_norm", "buffer_size", "reward", "finite")


def plot_loss_curves(path: str, out_png: str) -> str:
  """Plots the logged loss terms of a metrics.jsonl file (log scale) and, beside them, the throughput."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rows = read_metrics(path)
  if not rows:
    raise ValueError(f"{path} holds no metrics")
  names = sorted({k for row in rows for k in row if k not in NOT_LOSSES})
  fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2, 1]})
  steps = [row["step"] for row in rows]
  for name in names:
    ax.plot(steps, [row.get(name, np.nan) for row in rows], label=name, lw=2.5 if name == "total" else 1)
  ax.set(xlabel="step", ylabel="loss (unweighted terms, weighted total)", yscale="log", title="losses")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8, ncol=2)
  for name in ("samples_per_s", "frames_per_s"):
    if any(name in row for row in rows):
      bx.plot(steps, [row.get(name, np.nan) for row in rows], label=name.replace("_per_s", "/s"))
  bx.set(xlabel="step", ylabel="per second (wall)", title="throughput (first row includes compiles)")
  bx.grid(alpha=0.3)
  bx.legend(fontsize=8)
  fig.savefig(out_png, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return out_png
