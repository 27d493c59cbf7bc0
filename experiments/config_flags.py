"""The config flags every entry point shares, so that each means the same thing in every command.

  --config NAME         a `Config` preset (`mfjax.configs.PRESETS`: paper, cpu, cpu_lowres, cpu_2026a, tiny)
  --configs A,B         several `Config` presets (benchmarks that compare them); in the speed benchmarks
                        NAME@xla compiles NAME's programs with XLA's default options instead of mfjax's
                        (`mfjax.compile_options`), so one run times both
  --world NAME          a world preset (`mfjax.configs.WORLD_PRESETS`: paper, cpu, tiny) replacing the config's
                        `world` section
  --checkpoint PATH     a training run directory or an exported model (default: the embedded cpu model);
  --step N              with --checkpoint, its checkpoint step (default: the latest)
  --set FIELD=VALUE ... dotted overrides of any config field, the world and controller included
                        (`world.traffic.num_vehicles=8`, `controller.turn_kp=1.0`); commands that load a
                        trained model accept only `world.*` and `controller.*`
  --compile_cache DIR   the commands that train or drive: where compiled programs are kept between runs
                        (`mfjax.compile_cache`; default runs/jax_cache, or $MFJAX_COMPILE_CACHE); `off` for none

No command defines `--preset`: a world preset is `--world`, a config preset `--config`.
"""

from __future__ import annotations

import argparse
from typing import Optional


def add_config(parser: argparse.ArgumentParser, default: str, what: str = "") -> None:
  from mfjax.configs import PRESETS

  parser.add_argument("--config", default=default, choices=sorted(PRESETS),
                      help=f"config preset{what} (default {default})")


def add_configs(parser: argparse.ArgumentParser, default: str, what: str = "") -> None:
  parser.add_argument("--configs", default=default, help=f"comma-separated config presets{what} (default {default})")


def preset_specs(text: str) -> list[tuple[str, str, str]]:
  """--configs 'A,B@xla' -> [(label, preset, compile options ('mfjax' unless named after '@'))]."""
  from mfjax.compile_options import CHOICES

  specs = []
  for spec in text.split(","):
    name, _, options = spec.partition("@")
    options = options or "mfjax"
    if options not in CHOICES:
      raise SystemExit(f"--configs {spec}: the compile options after '@' must be one of {CHOICES}")
    specs.append((spec_label(name, options), name, options))
  return specs


def spec_label(name: str, options: str) -> str:
  """How a benchmark row names a preset built with `options`: NAME, or NAME@xla."""
  return name if options == "mfjax" else f"{name}@{options}"


def add_world(parser: argparse.ArgumentParser, default: Optional[str], what: str = "") -> None:
  from mfjax.configs import WORLD_PRESETS

  text = "the config's own world" if default is None else default
  parser.add_argument("--world", default=default, choices=sorted(WORLD_PRESETS),
                      help=f"world preset{what} (default {text})")


def add_set(parser: argparse.ArgumentParser, example: str = "world.traffic.num_vehicles=8",
            what: str = "dotted config overrides") -> None:
  parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help=f"{what}, e.g. {example}")


def _cache_dir(text: str) -> str:
  """`mfjax.compile_cache.resolve`'s check of a --compile_cache value, as the parser's error."""
  from mfjax.compile_cache import resolve

  try:
    resolve(text)
  except ValueError as error:
    raise argparse.ArgumentTypeError(str(error)) from None
  return text


def add_compile_cache(parser: argparse.ArgumentParser) -> None:
  """--compile_cache: the directory of compiled programs kept between runs (`mfjax.compile_cache.enable`)."""
  parser.add_argument("--compile_cache", default=None, metavar="DIR", type=_cache_dir,
                      help="keep compiled programs in DIR and reuse them in later runs (default runs/jax_cache, or "
                           "$MFJAX_COMPILE_CACHE); 'off' for none")


def add_checkpoint(parser: argparse.ArgumentParser) -> None:
  """--checkpoint and --step: the trained model a command loads (`mfjax.checkpoints.load_model`)."""
  parser.add_argument("--checkpoint", default=None,
                      help="training run directory or exported model (default: the embedded cpu_lowres-preset "
                           "model, mfjax/assets/cpu_lowres_imitation)")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
