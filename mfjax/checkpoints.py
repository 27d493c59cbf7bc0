"""Loading a trained network: its config and params, never its optimizer, with no training code.

    config, params, label = load_model("mfjax/assets/cpu_imitation")   # an exported driving model
    config, params, label = load_model("runs/cpu_imitation")           # a training run's latest complete step
    predictions, _ = build_model(config).apply(params, inputs)           # driving mode

Two kinds of directory hold a network.

A training run (written by `mfjax.train.checkpoint.Checkpointer`):

    RUN/config.json          the full Config of the run
    RUN/checkpoints/<step>/  orbax checkpoints, each with the items
        run/                 JSON: {'format', 'config', 'stage'}, the run that wrote this step
        state/               the TrainState (params, optimizer state, step, rng)
        loop/                optional: the envs, replay buffer and rollout rng of in-loop training
        sha256.json          checksums of every file of the step (`mfjax.integrity`)

A step is complete when orbax finalised it and its checksum manifest lists
files that all exist; `load_run` takes the newest complete step (or the one
asked for) and warns about newer incomplete ones. It verifies the files of
the `state` item, then reads only its params: orbax's partial restore into
the tree of `jax.eval_shape` of the model's initialiser (`param_shapes`), so
no optimizer is built and a run whose optimizer state has any structure
loads. Steps written before the `run` item existed (format 1) are read with
RUN/config.json and a warning that they carry no checksums.

An exported driving model (`mfjax.train.export.export_driving_model`):

    DIR/config.json          the full Config
    DIR/params.msgpack       flax msgpack of the driving forward pass's params (float32)
    DIR/meta.json            {'source_run', 'step', 'parameters', 'note'}
    DIR/sha256.json          checksums of the three files

`load_driving_model` verifies the checksums before it reads a file (a model
without sha256.json loads with a warning that it is unverified) and checks
the params' tree and shapes against the config.

Either way a file whose bytes differ from its checksum is an IntegrityError
naming the file, and is never loaded.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import warnings
from typing import Any, Optional

import flax.serialization
import jax
import numpy as np
import orbax.checkpoint as ocp

from mfjax.configs import Config, config_differences, config_from_dict, initialiser_config, upgrade_config_dict
from mfjax.exceptions import CheckpointMismatchError
from mfjax.integrity import CHECKSUMS, read_checksums, verify_checksums

RUN_ITEM = "run"  # the step item holding {'format', 'config', 'stage'}
MODEL_FILES = ("config.json", "params.msgpack", "meta.json")  # an exported model, besides sha256.json
# The cpu_lowres-preset model trained by the commands in BUILD_NOTES.md, shipped for the closed-loop default run
# (assets/ also holds the two before it: cpu_imitation, the `cpu` preset's, and cpu_2026a_imitation).
EMBEDDED_MODEL = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "cpu_lowres_imitation")


def param_shapes(config: Config, driving: bool = False) -> Any:
  """The ShapeDtypeStruct tree of the network's params (`jax.eval_shape` of its init; nothing is computed).

  Traced once per network in a process: configs that differ only in what the
  network does not read (`initialiser_config`) share one trace.

  driving=False: the tree a training run holds (with the MAE decoder and
  reconstruction heads, as `mfjax.train.state.init_train_state` initialises
  it); driving=True: the params the driving forward pass reads (mask ratio
  0, no reconstruction), which an exported model holds.
  """
  return _param_shapes(initialiser_config(config), driving)


@functools.lru_cache(maxsize=8)
def _param_shapes(config: Config, driving: bool) -> Any:
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch

  model = build_model(config)
  inputs = random_batch(jax.random.key(0), config, 1)[0]
  if driving:
    return jax.eval_shape(lambda: model.init({"params": jax.random.key(0)}, inputs))
  masked = config.model.late_fusion != "cnn"  # CNN late fusion has no tokens to mask and no decoder
  keys = {"params": jax.random.key(0), "masking": jax.random.key(1)}
  return jax.eval_shape(lambda: model.init(keys, inputs, 0.5 if masked else 0.0, masked))


def driving_params(config: Config, params: Any) -> Any:
  """The subtree of `params` that the driving forward pass reads (numpy); KeyError / ValueError name what misfits."""

  def select(template, tree, path):
    if isinstance(template, dict) or hasattr(template, "keys"):
      missing = [k for k in template if k not in tree]
      if missing:
        raise KeyError(f"params lack {', '.join(path + '/' + k for k in missing)} of the driving model")
      return {k: select(template[k], tree[k], f"{path}/{k}") for k in template}
    if tuple(template.shape) != tuple(np.shape(tree)):
      raise ValueError(f"param {path} has shape {np.shape(tree)}, the driving model needs {template.shape}")
    return np.asarray(tree)

  return select(param_shapes(config, driving=True), params, "")


# ----------------------------------------------------------------------------- training runs


def checkpoint_steps(directory: str) -> list[int]:
  """The step numbers under RUN/checkpoints (complete or not), ascending."""
  if not os.path.isdir(directory):
    return []
  return sorted(int(name) for name in os.listdir(directory) if name.isdigit())


def step_problem(step_dir: str) -> Optional[str]:
  """Why a step directory cannot be used (a short phrase), or None when it is complete."""
  if not os.path.isfile(os.path.join(step_dir, "_CHECKPOINT_METADATA")):
    return "orbax never finalised it (no _CHECKPOINT_METADATA)"
  if not os.path.isdir(os.path.join(step_dir, "state")):
    return "it has no state/ item"
  if not os.path.isdir(os.path.join(step_dir, RUN_ITEM)):
    return None  # format 1: nothing more to check
  sums = read_checksums(step_dir)
  if sums is None:
    return f"it has no {CHECKSUMS} (the save did not finish)"
  missing = [name for name in sums if not os.path.isfile(os.path.join(step_dir, name))]
  if missing:
    return f"{len(missing)} file(s) listed in {CHECKSUMS} are missing, e.g. {missing[0]}"
  return None


def latest_complete_step(directory: str, step: Optional[int] = None) -> tuple[Optional[int], list[tuple[int, str]]]:
  """(the newest complete step, or `step` if given and complete; [(newer broken step, why)]).

  A requested `step` that is absent or incomplete raises FileNotFoundError naming it.
  """
  if step is not None:
    problem = "it does not exist" if step not in checkpoint_steps(directory) else step_problem(
        os.path.join(directory, str(step)))
    if problem:
      raise FileNotFoundError(f"checkpoint {os.path.join(directory, str(step))} cannot be used: {problem}")
    return step, []
  broken = []
  for candidate in reversed(checkpoint_steps(directory)):
    problem = step_problem(os.path.join(directory, str(candidate)))
    if problem is None:
      return candidate, broken
    broken.append((candidate, problem))
  return None, broken


def _warn_broken(directory: str, broken: list[tuple[int, str]], using: Optional[int]) -> None:
  for step, why in broken:
    warnings.warn(f"skipping incomplete checkpoint {os.path.join(directory, str(step))}: {why}; "
                  + (f"using step {using}" if using is not None else "no complete step is left"), stacklevel=3)


class _DropReadOnlyNotice(logging.Filter):
  """Drops orbax's warning that a read-only manager's directory is read only (logged on every load)."""

  def filter(self, record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("Given directory is read only")


logging.getLogger("absl").addFilter(_DropReadOnlyNotice())


def read_only_manager(run_dir: str) -> ocp.CheckpointManager:
  """An orbax manager that reads RUN/checkpoints and never writes."""
  directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"{run_dir} holds no checkpoints/ directory (expected a training run directory)")
  # The options orbax would set for read_only itself (it warns when it has to), so loading logs nothing.
  options = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)
  return ocp.CheckpointManager(directory, options=options)


def read_run_item(directory: str, step: int) -> Optional[dict]:
  """The `run` item ({'format', 'config', 'stage'}) of a step of RUN/checkpoints, or None for a format-1 step."""
  if not os.path.isdir(os.path.join(directory, str(step), RUN_ITEM)):
    return None
  manager = read_only_manager(os.path.dirname(directory))
  try:
    return manager.restore(step, args=ocp.args.Composite(**{RUN_ITEM: ocp.args.JsonRestore()}))[RUN_ITEM]
  finally:
    manager.close()


def verify_step(directory: str, step: int, items: tuple[str, ...]) -> None:
  """Checks the files of `items` of a step against its sha256.json (IntegrityError naming a bad file).

  A format-1 step has no checksums: it is read with a warning.
  """
  step_dir = os.path.join(directory, str(step))
  if read_checksums(step_dir) is None:
    warnings.warn(f"{step_dir} was written without checksums (mfjax checkpoint format 1): loading it unverified",
                  stacklevel=3)
    return
  verify_checksums(step_dir, items)


def load_config(run_dir: str) -> Config:
  """The Config saved beside a run's checkpoints (RUN/config.json)."""
  path = os.path.join(os.path.abspath(run_dir), "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path} not found: {run_dir} is not a training run directory")
  with open(path) as f:
    return config_from_dict(json.load(f))


