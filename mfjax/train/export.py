"""Driving weights as a small, self-contained file: a run's params without optimizer state or MAE decoder.

    export_driving_model("runs/cpu_imitation", "mfjax/assets/cpu_imitation")   # config.json, params.msgpack, meta.json
    config, params, meta = mfjax.checkpoints.load_driving_model("mfjax/assets/cpu_imitation")
    predictions, _ = build_model(config).apply(params, inputs)                    # driving mode

Only the parameters the driving forward pass uses are kept
(`mfjax.checkpoints.driving_params`: the tree of `build_model(config).init`
at mask ratio 0 without reconstruction): the MAE decoder and reconstruction
heads are pretraining-only. The weights stay float32. `sha256.json` beside
them holds the checksum of each of the three files; loading verifies it
first and raises IntegrityError naming a file whose bytes changed (a model
without it loads with a warning that it is unverified).
"""

from __future__ import annotations

import json
import os

import flax.serialization
import jax

from mfjax.checkpoints import MODEL_FILES, driving_params, load_run
from mfjax.configs import config_to_dict
from mfjax.integrity import write_checksums


def export_driving_model(run_dir: str, out_dir: str, step: int | None = None, note: str = "",
                         extra: dict | None = None) -> str:
  """Writes config.json, params.msgpack and meta.json of a run's (latest) checkpoint; never overwrites.

  extra: more JSON-able entries for meta.json (a study cell keeps its training curve there).
  """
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
          "note": note, **(extra or {})}
  with open(os.path.join(out_dir, "meta.json"), "w") as f:
    json.dump(meta, f, indent=2)
  write_checksums(out_dir, MODEL_FILES)
  return out_dir
