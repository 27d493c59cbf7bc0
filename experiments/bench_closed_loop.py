"""Closed-loop speed: the fixed batch against the slot pool on a whole suite with the shipped model.

    python -m experiments.bench_closed_loop --repeats 3              # longset6 x 4 ratios x 3, embedded model, both in full
    python -m experiments.bench_closed_loop --repeats 3 --old chunks # the fixed batch timed over a few chunks only
    python -m experiments.bench_closed_loop --suite smoke --mask_ratios 0 --slots 1 --split

Runs `evaluate` twice on the same episodes (mask ratios x repeats x routes)
with the embedded model (`mfjax/assets/cpu_lowres_imitation`, or --checkpoint):

  * old: `slots=None`, one slot per episode, no refills; the batch runs
    until its last episode ends;
  * new: `slots=B` (--slots), ended episodes replaced by pending ones
    between chunks, and the batch halved once nothing is pending and at
    most half of it is live (`evaluate`'s compaction). It refuses to run
    when B is not below the episode count (nothing would be refilled: the
    two modes would be one batch).

Per mode it prints the median wall seconds of a chunk, env-s per wall-s
(B x simulated s per wall s: every slot, live or dead, costs the same
network time), route-s per wall-s (the episodes' own simulated driving per
wall second, over the whole run), the wall time of the evaluation, and the
dead fraction (the share of slot-seconds, hence of network time, spent on
slots whose episode had ended). `--old chunks` times only --old_chunks
chunks of the fixed batch and gives its wall time as (median chunk) x (its
chunk count), which is exact from the new run's per-episode end times
because results do not depend on the slot count. With `--old full` it also
counts the episodes whose results differ between the two modes.

`--old_checkpoint` drives the old mode with another model (the earlier
shipped one, `mfjax/assets/cpu_2026a_imitation`): the fixed batch of that
model against the pool of this one, both timed in this process, the
cheaper network and the pool together. Its episodes end at other times, so
`--old chunks` then needs `--old_results FILE:AGENT`, a results.json of
that model on the same suite, world, ratios and repeats (`experiments.closed_loop`
writes one), for its chunk count and its own route-seconds.
`--old_options xla` builds the old mode's programs with XLA's default
compile options instead of mfjax's (`mfjax.compile_options`: YNNPACK for
single dots only on CPU), as the loop ran before them, so the speedup then
includes the options' share.
`--split` adds `time_split`'s sensors / model (damage, network, controller) / sim split.
`--world` picks the world preset (default cpu) and `--set` changes its fields
(`world.*`) and the models' controller (`controller.*`).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from typing import Any, Optional

from . import config_flags


def time_split(agent, suite, mask_ratio: float | Sequence[float] = 0.0, repeats: int = 1,
               world="cpu", *, params: Any = None, decisions: int = 20, trials: int = 3,
               slots: Optional[int] = None) -> dict:
  """Where a decision's time goes: sensors, agent (damage + network + controller), sim, and the fused loop.

  Each part is jitted on its own over the full batch and timed over
  `decisions` calls (median of `trials`); the fused loop runs `decisions`
  decisions in one call, on the first `slots` episodes (None: all). Returns
  ms per decision for the batch and the fused sim-s per wall-s.
  """
  import jax
  import numpy as np

  from mfjax.eval.closed_loop import as_world, episodes, get_loop, initial_carry, resolve_slots

  world = as_world(world)
  ratios = [float(mask_ratio)] if np.ndim(mask_ratio) == 0 else [float(r) for r in mask_ratio]
  params = agent.params if params is None else params
  batch = episodes(suite, world, ratios, repeats)
  batch = batch[:resolve_slots(slots, len(batch))]
  loop = get_loop(agent, world, decisions)
  carry = initial_carry(loop, suite, batch)

  def median_ms(fn) -> float:
    fn()  # compile / warm
    times = []
    for _ in range(trials):
      start = time.perf_counter()
      fn()
      times.append((time.perf_counter() - start) * 1000.0 / decisions)
    return float(np.median(times))

  obs = loop.observe(carry)
  state = {"carry": carry}

  def sensors():
    for _ in range(decisions):
      out = loop.observe(state["carry"])
    jax.block_until_ready(out)

  action = loop.act(params, carry, obs)[0]

  def model():
    for _ in range(decisions):
      out = loop.act(params, state["carry"], obs)
    jax.block_until_ready(out)

  def sim():
    c = state["carry"]
    for _ in range(decisions):
      c = loop.step(c, action)
    jax.block_until_ready(c)

  def fused():
    jax.block_until_ready(loop.run(params, state["carry"]))

  parts = {"sensors_ms": median_ms(sensors) if agent.uses_sensors else 0.0, "model_ms": median_ms(model),
           "sim_ms": median_ms(sim), "fused_ms": median_ms(fused)}  # fused: `decisions` per call
  total = parts["sensors_ms"] + parts["model_ms"] + parts["sim_ms"]
  decision_s = agent.decision_frames * world.dt
  return {
      "batch": len(batch), "decisions": decisions, "trials": trials, "decision_s": decision_s, **parts,
      "parts_sum_ms": total,
      "fraction": {k: parts[k] / max(total, 1e-9) for k in ("sensors_ms", "model_ms", "sim_ms")},
      "env_sim_s_per_wall_s": len(batch) * decision_s / (parts["fused_ms"] / 1000.0),
      "per_route_ms": parts["fused_ms"] / len(batch),
  }


def main(argv=None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--suite", default="longset6")
  config_flags.add_world(parser, "cpu")
  config_flags.add_set(parser, "world.traffic.num_vehicles=8 controller.turn_kp=1.0",
                       "overrides of the world and of the models' controller")
  parser.add_argument("--checkpoint", default=None, help="exported model or run dir (default: the embedded model)")
  parser.add_argument("--mask_ratios", default="0,0.25,0.5,0.75")
  parser.add_argument("--repeats", type=int, default=1)
  parser.add_argument("--slots", type=int, default=None, help="B of the pool (default: closed_loop.DEFAULT_SLOTS)")
  parser.add_argument("--chunk_s", type=float, default=5.0)
  parser.add_argument("--old", choices=("full", "chunks"), default="full")
  parser.add_argument("--old_chunks", type=int, default=3, help="timed chunks of the fixed batch with --old chunks")
  parser.add_argument("--old_checkpoint", default=None, help="another model for the old mode (default: the same one)")
  parser.add_argument("--old_results", default=None,
                      help="FILE:AGENT, that model's results.json entry on these episodes (with --old_checkpoint, chunks)")
  parser.add_argument("--old_options", choices=("mfjax", "xla"), default="mfjax",
                      help="compile options of the old mode's programs (xla: XLA's defaults)")
  parser.add_argument("--split", action="store_true", help="also time sensors / model + controller / sim apart")
  parser.add_argument("--decisions", type=int, default=20, help="decisions per timed call of --split")
  parser.add_argument("--trials", type=int, default=3)
  parser.add_argument("--quiet", action="store_true")
  args = parser.parse_args(argv)

  import jax
  import numpy as np

  from mfjax import compile_options
  from mfjax.checkpoints import EMBEDDED_MODEL, load_model
  from mfjax.eval import evaluate, get_suite, model_agent
  from mfjax.configs import Config, evaluation_config
  from mfjax.eval.closed_loop import DEFAULT_SLOTS

  suite = get_suite(args.suite)
  world = evaluation_config(Config(), args.world, args.set).world
  ratios = [float(x) for x in args.mask_ratios.split(",")]
  slots = DEFAULT_SLOTS if args.slots is None else args.slots
  episodes = len(suite.routes(world)) * len(ratios) * args.repeats
  if slots >= episodes:
    raise SystemExit(f"--slots {slots} >= the {episodes} episodes ({args.suite} routes x {len(ratios)} ratios x "
                     f"{args.repeats} repeats): the pool would refill nothing and both modes would run the same "
                     "batch; pass --slots below the episode count or more --repeats")
  old_end_times = None
  if args.old_checkpoint and args.old == "chunks":
    if not args.old_results:
      raise SystemExit("--old_checkpoint with --old chunks needs --old_results FILE:AGENT (the old model's end times)")
    old_end_times = _recorded_end_times(args.old_results, suite, ratios, args.repeats, world.name)
  config, params, label = load_model(args.checkpoint or EMBEDDED_MODEL)
  config = evaluation_config(config, args.world, args.set)
  agent = model_agent(config, params, name=label)
  old_agent, old_label = agent, label
  if args.old_checkpoint:
    old_config, old_params, old_label = load_model(args.old_checkpoint)
    old_config = evaluation_config(old_config, args.world, args.set)
    old_agent = model_agent(old_config, old_params, name=old_label)
  common = dict(chunk_s=args.chunk_s, verbose=not args.quiet)
  print(f"devices {jax.devices()}  suite {suite.tag}  world {world.name}  model {label} ({config.name})  "
        f"old mode: {old_label} ({args.old_options} compile options)  ratios {ratios} x repeats {args.repeats}",
        flush=True)

  new = evaluate(agent, suite, ratios, args.repeats, world, slots=slots, **common)
  t = new["timing"]
  end_times = np.array([r["end_time_s"] for r in new["routes"]])
  route_s = float(end_times.sum())
  old_ends = end_times if old_end_times is None else old_end_times
  old_route_s = float(old_ends.sum())
  old_chunks = math.ceil(float(old_ends.max()) / t["chunk_s"] - 1e-6)
  if args.old == "full":
    with compile_options.choose(args.old_options):
      old = evaluate(old_agent, suite, ratios, args.repeats, world, slots=None, **common)
    o = old["timing"]
    differ = None if args.old_checkpoint else sum(a != b for a, b in zip(old["routes"], new["routes"]))
  else:
    with compile_options.choose(args.old_options):
      old = evaluate(old_agent, suite, ratios, args.repeats, world, slots=None,
                     max_time_s=args.old_chunks * t["chunk_s"], chunk_s=args.chunk_s, verbose=False)
    o = dict(old["timing"])
    o["wall_s"] = old_chunks * float(np.median(o["chunk_wall_s"]))
    o["chunks"], o["sim_s"] = old_chunks, old_chunks * t["chunk_s"]
    o["route_sim_s_per_wall_s"] = old_route_s / o["wall_s"]
    o["dead_fraction"] = 1.0 - old_route_s / (o["slots"] * o["sim_s"])  # a fixed batch: slot-s = B x sim-s
    differ = None

  def row(name, timing, note=""):
    median = float(np.median(timing["chunk_wall_s"]))
    print(f"  {name:18s} slots {timing['slots']:4d}  chunks {timing['chunks']:4d}  median chunk {median:7.2f} s  "
          f"env-s/wall-s {timing['slots'] * timing['chunk_s'] / median:6.2f}  "
          f"route-s/wall-s {timing['route_sim_s_per_wall_s']:6.2f}  wall {timing['wall_s']:7.1f} s  "
          f"dead {100 * timing['dead_fraction']:4.1f} %{note}")

  print(f"{len(end_times)} episodes, {route_s:.0f} s of driving (end times {end_times.min():.0f} to {end_times.max():.0f} s), "
        f"chunk {t['chunk_s']:.1f} s; env-s/wall-s from the median chunk, the rest over the whole run:")
  if args.old_checkpoint:
    print(f"  old mode: {old_label}, {len(old_ends)} episodes, {old_route_s:.0f} s of driving "
          f"(end times {old_ends.min():.0f} to {old_ends.max():.0f} s"
          + (f", from {args.old_results})" if old_end_times is not None else ")"))
  row("old (slots=None)", o, "" if args.old == "full" else f"  (wall = {old_chunks} x median of {args.old_chunks} timed chunks)")
  row(f"new (slots={t['slots']})", t, f"  ({t['refills']} refills, widths {t['widths']})")
  speedup = o["wall_s"] / t["wall_s"]
  if args.old_checkpoint:  # different episodes' lengths: compare the rates, not the wall times
    speedup = t["route_sim_s_per_wall_s"] / o["route_sim_s_per_wall_s"]
  print(f"speedup of the evaluation (route-s per wall-s, new / old): {speedup:.2f}x"
        + ("" if differ is None else f";  episodes whose results differ between the modes: {differ}"))
  out = {"old": o, "new": t, "speedup": speedup, "episodes_differing": differ}
  if args.split:
    split = time_split(agent, suite, ratios, args.repeats, world, decisions=args.decisions, trials=args.trials,
                       slots=slots)
    print(f"per decision ({split['decision_s']:.2f} s of sim) for a batch of {split['batch']}, median of {args.trials}:")
    for key in ("sensors_ms", "model_ms", "sim_ms"):
      print(f"  {key[:-3]:12s} {split[key]:8.1f} ms  ({100 * split['fraction'][key]:.0f} %)")
    print(f"  fused loop {split['fused_ms']:.1f} ms ({split['per_route_ms']:.1f} ms per slot)")
    out["split"] = split
  return out


def _recorded_end_times(spec: str, suite, ratios, repeats: int, world: str):
  """[episodes] end_time_s of one agent's entry in a results.json, refused unless its episodes are these."""
  import numpy as np

  from mfjax.eval.report import episode_differences, read_agent_results

  try:
    name, entry = read_agent_results(spec)
  except ValueError as error:
    raise SystemExit(f"--old_results: {error}")
  wanted = {"suite": {"tag": suite.tag, "seed": suite.seed}, "world": world, "repeats": repeats}
  differ = episode_differences(entry, wanted)
  if [float(r) for r in entry["mask_ratios"]] != [float(r) for r in ratios]:
    differ.append(f"mask ratios {entry['mask_ratios']} vs {list(ratios)}")
  if differ:
    raise SystemExit(f"--old_results {spec} holds other episodes: {', '.join(differ)}")
  return np.array([r["end_time_s"] for r in entry["routes"]], float)


if __name__ == "__main__":
  main()