def run_info(run_dir: str, step: Optional[int] = None) -> tuple[Config, Optional[str], int]:
  """(config, stage, step) of a run's checkpoint at `step` (None: the latest complete one), read from the step.

  The step's stored config must agree with RUN/config.json when both exist
  (CheckpointMismatchError naming every differing field). Format-1 steps have
  no stored config or stage: RUN/config.json and None.
  """
  directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"{run_dir} holds no checkpoints/ directory (expected a training run directory)")
  chosen, broken = latest_complete_step(directory, step)
  _warn_broken(directory, broken, chosen)
  if chosen is None:
    raise FileNotFoundError(f"no complete checkpoint in {directory}")
  run = read_run_item(directory, chosen)
  config_path = os.path.join(os.path.abspath(run_dir), "config.json")
  if run is None:
    return load_config(run_dir), None, chosen
  if os.path.exists(config_path):
    with open(config_path) as f:
      on_disk = json.load(f)
    # Compared in the current layout: a resumed run's new steps may follow a config.json of the earlier one.
    changed = config_differences(upgrade_config_dict(run["config"]), upgrade_config_dict(on_disk))
    if changed:
      raise CheckpointMismatchError(
          f"{config_path} describes another run than checkpoint step {chosen}: {'; '.join(changed)} "
          "(checkpoint value -> config.json value)")
  return config_from_dict(run["config"]), run.get("stage"), chosen


