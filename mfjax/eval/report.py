"""A closed-loop run as files: results JSON, a markdown table, GIFs (what `experiments.closed_loop` calls).

    run_closed_loop([ExpertAgent(), model_agent(config, params)], get_suite("smoke"), "cpu",
                    mask_ratios=(0.0,), repeats=1, out_dir="runs/closed_loop/x", gif_routes=(0,))

writes into out_dir (it never overwrites an existing `results.json`):
  * results.json: per agent, the `closed_loop.evaluate` result without the
    recordings (suite tag and routes, per-route records, per-mask-ratio
    aggregates, timing); written last and whole (`write_new_json`), so its
    presence means the evaluation finished;
  * results.md: per agent and mask ratio DS, RC, IS (the infraction
    penalty), each mean +- std over the repeats, the infractions per km and
    the outside-route-lanes percentage (pooled over routes and repeats, as
    TransFuser's `tools/result_parser.py`); then one row per route;
  * <agent>_r<ratio>_route<i>.gif for the routes in `gif_routes` (suite
    indices, repeat 0, every mask ratio).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Optional

import numpy as np

from mfjax.eval.closed_loop import as_world, eval_env, evaluate
from mfjax.eval.gifs import write_route_gif
from mfjax.eval.metrics import INFRACTION_NAMES
from mfjax.eval.suites import Suite
from mfjax.integrity import write_new_json

SHORT_NAMES = {"collisions_pedestrian": "ped", "collisions_vehicle": "veh", "collisions_layout": "layout",
               "red_light": "red", "stop_infraction": "stop", "route_dev": "dev", "vehicle_blocked": "blocked",
               "route_timeout": "timeout"}


def markdown_table(results: dict[str, dict]) -> str:
  """The summary and per-route tables of {agent name: evaluate result}."""
  names = [n for n in INFRACTION_NAMES if n != "stop_infraction"]
  lines = []
  first = next(iter(results.values()))
  lines.append(f"# Closed loop: {first['suite']['tag']} on the `{first['world']}` world\n")
  lines.append(f"Repeats: {first['repeats']}; DS, RC, IS: mean +- std over repeats; IS = infraction penalty; "
               "infractions per km of completed route and outside % (route metres passed outside the lanes per "
               "completed metre), pooled over routes and repeats as TransFuser's result_parser.py does.\n")
  lines.append("| agent | mask ratio | DS | RC | IS | " + " | ".join(f"{SHORT_NAMES[n]}/km" for n in names)
               + " | outside % |")
  lines.append("|---|---|---|---|---|" + "---|" * (len(names) + 1))
  for agent, result in results.items():
    for ratio, s in result["summary"].items():
      cells = [f"{s[k]:.2f} +- {s[k + '_std']:.2f}" for k in ("ds", "rc")] + [f"{s['penalty']:.3f} +- {s['penalty_std']:.3f}"]
      cells += [f"{s['infractions_per_km'][n]:.2f}" for n in names] + [f"{s['outside_route_lanes_pct']:.2f}"]
      lines.append(f"| {agent} | {ratio} | " + " | ".join(cells) + " |")
  lines.append("\n## Routes\n")
  lines.append("| agent | ratio | repeat | route | town/route | weather | length m | RC | IS | DS | status | t s | "
               "collisions p/v/l | red | outside % |")
  lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
  for agent, result in results.items():
    for r in result["routes"]:
      inf = r["infractions"]
      lines.append(
          f"| {agent} | {r['mask_ratio']} | {r['repeat']} | {r['index']} | {r['town']}/{r['route']} | "
          f"{r['weather']} {r['daylight']} | {r['length_m']:.0f} | {r['rc']:.1f} | {r['penalty']:.3f} | {r['ds']:.1f} | "
          f"{r['status']} | {r['end_time_s']:.0f} | {inf['collisions_pedestrian']}/{inf['collisions_vehicle']}/"
          f"{inf['collisions_layout']} | {inf['red_light']} | {r['outside_pct']:.1f} |")
  lines.append("\n## Timing\n")
  lines.append("| agent | batch | compile s | wall s | env sim-s / wall-s | route sim-s / wall-s |")
  lines.append("|---|---|---|---|---|---|")
  for agent, result in results.items():
    t = result["timing"]
    lines.append(f"| {agent} | {t['batch']} | {t['compile_s']:.1f} | {t['wall_s']:.1f} | {t['env_sim_s_per_wall_s']:.1f} | "
                 f"{t['route_sim_s_per_wall_s']:.1f} |")
  return "\n".join(lines) + "\n"


def run_closed_loop(agents: Sequence, suite: Suite, world="cpu", mask_ratios: Sequence[float] = (0.0,), repeats: int = 1,
                    out_dir: str = "runs/closed_loop/default", gif_routes: Sequence[int] = (),
                    expert_mask_ratios: Optional[Sequence[float]] = (0.0,), verbose: bool = True) -> dict:
  """Evaluates every agent and writes results.json, results.md and GIFs into out_dir; returns the results.

  The expert is privileged (no sensors), so it runs at `expert_mask_ratios`
  (default 0 only) instead of `mask_ratios`.
  """
  world = as_world(world)
  path = os.path.join(out_dir, "results.json")
  if os.path.exists(path):
    raise FileExistsError(f"{path} exists; choose another --out_dir (results are never overwritten)")
  os.makedirs(out_dir, exist_ok=True)
  specs = suite.routes(world)
  for i in gif_routes:
    if not 0 <= i < len(specs):
      raise ValueError(f"gif route {i} is out of range: suite {suite.tag} has {len(specs)} routes")
  results, gifs = {}, []
  for agent in agents:
    ratios = list(expert_mask_ratios) if (not agent.uses_sensors and expert_mask_ratios is not None) else list(mask_ratios)
    record = [k * repeats * len(specs) + i for k in range(len(ratios)) for i in gif_routes]
    if verbose:
      print(f"{agent.name}: {suite.tag}, {len(specs)} routes x {repeats} repeats x mask ratios {ratios}", flush=True)
    result = evaluate(agent, suite, ratios, repeats, world, record=record, verbose=verbose)
    recordings = result.pop("recordings")
    if recordings is not None:
      towns = eval_env(world, agent.uses_expert).towns
      for slot, batch_index in enumerate(record):
        ratio, route = ratios[batch_index // (repeats * len(specs))], batch_index % len(specs)
        gif = os.path.join(out_dir, f"{agent.name}_r{ratio:g}_route{route}.gif")
        write_route_gif(gif, recordings, slot, towns, world, title=f"{agent.name} r={ratio:g} route {route}")
        gifs.append(gif)
    results[agent.name] = result
    if verbose:
      for ratio, s in result["summary"].items():
        print(f"  ratio {ratio}: DS {s['ds']:.2f} +- {s['ds_std']:.2f}  RC {s['rc']:.2f}  IS {s['penalty']:.3f}  "
              f"({result['timing']['wall_s']:.0f} s, {result['timing']['route_sim_s_per_wall_s']:.1f} sim-s/wall-s)",
              flush=True)
  table = markdown_table(results)
  with open(os.path.join(out_dir, "results.md"), "w") as f:
    f.write(table)
  write_new_json(path, _jsonable(results))  # last, whole or not at all: its presence marks a finished evaluation
  return {"results": results, "table": table, "gifs": gifs, "out_dir": out_dir}


def read_agent_results(spec: str) -> tuple[str, dict]:
  """'FILE:AGENT' -> (AGENT, that agent's entry of a results.json `run_closed_loop` wrote); ValueError names the problem."""
  path, sep, name = spec.rpartition(":")
  if not sep or not path or not name:
    raise ValueError(f"wanted FILE:AGENT, got {spec!r}")
  with open(path) as f:
    results = json.load(f)
  if name not in results:
    raise ValueError(f"no agent {name!r} in {path}; it holds {list(results)}")
  return name, results[name]


def episode_differences(a: dict, b: dict) -> list[str]:
  """Where two agents' results entries were scored on other episodes ('field a vs b': suite tag and seed, world,
  repeats); [] when on the same ones."""

  def episodes(entry):
    suite = entry.get("suite") or {}
    return {"suite tag": suite.get("tag"), "suite seed": suite.get("seed"), "world": entry.get("world"),
            "repeats": entry.get("repeats")}

  x, y = episodes(a), episodes(b)
  return [f"{k} {x[k]!r} vs {y[k]!r}" for k in x if x[k] != y[k]]


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, (np.floating, np.integer)):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  return x
