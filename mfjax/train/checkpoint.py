"""Orbax checkpoints of a training run: periodic async saves, keep the last k, the config beside them.

A run directory holds:

    RUN/config.json          the full Config of the run (written once, checked on resume)
    RUN/checkpoints/<step>/  orbax checkpoints of the TrainState (the last k)

Starting a run in a directory that already holds checkpoints raises unless
`resume=True`, so a new run never overwrites what an earlier one saved.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Optional

import jax
import orbax.checkpoint as ocp

from mfjax.configs import Config


def config_to_dict(config: Config) -> dict:
  """A JSON-ready dict of every config field (tuples become lists)."""
  return json.loads(json.dumps(dataclasses.asdict(config)))


class Checkpointer:
  """Saves and restores `TrainState`s of one run directory (see the module docstring)."""

  def __init__(self, run_dir: str, config: Config, resume: bool = False, async_save: bool = True):
    self.run_dir = os.path.abspath(run_dir)
    self.directory = os.path.join(self.run_dir, "checkpoints")
    config_path = os.path.join(self.run_dir, "config.json")
    existing = os.path.isdir(self.directory) and any(name.isdigit() for name in os.listdir(self.directory))
    if existing and not resume:
      raise FileExistsError(
          f"{self.directory} already holds checkpoints; pass --resume to continue that run or choose another --out_dir"
      )
    if resume and os.path.exists(config_path):
      with open(config_path) as f:
        saved = json.load(f)
      current = config_to_dict(config)
      changed = sorted(
          f"{section}.{key}" for section in current if isinstance(current[section], dict)
          for key in current[section] if saved.get(section, {}).get(key) != current[section][key]
          and section != "train"
      )
      if changed:
        raise ValueError(f"--resume with a config that differs from the saved run in: {', '.join(changed)}")
    os.makedirs(self.run_dir, exist_ok=True)
    if not os.path.exists(config_path):
      with open(config_path, "w") as f:
        json.dump(config_to_dict(config), f, indent=2)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=config.train.keep_checkpoints, create=True, enable_async_checkpointing=async_save
    )
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> Optional[int]:
    return self.manager.latest_step()

  def save(self, step: int, state: Any, force: bool = False) -> bool:
    """Starts an (async) save of `state` at `step`; returns whether one was started."""
    return self.manager.save(step, args=ocp.args.StandardSave(state), force=force)

  def restore(self, abstract_state: Any, step: Optional[int] = None) -> Any:
    """Restores the state at `step` (default: the latest) into the structure of `abstract_state`."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
    return self.manager.restore(step, args=ocp.args.StandardRestore(target))

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def restore_params(run_dir: str, abstract_state: Any, step: Optional[int] = None) -> Any:
  """Params of a saved run (for `--init_from`), restored into the structure of `abstract_state`."""
  directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"{run_dir} holds no checkpoints/ directory (expected a training run directory)")
  manager = ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))
  step = manager.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f"no checkpoint in {directory}")
  target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
  state = manager.restore(step, args=ocp.args.StandardRestore(target))
  manager.close()
  return state.params