def read_params(run_dir: str, abstract_params: Any, step: Optional[int] = None) -> tuple[Any, int]:
  """(params, step): the verified params of a run's checkpoint at `step` (None: the latest complete one).

  Only the `params` subtree of the `state` item is read (orbax's partial
  restore), into the structure, shapes and dtypes of `abstract_params`, on
  the first device.
  """
  directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
  chosen, broken = latest_complete_step(directory, step)
  _warn_broken(directory, broken, chosen)
  if chosen is None:
    raise FileNotFoundError(f"no complete checkpoint in {directory}")
  verify_step(directory, chosen, ("state",))
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  target = {"params": jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract_params)}
  restore_args = jax.tree.map(lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding, global_shape=x.shape, dtype=x.dtype),
                              target)
  manager = read_only_manager(run_dir)
  try:
    restored = manager.restore(chosen, args=ocp.args.Composite(
        state=ocp.args.PyTreeRestore(target, restore_args=restore_args, partial_restore=True)))
  finally:
    manager.close()
  return restored["state"]["params"], int(chosen)


def load_run(run_dir: str, step: Optional[int] = None) -> tuple[Config, Any, int]:
  """(config, params, step) of a saved run, e.g. to evaluate it; step None = the latest complete checkpoint."""
  config, _, step = run_info(run_dir, step)
  params, step = read_params(run_dir, param_shapes(config), step)
  return config, params, step


# ----------------------------------------------------------------------------- exported models


def is_exported_model(path: str) -> bool:
  """Whether path is an exported driving model's directory (`mfjax.train.export`), not a training run."""
  return os.path.isfile(os.path.join(path, "params.msgpack"))


def load_driving_model(directory: str) -> tuple[Config, Any, dict]:
  """(config, params, meta) of an exported driving model, its files verified against sha256.json."""
  for name in MODEL_FILES:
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


def load_model(path: str, step: Optional[int] = None) -> tuple[Config, Any, str]:
  """(config, params, label 'run@step') from an exported driving model or a training run directory."""
  if is_exported_model(path):
    config, params, meta = load_driving_model(path)
    return config, params, f"{meta['source_run']}@{meta['step']}"
  if os.path.isdir(os.path.join(path, "checkpoints")):
    config, params, step = load_run(path, step)
    return config, params, f"{os.path.basename(os.path.abspath(path))}@{step}"
  raise FileNotFoundError(f"{path} is neither a training run directory (checkpoints/) nor an exported model "
                          "(params.msgpack)")
