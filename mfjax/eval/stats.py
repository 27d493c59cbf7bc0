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
from typing import Optional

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


def _check_matrix(x: np.ndarray, name: str) -> np.ndarray:
  x = np.asarray(x, np.float64)
  if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 2:
    raise ValueError(f"{name} must be [seeds >= 1, routes >= 2], got shape {x.shape}")
  if not np.all(np.isfinite(x)):
    raise ValueError(f"{name} must be finite")
  return x


def _spread_seeds(x: np.ndarray, bounds: Optional[tuple[float, float]] = None) -> np.ndarray:
  """x with each seed's offset from the seeds' mean scaled by sqrt(k / (k - 1)) for k > 1 seeds, so the
  bootstrap variance of the seed mean is the unbiased s^2 / k instead of (k - 1) / k of it; clipped to
  `bounds` (a score's range), which the scaling could leave."""
  k = x.shape[0]
  if k == 1:
    return x
  centre = x.mean(axis=0, keepdims=True)
  x = centre + (x - centre) * np.sqrt(k / (k - 1))
  return x if bounds is None else np.clip(x, *bounds)


def seeds_routes_difference_ci(a, b, level: float = 0.95, resamples: int = 10_000, seed: int = 0,
                               bounds: Optional[tuple[float, float]] = None) -> Interval:
  """mean(b) - mean(a) over training seeds and routes, a two-level percentile bootstrap paired over routes.

  a: [seeds_a, routes], b: [seeds_b, routes]: each training seed's per-route
  values (the mean over repeats), the same routes in the same order. Each
  resample draws the routes with replacement (the same draw for a and b, so
  the route-to-route spread they share cancels), then each row's seeds with
  replacement, independently (training runs of two rows are not paired).
  The interval thus covers both the traffic/route noise and the training-seed
  noise. With k seeds a row's seed offsets are scaled by sqrt(k / (k - 1))
  (then clipped to `bounds`, e.g. a driving score's [0, 100]) before resampling (a bootstrap of k values has (k - 1) / k of their
  variance; at k = 3 the plain percentile interval covered 85 % instead of
  95 % in `tests/eval/test_stats.py`'s simulation). With one seed per row it is `paired_difference_ci(a[0], b[0])`
  exactly (the route draw comes first, from the same generator), and covers
  only the former. `Interval.n` is the number of routes.
  """
  a, b = _check_matrix(a, "a"), _check_matrix(b, "b")
  if a.shape[1] != b.shape[1]:
    raise ValueError(f"paired values need the same routes: {a.shape[1]} and {b.shape[1]}")
  if not 0.0 < level < 1.0:
    raise ValueError(f"level must be in (0, 1), got {level}")
  n = a.shape[1]
  mean = float(b.mean() - a.mean())
  a, b = _spread_seeds(a, bounds), _spread_seeds(b, bounds)
  rng = np.random.default_rng(seed)
  routes = rng.integers(0, n, size=(resamples, n))
  seeds_a = rng.integers(0, a.shape[0], size=(resamples, a.shape[0]))
  seeds_b = rng.integers(0, b.shape[0], size=(resamples, b.shape[0]))
  # mean over (drawn seeds x drawn routes) = mean over drawn seeds of each seed's mean over the drawn routes
  route_means_a = np.take_along_axis(a[None], routes[:, None, :], axis=2).mean(axis=2)  # [resamples, seeds_a]
  route_means_b = np.take_along_axis(b[None], routes[:, None, :], axis=2).mean(axis=2)
  diffs = (np.take_along_axis(route_means_b, seeds_b, axis=1).mean(axis=1)
           - np.take_along_axis(route_means_a, seeds_a, axis=1).mean(axis=1))
  low, high = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2])
  return Interval(mean, float(low), float(high), int(n), level)


def seeds_routes_mean_ci(x, level: float = 0.95, resamples: int = 10_000, seed: int = 0,
                         bounds: Optional[tuple[float, float]] = None) -> Interval:
  """mean(x) over seeds and routes (x: [seeds, routes]) with the two-level bootstrap of
  `seeds_routes_difference_ci`; with one seed it is `mean_ci(x[0])` exactly."""
  x = _check_matrix(x, "x")
  return seeds_routes_difference_ci(np.zeros_like(x[:1]), x, level, resamples, seed, bounds)
