"""The command line shared by `experiments.pretrain` and `experiments.train` (the run: `mfjax.train.loop.train_stage`).

    python -m experiments.pretrain                         # cpu preset, rollouts in the loop
    python -m experiments.pretrain --config tiny --out_dir runs/tiny_pretrain
    python -m experiments.train --init_from runs/cpu_maskfuser_pretrain
    python -m experiments.train --variant transfuser --set train.augment_mask_ratio=0.5
    python -m experiments.pretrain --config tiny --world cpu --set world.traffic.num_vehicles=16 controller.turn_kp=1.0
    python -m experiments.train --dataset data/cpu_expert   # offline shards (experiments.record_dataset)

`--config` is the preset, `--world` swaps in another world preset (default:
the preset's own) and `--set` overrides any field of the config tree, the
world (`world.*`) and the DAgger learner's PID (`controller.*`) included.

A run directory (`--out_dir`, default runs/<config>_<variant>_<stage>) gets
config.json, checkpoints/, metrics.jsonl and loss_curves.png. An existing
run is never overwritten: continue it with `--resume` or choose another
directory. One run at a time may use a directory (RUN/run.lock).

Exit codes: 0 done; 1 a run directory, checkpoint or dataset problem; 2 a bad
argument or config field; 3 a non-finite loss or update (nothing non-finite
is saved); 130 / 143 stopped by Ctrl-C / SIGTERM after a final checkpoint.
Errors print one line.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from typing import Optional, Sequence

from mfjax import compile_cache, errors
from mfjax.configs import VARIANTS, get_config
from mfjax.train.step import Stage

from . import config_flags

STAGE_TEXT = {
    "pretrain": "Stage 1: masked cross-modal (MAE) pretraining: mask train.pretrain_mask_ratio of the tokens, "
                "reconstruct the camera and LiDAR and the auxiliary labels.",
    "imitation": "Stage 2: driving imitation: waypoint L1 plus the auxiliary losses, from --init_from (a pretraining "
                 "run) or from scratch for baselines.",
}


def _positive_int(text: str) -> int:
  value = int(text)
  if value < 1:
    raise argparse.ArgumentTypeError(f"must be >= 1, got {value} (leave it out for all devices)")
  return value


def build_parser(stage: Stage, prog: Optional[str] = None) -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog=prog, description=STAGE_TEXT[stage] + "\n\n" + __doc__.split("\n\n", 1)[1],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  config_flags.add_config(parser, "cpu")
  parser.add_argument("--variant", default="maskfuser", choices=sorted(VARIANTS), help="ablation variant")
  config_flags.add_world(parser, None, " the rollouts drive in")
  config_flags.add_set(parser, "train.batch_size=8 rollout.num_envs=8 world.traffic.num_vehicles=16")
  parser.add_argument("--steps", type=int, help="gradient steps (shortcut for --set train.steps=N)")
  parser.add_argument("--out_dir", help="run directory (default runs/<config>_<variant>_<stage>)")
  parser.add_argument("--resume", action="store_true", help="continue the run in --out_dir from its latest checkpoint")
  if stage == "imitation":
    parser.add_argument("--init_from", help="a run directory (or an exported driving model) whose parameters start "
                        "this run")
  parser.add_argument("--dataset", help="train on recorded shards in this directory instead of in-loop rollouts")
  parser.add_argument("--devices", type=_positive_int, help="devices on the 'data' axis (default all)")
  parser.add_argument("--no_progress", action="store_true", help="no progress bar")
  config_flags.add_compile_cache(parser)
  return parser


def main(stage: Stage, argv: Optional[Sequence[str]] = None, prog: Optional[str] = None) -> str:
  """Parses argv, trains, writes the loss curves; returns the run directory."""
  from mfjax.train.loop import train_stage
  from mfjax.train.parallel import maybe_initialize_distributed

  args = build_parser(stage, prog).parse_args(argv)
  maybe_initialize_distributed()
  compile_cache.enable(args.compile_cache)
  overrides = list(args.set) + ([f"train.steps={args.steps}"] if args.steps is not None else [])
  config = get_config(args.config, args.variant, overrides, world=args.world)  # ConfigError names a bad field before anything is written
  out_dir = args.out_dir or os.path.join("runs", f"{args.config}_{args.variant}_{stage}")
  state, picture = train_stage(config, stage, out_dir, resume=args.resume, init_from=getattr(args, "init_from", None),
                               dataset=args.dataset, num_devices=args.devices, progress=not args.no_progress)
  print(f"{stage}: {int(state.step)} steps in {out_dir}; loss curves in {picture}")
  return out_dir


def one_line_errors(command: Callable[[], object], prog: str) -> int:
  """Runs `command()`; the errors a user can cause, training's included, print one line and give an exit code.

  See `mfjax.errors.one_line_errors`; other exceptions (bugs) keep their traceback.
  """
  from mfjax.exceptions import DatasetError, NonFiniteError, RunLockedError, TrainingInterrupted

  return errors.one_line_errors(command, prog, expected=(DatasetError, RunLockedError, NonFiniteError, TrainingInterrupted),
                                stopped=(TrainingInterrupted,))


def run(stage: Stage, argv: Optional[Sequence[str]] = None, prog: Optional[str] = None) -> int:
  """`main` for the command line: returns the exit code (errors as one line, see `one_line_errors`)."""
  return one_line_errors(lambda: main(stage, argv, prog), prog or f"mfjax {stage}")
