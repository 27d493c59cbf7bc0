"""CARLA leaderboard 1.0 driving-score formulas, as TransFuser's LongSet6 uses them.

Per route (`route_score`), as carla-simulator/leaderboard (branch
leaderboard-1.0) `leaderboard/utils/statistics_manager.py`
`compute_route_statistics` computes it, with RC the route completion in
percent, n_k the number of registered events of kind k and p_k its penalty
(`PENALTIES`):

    RC      <- 100                       if RC > 99 and distance to the end < 10 m
    penalty  = prod_k p_k ** n_k * (1 - pct / 100)
    DS       = max(RC * penalty, 0)

pct is `OutsideRouteLanesTest`'s percentage: route metres passed outside the
driving lanes or in a wrong lane, over route metres passed (a share of the
completed route, not of the odometer). Route deviation, being blocked and
timing out end the route (the simulator stops it, which caps RC) but carry
no penalty (p = 1). Stop signs carry p = 1 in LongSet6 (the leaderboard's own
0.8 is in `LEADERBOARD_PENALTIES`).

Globally (`aggregate`), over E repeated evaluations of the same R routes, as
TransFuser 2022 `tools/result_parser.py` pools them:

    RC, penalty, DS           = mean over every route of every evaluation
                                (with the std over evaluations of the
                                per-evaluation means: the paper's mean +- std);
    infractions/km (kind k)   = sum_{routes, evaluations} n_k
                                / sum_{routes, evaluations} (RC / 100 * length_km);
    outside route lanes (%)   = 100 * sum outside_km / sum (RC / 100 * length_km),

where outside_km is a route's metres passed outside the lanes / 1000
(result_parser reads it from the event's message). The same numbers per
evaluation are kept in `evaluations`.

`route_score` takes numpy / Python numbers (returns numpy) or jax arrays
(returns jax arrays, works inside jit and vmap, counts may be traced arrays
of any shared batch shape). `aggregate` is host-side Python over a list of
records.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# Leaderboard record names -> penalty per event (LongSet6).
PENALTIES: dict[str, float] = {
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 1.0,  # LongSet6 does not penalise stop signs (leaderboard: 0.8)
    "route_dev": 1.0,  # ends the route, no penalty
    "vehicle_blocked": 1.0,  # ends the route, no penalty
    "route_timeout": 1.0,  # ends the route, no penalty
}

# The leaderboard 1.0 defaults, for comparison (stop sign 0.8).
LEADERBOARD_PENALTIES: dict[str, float] = {**PENALTIES, "stop_infraction": 0.80}

INFRACTION_NAMES: tuple[str, ...] = tuple(PENALTIES)

COMPLETION_SNAP_PCT = 99.0  # %, RC above it ...
COMPLETION_SNAP_M = 10.0  # m, ... and closer than this to the end counts as 100
MIN_KM_DRIVEN = 1e-3  # km, floor of the per-km denominator (result_parser divides by zero instead)


def _is_jax(*values: Any) -> bool:
  return any(isinstance(v, jax.Array) for v in values)


def route_score(
    route_completion: Any,
    infractions: Mapping[str, Any],
    outside_lanes_pct: Any = 0.0,
    distance_to_end_m: Any = None,
    penalties: Mapping[str, float] = PENALTIES,
) -> dict[str, Any]:
  """Route completion, infraction penalty and driving score of one route (or a batch).

  Args:
    route_completion: [...] % of the route completed, in [0, 100].
    infractions: record name -> [...] number of registered events; names not
      given count 0; unknown names raise KeyError.
    outside_lanes_pct: [...] % of the route passed outside the driving lanes or in a
      wrong lane (`OutsideRouteLanesTest`).
    distance_to_end_m: [...] m from the ego to the route's end, or None (no
      snapping of RC to 100).
    penalties: record name -> penalty per event.

  Returns:
    dict(rc [...] %, penalty [...] in [0, 1], ds [...] in [0, 100]); numpy
    arrays / scalars for numpy / Python inputs, jax arrays for jax inputs.
  """
  unknown = sorted(set(infractions) - set(penalties))
  if unknown:
    raise KeyError(f"route_score: unknown infraction names {unknown}; known: {sorted(penalties)}")
  xp = jnp if _is_jax(route_completion, outside_lanes_pct, distance_to_end_m, *infractions.values()) else np
  dtype = jnp.float32 if xp is jnp else np.float64
  rc = xp.asarray(route_completion, dtype)
  if distance_to_end_m is not None:
    done = (rc > COMPLETION_SNAP_PCT) & (xp.asarray(distance_to_end_m, dtype) < COMPLETION_SNAP_M)
    rc = xp.where(done, 100.0, rc)
  penalty = xp.ones((), dtype)
  for name, count in infractions.items():
    penalty = penalty * xp.power(xp.asarray(penalties[name], dtype), xp.asarray(count, dtype))
  penalty = penalty * (1.0 - xp.asarray(outside_lanes_pct, dtype) / 100.0)
  ds = xp.maximum(rc * penalty, 0.0)
  return {"rc": rc, "penalty": penalty, "ds": ds}


def _pooled(results: Sequence[Mapping[str, Any]], names: Sequence[str]) -> dict[str, Any]:
  """result_parser's pooled numbers over `results` (any routes of any evaluations)."""
  rc = np.array([float(r["rc"]) for r in results])
  km = max(float(np.sum(rc / 100.0 * np.array([float(r["length_m"]) for r in results]) / 1000.0)), MIN_KM_DRIVEN)
  counts = {n: float(sum(float(r.get("infractions", {}).get(n, 0)) for r in results)) for n in names}
  outside_km = float(sum(float(r.get("outside_m", 0.0)) for r in results)) / 1000.0
  return {
      "rc": float(np.mean(rc)),
      "penalty": float(np.mean([float(r["penalty"]) for r in results])),
      "ds": float(np.mean([float(r["ds"]) for r in results])),
      "km_driven": km,
      "infractions": counts,
      "infractions_per_km": {n: c / km for n, c in counts.items()},
      "outside_km": outside_km,
      "outside_route_lanes_pct": 100.0 * outside_km / km,
  }


