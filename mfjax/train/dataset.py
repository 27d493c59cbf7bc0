"""Offline datasets: frames recorded to disk shards and trained from (`--dataset DIR`).

A dataset directory holds `shard_00000.npz`, `shard_00001.npz`, ... Each shard
stores the fields of `SensorInput` and `Labels` under the names
`inputs/<field>` and `labels/<field>`, every array with the frame axis first,
plus `meta.json` with the config name and the frame count.

`ShardDataset(dir, config).batch_fn(batch_size, seed)` returns a function
step -> (SensorInput, Labels) that walks a seeded permutation of all frames,
epoch after epoch, so a step's batch depends only on the step (resumable).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
from typing import Optional

import numpy as np

from mfjax.configs import Config
from mfjax.types import Labels, SensorInput


def write_shard(directory: str, index: int, inputs: SensorInput, labels: Labels, config: Config) -> str:
  """Writes one shard of frames; refuses to overwrite an existing shard."""
  os.makedirs(directory, exist_ok=True)
  path = os.path.join(directory, f"shard_{index:05d}.npz")
  if os.path.exists(path):
    raise FileExistsError(f"{path} exists; datasets are never overwritten")
  arrays = {}
  for prefix, tree in (("inputs", inputs), ("labels", labels)):
    for field in dataclasses.fields(tree):
      value = getattr(tree, field.name)
      if value is not None:
        arrays[f"{prefix}/{field.name}"] = np.asarray(value)
  tmp = path + ".tmp.npz"
  np.savez(tmp, **arrays)
  os.replace(tmp, path)  # a crash never leaves a half-written shard under the real name
  meta_path = os.path.join(directory, "meta.json")
  meta = {"config": config.name, "frames": 0, "shards": 0}
  if os.path.exists(meta_path):
    with open(meta_path) as f:
      meta = json.load(f)
  meta["frames"] += int(inputs.image.shape[0])
  meta["shards"] += 1
  with open(meta_path, "w") as f:
    json.dump(meta, f, indent=2)
  return path


class ShardDataset:
  """All shards of a dataset directory, checked against a config and held in host memory."""

  def __init__(self, directory: str, config: Config):
    paths = sorted(glob.glob(os.path.join(directory, "shard_*.npz")))
    if not os.path.isdir(directory):
      raise FileNotFoundError(f"dataset directory {directory} does not exist")
    if not paths:
      raise FileNotFoundError(f"dataset directory {directory} holds no shard_*.npz files")
    fields: dict[str, list[np.ndarray]] = {}
    for path in paths:
      with np.load(path) as shard:
        for name in shard.files:
          value = shard[name]
          if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
            raise ValueError(f"{path}: field {name} holds NaN or inf")
          fields.setdefault(name, []).append(value)
    self.arrays = {name: np.concatenate(values) for name, values in fields.items()}
    self.num_frames = len(next(iter(self.arrays.values())))
    for name, value in self.arrays.items():
      if len(value) != self.num_frames:
        raise ValueError(f"{directory}: field {name} has {len(value)} frames, expected {self.num_frames}")
    self._check_shapes(config)

  def _check_shapes(self, config: Config) -> None:
    cam, lid, m = config.camera, config.lidar, config.model
    h, w, s = cam.height // m.perception_stride, cam.width // m.perception_stride, m.bev_label_size
    expected = {
        "inputs/image": (cam.height, cam.width, 3), "inputs/lidar_bev": (lid.bev_size, lid.bev_size, 2),
        "inputs/target_point": (2,), "labels/waypoints": (m.num_waypoints, 2), "labels/depth": (h, w),
        "labels/semantics": (h, w), "labels/bev": (s, s), "labels/heatmap": (s, s), "labels/center_mask": (s, s),
    }
    for name, shape in expected.items():
      if name not in self.arrays:
        raise ValueError(f"dataset lacks field {name}")
      if self.arrays[name].shape[1:] != shape:
        raise ValueError(f"dataset field {name} has frame shape {self.arrays[name].shape[1:]}, config {config.name!r} needs {shape}")

  def frames(self, rows: np.ndarray) -> tuple[SensorInput, Optional[Labels]]:
    """The frames at `rows` as model inputs and labels."""
    take = lambda prefix: {n.split("/", 1)[1]: v[rows] for n, v in self.arrays.items() if n.startswith(prefix + "/")}
    inputs = SensorInput(**take("inputs"))
    label_fields = take("labels")
    return inputs, (Labels(**label_fields) if label_fields else None)

  def batch_fn(self, batch_size: int, seed: int = 0):
    """step -> (inputs, labels): a seeded permutation per epoch, resumable by step."""
    if batch_size > self.num_frames:
      raise ValueError(f"batch of {batch_size} from a dataset of {self.num_frames} frames")
    per_epoch = self.num_frames // batch_size

    def batch(step: int):
      epoch, offset = divmod(step, per_epoch)
      order = np.random.default_rng([seed, epoch]).permutation(self.num_frames)
      return self.frames(order[offset * batch_size : (offset + 1) * batch_size])

    return batch
