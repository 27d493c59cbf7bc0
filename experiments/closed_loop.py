"""Closed-loop evaluation on a versioned route suite: driving score, route completion, infractions, GIFs.

    python -m experiments.closed_loop                                   # expert + the embedded cpu model, smoke suite
    python -m experiments.closed_loop --checkpoint runs/cpu_imitation   # expert + your trained model
    python -m experiments.closed_loop --checkpoint RUN --agent model --suite longset6 \
        --mask_ratios 0,0.25,0.5,0.75 --repeats 3 --gif_routes 0,1
    python -m experiments.closed_loop --checkpoint RUN --agent model --damage camera_drop,lidar_drop,token
    python -m experiments.closed_loop --world tiny --set world.traffic.num_vehicles=2 controller.turn_kp=1.0

--world picks the world preset the suite's routes are driven in (the held-out
towns; default cpu); --set changes its fields (`world.*`) and the PID that
drives the model's waypoints (`controller.*`, default: the model's own
config.controller). The network's fields come from the checkpoint.

--damage picks what a mask ratio r hides from the model (mfjax.sensors.damage):
  patch         r of the camera and of the LiDAR BEV patches blanked (and the LiDAR points in them); the default
  patch_camera  r of the camera patches only          patch_lidar  r of the LiDAR patches only
  camera_drop   camera black, LiDAR patches at r      lidar_drop   LiDAR empty, camera patches at r
  token         r of the joint tokens removed before the shared encoder (MAE masking; token models only)
Each mode is one evaluation of the model at every --mask_ratios ratio; its rows are named model-...-<mode>
(no suffix for patch).

Writes results.json, results.md (DS / RC / IS and infractions per km per mask
ratio, mean +- std over repeats) and GIFs into --out_dir (default
runs/closed_loop/<suite>_<timestamp>); an existing results.json is never
overwritten. Compiled programs are kept for later runs in runs/jax_cache
(--compile_cache DIR, or off; mfjax.compile_cache). See mfjax/eval/README.md.
"""

from __future__ import annotations

import argparse
import os
import time

from . import config_flags


def _floats(text: str) -> list[float]:
  values = [float(x) for x in text.split(",") if x.strip()]
  if not values:
    raise argparse.ArgumentTypeError("needs at least one value, e.g. 0 or 0,0.25,0.5")
  return values


def _mask_ratios(text: str) -> list[float]:
  ratios = _floats(text)
  bad = [r for r in ratios if not 0.0 <= r < 1.0]
  if bad:
    raise argparse.ArgumentTypeError(f"ratios must be in [0, 1), got {bad}")
  return ratios


def _positive(text: str) -> int:
  value = int(text)
  if value < 1:
    raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
  return value


def _damage_modes(text: str) -> list[str]:
  from mfjax.sensors.damage import DAMAGE_MODES

  modes = [x.strip() for x in text.split(",") if x.strip()]
  bad = [m for m in modes if m not in DAMAGE_MODES]
  if not modes or bad:
    raise argparse.ArgumentTypeError(f"choose from {', '.join(DAMAGE_MODES)} (comma-separated), got {text!r}")
  return list(dict.fromkeys(modes))


def _ints(text: str) -> list[int]:
  return [int(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> dict:
  from mfjax.eval.suites import SUITES

  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_checkpoint(parser)
  parser.add_argument("--agent", choices=("expert", "model"), default=None,
                      help="only this agent (default: the expert, plus the model when --checkpoint is given)")
  parser.add_argument("--suite", choices=sorted(SUITES), default="smoke")
  config_flags.add_world(parser, "cpu", " the routes are driven in")
  config_flags.add_set(parser, "world.traffic.num_vehicles=8 controller.turn_kp=1.0",
                       "overrides of the world and of the model's controller")
  parser.add_argument("--mask_ratios", type=_mask_ratios, default=[0.0], help="model sensor-damage ratios, e.g. 0,0.25,0.5,0.75")
  parser.add_argument("--damage", type=_damage_modes, default=["patch"],
                      help="model damage modes, comma-separated (see above; default patch)")
  parser.add_argument("--repeats", type=_positive, default=1)
  parser.add_argument("--out_dir", default=None)
  parser.add_argument("--gif_routes", type=_ints, default=[0], help="suite route indices to render as GIFs (default 0; \"\" for none)")
  parser.add_argument("--quiet", action="store_true")
  config_flags.add_compile_cache(parser)
  args = parser.parse_args(argv)
  from mfjax import compile_cache

  compile_cache.enable(args.compile_cache)

  from mfjax.checkpoints import EMBEDDED_MODEL, load_model
  from mfjax.configs import Config, evaluation_config
  from mfjax.eval import ExpertAgent, get_suite, model_agent
  from mfjax.eval.report import run_closed_loop

  world = evaluation_config(Config(), args.world, args.set).world  # a bad override fails before any model loads

  checkpoint = args.checkpoint
  if checkpoint is None and os.path.exists(os.path.join(EMBEDDED_MODEL, "params.msgpack")):
    checkpoint = EMBEDDED_MODEL
  agents = []
  if args.agent in (None, "expert"):
    agents.append(ExpertAgent())
  if args.agent == "model" or (args.agent is None and checkpoint):
    if not checkpoint:
      parser.error("--agent model needs --checkpoint RUN_DIR")
    config, params, label = load_model(checkpoint, args.step)
    config = evaluation_config(config, args.world, args.set)
    for damage in args.damage:
      name = "model-" + label.replace("@", "-") + ("" if damage == "patch" else "-" + damage)
      try:
        agent = model_agent(config, params, name=name, damage=damage)  # refuses 'token' for networks without tokens
        agent.check_ratios(args.mask_ratios)
      except ValueError as error:
        parser.error(f"--damage {damage}: {error}")
      agents.append(agent)
  out_dir = args.out_dir or os.path.join("runs", "closed_loop", f"{args.suite}_{time.strftime('%Y%m%d_%H%M%S')}")
  out = run_closed_loop(agents, get_suite(args.suite), world, args.mask_ratios, args.repeats, out_dir,
                        args.gif_routes, verbose=not args.quiet)
  print(out["table"])
  print(f"wrote {out_dir}/results.json, results.md" + (f" and {len(out['gifs'])} GIFs" if out["gifs"] else ""))
  return out


if __name__ == "__main__":
  import sys

  from mfjax.errors import one_line_errors

  sys.exit(one_line_errors(main, "python -m experiments.closed_loop"))
