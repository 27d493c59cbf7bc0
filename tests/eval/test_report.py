"""The results.md table on hand-built records: pooled per-km and outside % as result_parser.py reports them."""

from mfjax.eval import aggregate, route_score
from mfjax.eval.metrics import INFRACTION_NAMES
from mfjax.eval.report import markdown_table


def _route(index, repeat, rc, length_m, outside_m, **counts):
  infractions = {name: counts.get(name, 0) for name in INFRACTION_NAMES}
  score = route_score(rc, infractions, 100.0 * outside_m / max(rc / 100.0 * length_m, 1e-6))
  return {"index": index, "repeat": repeat, "mask_ratio": 0.0, "town": 0, "route": index, "weather": "Clear",
          "daylight": "Noon", "length_m": length_m, "rc": rc, "penalty": float(score["penalty"]),
          "ds": float(score["ds"]), "infractions": infractions, "outside_pct": 0.0, "outside_m": outside_m,
          "status": "completed", "end_time_s": 10.0}


def test_summary_row_has_pooled_per_km_and_outside_pct():
  routes = [_route(0, 0, 100.0, 1000.0, 50.0, red_light=1), _route(1, 0, 50.0, 2000.0, 0.0),
            _route(0, 1, 100.0, 1000.0, 0.0, collisions_layout=1), _route(1, 1, 100.0, 2000.0, 0.0, red_light=2)]
  summary = aggregate(routes, repeats=2)
  results = {"expert": {"suite": {"tag": "t@v1"}, "world": "tiny", "repeats": 2, "summary": {"0.0": summary},
                        "routes": routes, "timing": {"batch": 4, "compile_s": 0.0, "wall_s": 1.0,
                                                     "env_sim_s_per_wall_s": 1.0, "route_sim_s_per_wall_s": 1.0}}}
  table = markdown_table(results)
  row = next(line for line in table.splitlines() if line.startswith("| expert | 0.0 |"))
  cells = [c.strip() for c in row.strip("|").split("|")]
  # Completed km: 1 + 1 + 1 + 2 = 5 km; 3 red lights -> 0.60/km; 1 layout -> 0.20/km; outside 50 m -> 1.00 %.
  header = [c.strip() for c in table.splitlines()[4].strip("|").split("|")]
  assert cells[header.index("red/km")] == "0.60"
  assert cells[header.index("layout/km")] == "0.20"
  assert cells[header.index("outside %")] == "1.00"
