"""Confidence intervals for closed-loop scores: percentile bootstrap over routes, paired over shared scenarios.

A suite's routes are the units that vary: repeats of one route share its
layout and differ only in traffic, so they are not independent draws. Every
interval here therefore resamples routes (with replacement), each carrying
the mean over its repeats. Two rows evaluated on the same routes and repeats
(two mask ratios of one model, or two models on one suite) are compared by
their per-route paired differences, which cancels the route-to-route spread
that both share.

    mean_ci(per_route)              -> Interval(mean, low, high)
    paired_difference_ci(a, b)      -> Interval of mean(b - a)
    per_route(routes, key="ds")     -> {mask ratio: [routes] mean over repeats}

Percentile bootstrap (Efron): the interval is the (1 - level) / 2 and
(1 + level) / 2 quantiles of the mean over `resamples` route resamples; it
is exact for a constant and slightly narrow (under-covers) for a dozen
routes, which `tests/eval/test_stats.py` measures.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class Interval:
  """A mean and its bootstrap interval at `level`, over `n` routes."""

  mean: float
  low: float
  high: float
  n: int
  level: float

  def __str__(self) -> str:
    return f"{self.mean:.2f} [{self.low:.2f}, {self.high:.2f}]"


def mean_ci(values: Sequence[float], level: float = 0.95, resamples: int = 10_000, seed: int = 0) -> Interval:
  """The mean of `values` ([N] per-route values) and its percentile-bootstrap interval."""
  x = np.asarray(values, np.float64)
  if x.ndim != 1 or x.size < 2:
    raise ValueError(f"need a 1-D array of at least 2 per-route values, got shape {x.shape}")
  if not np.all(np.isfinite(x)):
    raise ValueError("per-route values must be finite")
  if not 0.0 < level < 1.0:
    raise ValueError(f"level must be in (0, 1), got {level}")
  rows = np.random.default_rng(seed).integers(0, x.size, size=(resamples, x.size))
  means = x[rows].mean(axis=1)
  low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
  return Interval(float(x.mean()), float(low), float(high), int(x.size), level)


def paired_difference_ci(a: Sequence[float], b: Sequence[float], level: float = 0.95, resamples: int = 10_000,
                         seed: int = 0) -> Interval:
  """mean(b - a) over routes (a[i], b[i] the same route i) and its percentile-bootstrap interval."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  if a.shape != b.shape:
    raise ValueError(f"paired values need the same routes: shapes {a.shape} and {b.shape}")
  return mean_ci(b - a, level, resamples, seed)


def per_route(routes: Sequence[dict], key: str = "ds") -> dict[float, np.ndarray]:
  """{mask ratio: [num routes] mean of `key` over repeats}, from results.json's per-episode `routes` rows.

  Routes are ordered by their suite index; every ratio must hold the same
  routes, each with the same number of repeats.
  """
  table: dict[float, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
  for row in routes:
    table[float(row["mask_ratio"])][int(row["index"])].append(float(row[key]))
  out, shape = {}, None
  for ratio, by_route in sorted(table.items()):
    indices = sorted(by_route)
    counts = {len(v) for v in by_route.values()}
    if len(counts) != 1:
      raise ValueError(f"mask ratio {ratio}: routes have different numbers of repeats {sorted(counts)}")
    if shape is not None and (indices, counts) != shape:
      raise ValueError(f"mask ratio {ratio} holds other routes or repeats than the first ratio")
    shape = (indices, counts)
    out[ratio] = np.array([np.mean(by_route[i]) for i in indices])
  return out
