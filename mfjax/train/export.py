"""Driving weights as a small, self-contained file: a run's params without optimizer state or MAE decoder.

    export_driving_model("runs/cpu_imitation", "mfjax/assets/cpu_imitation")   # config.json, params.msgpack, meta.json
    config, params, meta = load_driving_model("mfjax/assets/cpu_imitation")
    predictions, _ = build_model(config).apply(params, inputs)                    # driving mode

Only the parameters the driving forward pass uses are kept (the tree of
`build_model(config).init` at mask ratio 0 without reconstruction): the MAE decoder and
reconstruction heads are pretraining-only. The weights stay float32.
`sha256.json` beside them holds the checksum of each of the three files;
loading verifies it first and raises IntegrityError naming a file whose
bytes changed (a model without it loads with a warning that it is unverified).
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any

import flax.serialization
import jax
import numpy as np

from mfjax.configs import Config, config_from_dict
from mfjax.train.checkpoint import config_to_dict, load_run
from mfjax.integrity import CHECKSUMS, verify_checksums, write_checksums

FILES = ("config.json", "params.msgpack", "meta.json")
# The cpu-preset model trained by the command in BUILD_NOTES.md, shipped for the closed-loop default run.
EMBEDDED_MODEL = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "cpu_imitation")


def driving_params(config: Config, params: Any) -> Any:
  """The subtree of `params` that the driving forward pass reads."""
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch

  inputs = random_batch(jax.random.key(0), config, 1)[0]
  shapes = jax.eval_shape(lambda: build_model(config).init({"params": jax.random.key(0)}, inputs))

  def select(template, tree, path):
    if isinstance(template, dict) or hasattr(template, "keys"):
      missing = [k for k in template if k not in tree]
      if missing:
        raise KeyError(f"params lack {', '.join(path + '/' + k for k in missing)} of the driving model")
      return {k: select(template[k], tree[k], f"{path}/{k}") for k in template}
    if tuple(template.shape) != tuple(np.shape(tree)):
      raise ValueError(f"param {path} has shape {np.shape(tree)}, the driving model needs {template.shape}")
    return np.asarray(tree)

  return select(shapes, params, "")


def export_driving_model(run_dir: str, out_dir: str, step: int | None = None, note: str = "") -> str:
  """Writes config.json, params.msgpack and meta.json of a run's (latest) checkpoint; never overwrites."""
  if os.path.exists(os.path.join(out_dir, "params.msgpack")):
    raise FileExistsError(f"{out_dir} already holds an exported model")
  config, params, step = load_run(run_dir, step)
  params = driving_params(config, params)
  os.makedirs(out_dir, exist_ok=True)
  with open(os.path.join(out_dir, "params.msgpack"), "wb") as f:
    f.write(flax.serialization.msgpack_serialize(params))
  with open(os.path.join(out_dir, "config.json"), "w") as f:
    json.dump(config_to_dict(config), f, indent=2)
  count = sum(x.size for x in jax.tree.leaves(params))
  meta = {"source_run": os.path.basename(os.path.abspath(run_dir)), "step": int(step), "parameters": int(count),
          "note": note}
  with open(os.path.join(out_dir, "meta.json"), "w") as f:
    json.dump(meta, f, indent=2)
  write_checksums(out_dir, FILES)
  return out_dir


def load_driving_model(directory: str) -> tuple[Config, Any, dict]:
  """(config, params, meta) of an exported driving model, its files verified against sha256.json."""
  for name in FILES:
    if not os.path.exists(os.path.join(directory, name)):
      raise FileNotFoundError(f"{directory} lacks {name}: not an exported driving model (export_driving_model)")
  if os.path.exists(os.path.join(directory, CHECKSUMS)):
    verify_checksums(directory)
  else:
    warnings.warn(f"{directory} has no {CHECKSUMS}: loading an unverified model", stacklevel=2)
  with open(os.path.join(directory, "config.json")) as f:
    config = config_from_dict(json.load(f))
  with open(os.path.join(directory, "params.msgpack"), "rb") as f:
    params = flax.serialization.msgpack_restore(f.read())
  with open(os.path.join(directory, "meta.json")) as f:
    meta = json.load(f)
  driving_params(config, params)  # checks the tree and shapes against the config
  return config, params, meta


def load_model(path: str, step: int | None = None) -> tuple[Config, Any, str]:
  """(config, params, label) from an exported driving model or a training run directory."""
  if os.path.exists(os.path.join(path, "params.msgpack")):
    config, params, meta = load_driving_model(path)
    return config, params, f"{meta['source_run']}@{meta['step']}"
  if os.path.isdir(os.path.join(path, "checkpoints")):
    config, params, step = load_run(path, step)
    return config, params, f"{os.path.basename(os.path.abspath(path))}@{step}"
  raise FileNotFoundError(f"{path} is neither a training run directory (checkpoints/) nor an exported model "
                          "(params.msgpack)")
