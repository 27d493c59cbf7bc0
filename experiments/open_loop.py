"""The open-loop proxy: a network's waypoint, BEV, semantics and depth errors on a fixed held-out frame set.

    python -m experiments.open_loop                                     # the embedded cpu model, longset6, 256 frames
    python -m experiments.open_loop --checkpoint RUN --suite longset6 --frames 256 \
        --mask_ratios 0,0.25,0.5,0.75 --damage patch,token --out runs/open_loop/run.json
    python -m experiments.open_loop --cache runs/open_loop/frames_cpu_longset6_256.npz   # render the frames once

The frames: the expert drives the suite's routes in the held-out towns (each
at its suite weather), one frame a second after a 2 s warm-up, time-major,
until --frames; each is the model's undamaged input and the training
labeller's labels. Per mask ratio and --damage mode (the closed loop's,
mfjax.sensors.damage): waypoint L1 (m), BEV IoU (other, road, lane marking)
and mean, semantics mIoU over the classes present, depth L1 (m). See
mfjax/eval/open_loop.py for every definition.

Prints a table (ratio x metric per damage mode) and writes the results as
JSON to --out (default runs/open_loop/<suite>_<timestamp>.json); an existing
file is never overwritten.
"""

from __future__ import annotations

import argparse
import os
import time

from mfjax.integrity import write_new_json

from . import config_flags
from .closed_loop import _damage_modes, _mask_ratios, _positive  # the same argument checks as the closed loop


def table(results: dict) -> str:
  """ratio x metric rows of every damage mode's results."""
  lines = [f"{'damage':<12} {'ratio':>5} {'wp L1 m':>8} {'BEV mIoU':>8} {'road':>6} {'marking':>7} "
           f"{'sem mIoU':>8} {'depth L1 m':>10}"]

  def fmt(x, width, digits=3):
    return f"{'-':>{width}}" if x is None else f"{x:>{width}.{digits}f}"

  for damage, result in results.items():
    for ratio, row in result["ratios"].items():
      bev = row["bev_iou"] or {}
      lines.append(f"{damage:<12} {float(ratio):>5.2f} {fmt(row['waypoint_l1_m'], 8)} {fmt(row['bev_miou'], 8)} "
                   f"{fmt(bev.get('road'), 6)} {fmt(bev.get('lane marking'), 7)} {fmt(row['semantics_miou'], 8)} "
                   f"{fmt(row['depth_l1_m'], 10, 2)}")
  return "\n".join(lines)


def main(argv=None) -> dict:
  from mfjax.eval.suites import SUITES

  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_checkpoint(parser)
  parser.add_argument("--suite", choices=sorted(SUITES), default="longset6")
  config_flags.add_world(parser, "cpu", " the routes are driven in")
  config_flags.add_set(parser, "world.traffic.num_vehicles=8", "overrides of the world the frames are rendered in")
  parser.add_argument("--frames", type=_positive, default=256, help="frames in the held-out set (default 256)")
  parser.add_argument("--mask_ratios", type=_mask_ratios, default=[0.0, 0.25, 0.5, 0.75])
  parser.add_argument("--damage", type=_damage_modes, default=["patch"],
                      help="damage modes, comma-separated (patch, patch_camera, patch_lidar, camera_drop, lidar_drop, "
                           "token; default patch)")
  parser.add_argument("--seed", type=int, default=0,
                      help="the frame set's traffic (closed-loop repeat) and the damage keys (default 0)")
  parser.add_argument("--batch", type=_positive, default=16, help="frames per compiled minibatch (default 16)")
  parser.add_argument("--cache", default=None, help="frame-set .npz: read when present (checksum verified), else written")
  parser.add_argument("--out", default=None, help="results JSON (default runs/open_loop/<suite>_<timestamp>.json)")
  parser.add_argument("--quiet", action="store_true")
  config_flags.add_compile_cache(parser)
  args = parser.parse_args(argv)
  out = args.out or os.path.join("runs", "open_loop", f"{args.suite}_{time.strftime('%Y%m%d_%H%M%S')}.json")
  if os.path.exists(out):
    raise FileExistsError(f"{out} exists; the open-loop results are never overwritten (choose another --out)")

  from mfjax import compile_cache
  from mfjax.checkpoints import EMBEDDED_MODEL, load_model
  from mfjax.eval.agents import ModelAgent
  from mfjax.eval.open_loop import build_frame_set, open_loop_metrics
  from mfjax.eval.suites import get_suite

  from mfjax.configs import evaluation_config

  compile_cache.enable(args.compile_cache)
  config, params, label = load_model(args.checkpoint or EMBEDDED_MODEL, args.step)
  world = evaluation_config(config, args.world, args.set, sections=("world",)).world
  for damage in args.damage:
    try:
      ModelAgent(config=config, damage=damage).check_ratios(args.mask_ratios)  # refuses 'token' without tokens
    except ValueError as error:
      parser.error(f"--damage {damage}: {error}")
  suite = get_suite(args.suite)
  start = time.perf_counter()
  frames = build_frame_set(suite, world, config, args.frames, seed=args.seed, cache=args.cache,
                           verbose=not args.quiet)
  frames_s = time.perf_counter() - start
  results = {}
  for damage in args.damage:
    results[damage] = open_loop_metrics(config, params, frames, args.mask_ratios, damage=damage, seed=args.seed,
                                        batch=args.batch)
    if not args.quiet:
      print(f"  {damage}: {results[damage]['timing']['eval_s']:.0f} s", flush=True)
  record = {"model": label, "config": config.name, "suite": suite.tag, "world": world.name, "frames": frames.num_frames,
            "frame_set_s": frames_s, "cache": args.cache, "results": results}
  try:
    write_new_json(out, record, indent=2)
  except FileExistsError:
    raise FileExistsError(f"{out} exists; the open-loop results are never overwritten (choose another --out)") from None
  print(table(results))
  print(f"frame set {frames_s:.0f} s; wrote {out}")
  return record


if __name__ == "__main__":
  import sys

  from mfjax.errors import one_line_errors
  from mfjax.eval.open_loop import FrameSetMismatch
  from mfjax.eval.suites import SuiteError

  sys.exit(one_line_errors(main, "python -m experiments.open_loop", expected=(FrameSetMismatch, SuiteError)))
