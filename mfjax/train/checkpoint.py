"""Orbax checkpoints of a training run: one locked writer, the config and stage in every step, checksums.

A run directory holds:

    RUN/run.lock             the writer's pid and host while a run uses the directory (mfjax.train.run_lock)
    RUN/config.json          the full Config of the run (written when it starts fresh)
    RUN/checkpoints/<step>/  orbax checkpoints (the last k), each with the items
        run/                 JSON: {'format', 'config', 'stage'}, the run that wrote this step
        state/               the TrainState (params, optimizer, step, rng)
        loop/                optional: what else an exact resume needs (the envs,
                             the replay buffer and the rollout rng of in-loop training)
        sha256.json          checksums of every file of the step (`mfjax.integrity`),
                             written once the async save has finished
    RUN/broken_checkpoints/  step directories a resume found incomplete, moved aside (never deleted)

Rules:
  * one writer: `Checkpointer` holds RUN/run.lock until `close()`; a second
    writer gets RunLockedError naming the owner;
  * a new run never overwrites what an earlier one saved: starting in a
    directory that holds checkpoints raises unless `resume=True`;
  * `resume=True` continues the latest complete step. Its stored config must
    equal the current one except the bookkeeping fields in `RESUMABLE_FIELDS`,
    and its stored stage must be the current stage; every differing field is
    named. A missing directory is refused; an existing one without checkpoints
    starts fresh with a warning (a run killed before its first save);
  * a step is complete when orbax finalised it and its checksum manifest lists
    files that all exist. Incomplete steps are skipped with a warning naming
    them (and moved aside by a resuming writer); a file whose bytes differ from
    its checksum is an IntegrityError naming the file, never loaded;
  * steps written before the `run` item existed (format 1) are still read,
    with the config from RUN/config.json and a warning that they carry no
    checksums.

Reading a run needs no training code: `mfjax.checkpoints` finds its steps,
its config and its params (`load_run` for evaluation; `restore_params` here,
for `--init_from`, calls its `read_params`). Both read only the params of the
`state` item (orbax's partial restore), so they also load runs whose
optimizer state has another tree, which `--resume` refuses. `--init_from`
also takes an exported driving model (`mfjax.train.export`).
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from mfjax.checkpoints import (RUN_ITEM, checkpoint_steps, is_exported_model, latest_complete_step,
                               load_driving_model, read_params, read_run_item, run_info, verify_step)
from mfjax.configs import Config, config_differences, config_to_dict, upgrade_config_dict
from mfjax.exceptions import CheckpointMismatchError
from mfjax.integrity import write_checksums, write_json_atomic
from mfjax.train.run_lock import RunLock

FORMAT = 2  # 1: state/loop only; 2: + the run item and sha256.json
# Fields a resumed run may change: they decide when to log and save, not what is computed.
RESUMABLE_FIELDS = ("train.log_every", "train.checkpoint_every", "train.keep_checkpoints")
MODEL_SECTIONS = ("camera", "lidar", "model")  # the sections that decide the parameter tree


class Checkpointer:
  """The one writer of a run directory: saves and restores `TrainState`s (see the module docstring)."""

  def __init__(self, run_dir: str, config: Config, resume: bool = False, async_save: bool = True,
               stage: Optional[str] = None):
    self.run_dir = os.path.abspath(run_dir)
    self.directory = os.path.join(self.run_dir, "checkpoints")
    self.config, self.stage = config, stage
    if resume and not os.path.isdir(self.run_dir):
      raise FileNotFoundError(f"--resume: {self.run_dir} does not exist; drop --resume to start a new run there")
    # Multi-host: every process saves through orbax, but only process 0 owns the lock and writes
    # config.json, the checksums and the moves of broken steps (a shared run directory is assumed).
    self.primary = jax.process_index() == 0
    self.lock = RunLock(self.run_dir)
    if self.primary:
      self.lock.acquire()
    try:
      self._open(resume, async_save)
    except BaseException:
      self.lock.release()
      raise
    self._pending: list[int] = []

  def _open(self, resume: bool, async_save: bool) -> None:
    config_path = os.path.join(self.run_dir, "config.json")
    current = config_to_dict(self.config)
    if checkpoint_steps(self.directory) and not resume:
      raise FileExistsError(
          f"{self.directory} already holds checkpoints; pass --resume to continue that run or choose another --out_dir")
    self.resume_step = None
    if resume:
      step, broken = latest_complete_step(self.directory)
      for bad, why in (broken if self.primary else []):  # the writer moves incomplete steps aside so that new saves can use their numbers
        aside = os.path.join(self.run_dir, "broken_checkpoints", f"{bad}.{time.strftime('%Y%m%dT%H%M%S')}")
        os.makedirs(os.path.dirname(aside), exist_ok=True)
        shutil.move(os.path.join(self.directory, str(bad)), aside)
        warnings.warn(f"--resume: checkpoint step {bad} is incomplete ({why}); moved it to {aside}"
                      + (f" and resuming from step {step}" if step is not None else ""), stacklevel=3)
      run = read_run_item(self.directory, step) if step is not None else None
      if run is not None:
        saved, where = run["config"], f"checkpoint step {step}"
      elif os.path.exists(config_path):
        with open(config_path) as f:
          saved, where = json.load(f), config_path
      else:
        saved, where = None, None
      if saved is not None:
        # A config saved before the world and controller sections existed compares as its upgraded form.
        changed = [d for d in config_differences(upgrade_config_dict(saved), current) if d.split(":")[0] not in RESUMABLE_FIELDS]
        if changed:
          raise CheckpointMismatchError(
              f"--resume with a config that differs from {where} in: {'; '.join(changed)}")
      if run is not None and self.stage is not None and run.get("stage") not in (None, self.stage):
        raise CheckpointMismatchError(
            f"--resume: {self.run_dir} is a {run['stage']!r} run (checkpoint step {step}); it cannot continue as "
            f"{self.stage!r} (start {self.stage} in a new --out_dir, e.g. with --init_from {self.run_dir})")
      if step is None:
        warnings.warn(f"--resume: {self.run_dir} holds no complete checkpoint; starting the run from step 0",
                      stacklevel=3)
      self.resume_step = step
    if self.resume_step is None and self.primary:
      os.makedirs(self.run_dir, exist_ok=True)
      write_json_atomic(config_path, current)  # a fresh start: replaces a config.json left by a run with no checkpoint
    options = ocp.CheckpointManagerOptions(
        max_to_keep=self.config.train.keep_checkpoints, create=True, enable_async_checkpointing=async_save)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> Optional[int]:
    """The newest complete step (saved by this writer or found when resuming)."""
    self._finish_pending()
    return latest_complete_step(self.directory)[0]

  def save(self, step: int, state: Any, loop: Any = None, force: bool = False) -> bool:
    """Starts an (async) save of `state` (and `loop`, if given) at `step`; returns whether one was started.

    The step's checksums are written when the save has finished: at the next
    save, `wait()` or `close()`.
    """
    self._finish_pending()
    run = {"format": FORMAT, "config": config_to_dict(self.config), "stage": self.stage}
    items = {"state": ocp.args.StandardSave(state), RUN_ITEM: ocp.args.JsonSave(run)}
    if loop is not None:
      items["loop"] = ocp.args.StandardSave(loop)
    started = self.manager.save(step, args=ocp.args.Composite(**items), force=force)
    if started:
      self._pending.append(int(step))
    return started

  def _finish_pending(self) -> None:
    if not getattr(self, "_pending", None):
      return
    self.manager.wait_until_finished()
    for step in self._pending if self.primary else []:
      step_dir = os.path.join(self.directory, str(step))
      if os.path.isdir(step_dir):
        write_checksums(step_dir)
    self._pending = []

  def restore(self, abstract_state: Any, step: Optional[int] = None, abstract_loop: Any = None) -> Any:
    """Restores the state at `step` (default: the latest complete one), verified, into `abstract_state`'s structure.

    With `abstract_loop`, returns (state, loop); the checkpoint must hold a loop item.
    """
    self._finish_pending()
    if step is None:
      step = self.resume_step if self.resume_step is not None else latest_complete_step(self.directory)[0]
    if step is None:
      raise FileNotFoundError(f"no complete checkpoint in {self.directory}")
    items = {"state": ocp.args.StandardRestore(_abstract(abstract_state))}
    if abstract_loop is not None:
      items["loop"] = ocp.args.StandardRestore(_abstract(abstract_loop))
    verify_step(self.directory, step, tuple(items))
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(**items))
    except ValueError as error:
      if "do not match" not in str(error):
        raise
      raise CheckpointMismatchError(
          f"{self.directory} step {step}: the saved state's tree differs from this run's, so it cannot be resumed "
          f"(a run saved before the optimizer state held its decay step, or by another optimizer). Its params "
          f"still load: start a new run from them with --init_from. Orbax: {str(error)[:600]}") from error
    return restored["state"] if abstract_loop is None else (restored["state"], restored["loop"])

  def wait(self) -> None:
    """Blocks until every started save is on disk with its checksums."""
    self._finish_pending()

  def close(self) -> None:
    """Waits for the saves, closes orbax and releases RUN/run.lock."""
    try:
      self._finish_pending()
      self.manager.close()
    finally:
      self.lock.release()


def _abstract(tree: Any) -> Any:
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _init_source_config(path: str, step: Optional[int] = None) -> Config:
  """The config of an `--init_from` source: a training run's checkpoint, or an exported driving model's config.json."""
  if is_exported_model(path):
    return load_driving_model(path)[0]
  return run_info(path, step)[0]


def check_init_from(path: str, config: Config, step: Optional[int] = None) -> None:
  """Raises CheckpointMismatchError naming every camera/lidar/model field in which path's network differs.

  path: a training run directory or an exported driving model (`mfjax.train.export`).
  """
  saved = _init_source_config(path, step)
  changed = config_differences(config_to_dict(saved), config_to_dict(config), MODEL_SECTIONS)
  if changed:
    raise CheckpointMismatchError(
        f"--init_from {path}: its network differs from this run's in: {'; '.join(changed)} (saved -> this run)")


def restore_params(path: str, params: Any, step: Optional[int] = None, config: Optional[Config] = None) -> Any:
  """Params of a saved run or exported model (for `--init_from`), in the structure of `params`.

  A training run's params are read into the structure, shapes and dtypes of
  `params` (which may be abstract). An exported driving model holds only the
  driving forward pass's subtree: its leaves replace those of `params`
  (concrete: the freshly initialised state's), and the rest, the MAE decoder
  and reconstruction heads, keep their values in `params`. Imitation never
  reads those, so imitation from a run and from its exported model train the
  same driving weights. With `config`, the source must have the same camera,
  lidar and model fields (CheckpointMismatchError naming those that differ)
  instead of a parameter-tree mismatch.
  """
  if config is not None:
    check_init_from(path, config, step)
  if not is_exported_model(path):
    return read_params(path, params, step)[0]
  saved = load_driving_model(path)[1]

  def merge(tree, new, where):
    if not hasattr(tree, "keys"):
      if tuple(np.shape(new)) != tuple(tree.shape) or np.asarray(new).dtype != tree.dtype:
        raise CheckpointMismatchError(f"--init_from {path}: param {where} is {np.asarray(new).dtype}"
                                      f"{list(np.shape(new))}, this run's is {tree.dtype}{list(tree.shape)}")
      return jax.device_put(np.asarray(new), tree.sharding) if hasattr(tree, "sharding") else np.asarray(new)
    unknown = [k for k in new if k not in tree]
    if unknown:
      raise CheckpointMismatchError(f"--init_from {path}: params {', '.join(f'{where}/{k}' for k in unknown)} "
                                    "are not in this run's network")
    return {k: merge(tree[k], new[k], f"{where}/{k}") if k in new else tree[k] for k in tree}

  return merge(params, saved, "")