def aggregate(route_results: Sequence[Mapping[str, Any]], repeats: int = 1) -> dict[str, Any]:
  """Global scores over routes and repeated evaluations (module docstring).

  Args:
    route_results: E * R records, evaluation-major (all R routes of
      evaluation 0, then of evaluation 1, ...), each a dict with `rc` (%),
      `penalty`, `ds`, `length_m` (m, the route's counted length),
      `infractions` (record name -> count; missing names count 0) and
      `outside_m` (m of route passed outside the lanes; missing counts 0).
      Values may be Python, numpy or jax scalars.
    repeats: E, the number of evaluations; len(route_results) must be a
      multiple of it.

  Returns:
    dict with `rc`, `penalty`, `ds`: the mean over all E * R routes, and
    `<key>_std` the std (ddof 0) over evaluations of the per-evaluation
    means; `km_driven`: mean completed km per evaluation (and its std);
    `infractions_per_km`: name -> sum of counts / sum of completed km over
    all routes and evaluations (result_parser), `infractions_per_km_std`:
    the std over evaluations of the per-evaluation value;
    `outside_route_lanes_pct`: 100 * sum outside km / sum completed km
    (pooled likewise); `infractions`: name -> mean total count per
    evaluation; `num_routes` R and `repeats` E; `evaluations`: the
    per-evaluation dicts (the same keys, one evaluation each).
  """
  if repeats < 1 or len(route_results) == 0 or len(route_results) % repeats:
    raise ValueError(f"aggregate: {len(route_results)} route results cannot be split into {repeats} evaluations")
  num_routes = len(route_results) // repeats
  names = list(INFRACTION_NAMES) + sorted(
      {n for r in route_results for n in r.get("infractions", {})} - set(INFRACTION_NAMES))
  evaluations = [_pooled(route_results[e * num_routes:(e + 1) * num_routes], names) for e in range(repeats)]
  pooled = _pooled(route_results, names)
  out: dict[str, Any] = {"num_routes": num_routes, "repeats": repeats, "evaluations": evaluations}
  for key in ("rc", "penalty", "ds", "km_driven"):
    values = np.array([ev[key] for ev in evaluations])
    out[key], out[f"{key}_std"] = float(np.mean(values)), float(np.std(values))
  out["infractions_per_km"] = pooled["infractions_per_km"]
  out["infractions_per_km_std"] = {n: float(np.std([ev["infractions_per_km"][n] for ev in evaluations])) for n in names}
  out["outside_route_lanes_pct"] = pooled["outside_route_lanes_pct"]
  out["outside_route_lanes_pct_std"] = float(np.std([ev["outside_route_lanes_pct"] for ev in evaluations]))
  out["infractions"] = {n: float(np.mean([ev["infractions"][n] for ev in evaluations])) for n in names}
  return out
