"""Orbax checkpoints of a training run: periodic async saves, keep the last k, the config beside them.

A run directory holds:

    RUN/config.json          the full Config of the run (written once, checked on resume)
    RUN/checkpoints/<step>/  orbax checkpoints (the last k), each with the items
        state/               the TrainState (params, optimizer, step, rng)
        loop/                optional: what else an exact resume needs (the envs,
                             the replay buffer and the rollout rng of in-loop training)

`load_run(run_dir)` gives a run's config and params without building its
optimizer or loop (for evaluation and `--init_from`).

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

from mfjax.configs import Config, config_from_dict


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

  def save(self, step: int, state: Any, loop: Any = None, force: bool = False) -> bool:
    """Starts an (async) save of `state` (and `loop`, if given) at `step`; returns whether one was started."""
    items = {"state": ocp.args.StandardSave(state)}
    if loop is not None:
      items["loop"] = ocp.args.StandardSave(loop)
    return self.manager.save(step, args=ocp.args.Composite(**items), force=force)

  def restore(self, abstract_state: Any, step: Optional[int] = None, abstract_loop: Any = None) -> Any:
    """Restores the state at `step` (default: the latest) into the structure of `abstract_state`.

    With `abstract_loop`, returns (state, loop); the checkpoint must hold a loop item.
    """
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    items = {"state": ocp.args.StandardRestore(_abstract(abstract_state))}
    if abstract_loop is not None:
      items["loop"] = ocp.args.StandardRestore(_abstract(abstract_loop))
    restored = self.manager.restore(step, args=ocp.args.Composite(**items))
    return restored["state"] if abstract_loop is None else (restored["state"], restored["loop"])

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _abstract(tree: Any) -> Any:
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _read_only_manager(run_dir: str) -> ocp.CheckpointManager:
  directory = os.path.join(os.path.abspath(run_dir), "checkpoints")
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"{run_dir} holds no checkpoints/ directory (expected a training run directory)")
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(read_only=True))


def _restore_state(run_dir: str, abstract_state: Any, step: Optional[int]) -> tuple[Any, int]:
  """The `state` item of a run's checkpoint at `step` (None: the latest), and that step."""
  manager = _read_only_manager(run_dir)
  step = manager.latest_step() if step is None else step
  if step is None:
    raise FileNotFoundError(f"no checkpoint in {manager.directory}")
  restored = manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(_abstract(abstract_state))))
  manager.close()
  return restored["state"], int(step)


def restore_params(run_dir: str, abstract_state: Any, step: Optional[int] = None) -> Any:
  """Params of a saved run (for `--init_from`), restored into the structure of `abstract_state`."""
  return _restore_state(run_dir, abstract_state, step)[0].params


def load_config(run_dir: str) -> Config:
  """The Config saved beside a run's checkpoints (RUN/config.json)."""
  path = os.path.join(os.path.abspath(run_dir), "config.json")
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path} not found: {run_dir} is not a training run directory")
  with open(path) as f:
    return config_from_dict(json.load(f))


def load_run(run_dir: str, step: Optional[int] = None) -> tuple[Config, Any, int]:
  """(config, params, step) of a saved run, e.g. to evaluate it; step None = the latest checkpoint."""
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch
  from mfjax.train.optimizer import make_optimizer
  from mfjax.train.state import create_train_state

  config = load_config(run_dir)
  model, optimizer = build_model(config), make_optimizer(config.optimizer, config.train.steps)
  abstract = jax.eval_shape(
      lambda: create_train_state(model, optimizer, random_batch(jax.random.key(0), config, 1)[0], 0))
  state, step = _restore_state(run_dir, abstract, step)
  return config, state.params, step
