"""Offline datasets: frames recorded to disk shards and trained from (`--dataset DIR`).

A dataset directory holds `shard_00000.npz`, `shard_00001.npz`, ... Each shard
stores the fields of `SensorInput` and `Labels` under the names
`inputs/<field>` and `labels/<field>`, every array with the frame axis first,
plus `meta.json`, the manifest:

    {"config": "tiny", "frames": 6, "shards": 2,
     "files": {"shard_00000.npz": {"frames": 3, "sha256": "...", "dtypes": {"inputs/image": "float32", ...}}, ...}}

Writing is atomic: a shard is written as `.shard_XXXXX.npz.partial` (a name
the `shard_*.npz` pattern cannot match), synced, renamed, and only then
entered into the manifest (itself replaced atomically). Loading checks, per
shard and naming the shard: its sha256 and dtypes against the manifest (a
shard on disk that the manifest lacks is an error), the frame counts and
shapes against the config, that no float is NaN or inf, and that values lie
in their ranges (images and BEV histograms in [0, 1], class labels below the
config's class counts, depth and heatmaps in [0, 1], centre masks 0 or 1).
Images stored as uint8 are converted explicitly to float32 / 255; a dataset
whose shards mix image dtypes is refused. Datasets without a manifest (older
recordings) load with a warning that they are unverified.

`ShardDataset(dir, config).batch_fn(batch_size, seed)` returns a function
step -> (SensorInput, Labels) that walks a seeded permutation of all frames,
epoch after epoch, so a step's batch depends only on the step (resumable).
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import warnings
from typing import Optional

import numpy as np

from mfjax.configs import Config
from mfjax.exceptions import DatasetError
from mfjax.integrity import sha256_file, write_json_atomic
from mfjax.types import Labels, SensorInput

MANIFEST = "meta.json"


def _read_manifest(directory: str) -> Optional[dict]:
  path = os.path.join(directory, MANIFEST)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    try:
      return json.load(f)
    except ValueError as error:
      raise DatasetError(f"{path} is not a dataset manifest ({error})") from None


def write_shard(directory: str, index: int, inputs: SensorInput, labels: Labels, config: Config) -> str:
  """Writes one shard of frames atomically and enters it into the manifest; refuses to overwrite a shard."""
  os.makedirs(directory, exist_ok=True)
  name = f"shard_{index:05d}.npz"
  path = os.path.join(directory, name)
  if os.path.exists(path):
    raise FileExistsError(f"{path} exists; datasets are never overwritten")
  arrays = {}
  for prefix, tree in (("inputs", inputs), ("labels", labels)):
    for field in dataclasses.fields(tree):
      value = getattr(tree, field.name)
      if value is not None:
        arrays[f"{prefix}/{field.name}"] = np.asarray(value)
  tmp = os.path.join(directory, f".{name}.partial")
  with open(tmp, "wb") as f:  # a file object: np.savez appends no suffix
    np.savez(f, **arrays)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)  # a crash never leaves a half-written shard under a name the loader reads
  meta = _read_manifest(directory) or {"config": config.name, "frames": 0, "shards": 0, "files": {}}
  meta.setdefault("files", {})[name] = {
      "frames": int(inputs.image.shape[0]), "sha256": sha256_file(path),
      "dtypes": {key: str(value.dtype) for key, value in arrays.items()},
  }
  meta["frames"] = sum(entry["frames"] for entry in meta["files"].values())
  meta["shards"] = len(meta["files"])
  write_json_atomic(os.path.join(directory, MANIFEST), meta)
  return path


# (low, high, kind): value ranges of the stored fields; 'int' fields hold class indices in [low, high).
def _ranges(config: Config) -> dict[str, tuple[float, float, str]]:
  m = config.model
  return {
      "inputs/image": (0.0, 1.0, "float"), "inputs/lidar_bev": (0.0, 1.0, "float"),
      "labels/depth": (0.0, 1.0, "float"), "labels/heatmap": (0.0, 1.0, "float"),
      "labels/center_mask": (0.0, 1.0, "mask"), "labels/semantics": (0, m.num_semantic_classes, "int"),
      "labels/bev": (0, m.num_bev_classes, "int"), "labels/yaw_class": (0, m.num_yaw_bins, "int"),
  }


def _shapes(config: Config) -> dict[str, tuple[int, ...]]:
  cam, lid, m = config.camera, config.lidar, config.model
  h, w, s = cam.height // m.perception_stride, cam.width // m.perception_stride, m.bev_label_size
  return {
      "inputs/image": (cam.height, cam.width, 3), "inputs/lidar_bev": (lid.bev_size, lid.bev_size, 2),
      "inputs/target_point": (2,), "labels/waypoints": (m.num_waypoints, 2), "labels/depth": (h, w),
      "labels/semantics": (h, w), "labels/bev": (s, s), "labels/heatmap": (s, s), "labels/center_mask": (s, s),
  }


def _check_values(where: str, name: str, value: np.ndarray, ranges: dict) -> None:
  if np.issubdtype(value.dtype, np.floating) and not np.all(np.isfinite(value)):
    raise DatasetError(f"{where}: field {name} holds NaN or inf")
  if name not in ranges or value.size == 0:
    return
  low, high, kind = ranges[name]
  if kind == "int":
    if not np.issubdtype(value.dtype, np.integer):
      raise DatasetError(f"{where}: field {name} must hold integer class labels, got dtype {value.dtype}")
    if value.min() < low or value.max() >= high:
      raise DatasetError(f"{where}: field {name} holds labels in [{value.min()}, {value.max()}], "
                         f"the config has classes 0..{high - 1}")
  elif kind == "mask" and not np.all((value == 0) | (value == 1)):
    raise DatasetError(f"{where}: field {name} must be 0 or 1")
  elif value.min() < low or value.max() > high:
    hint = " (images in 0-255? store uint8 or divide by 255)" if name == "inputs/image" else ""
    raise DatasetError(f"{where}: field {name} holds values in [{value.min():g}, {value.max():g}], "
                       f"expected [{low:g}, {high:g}]{hint}")


class ShardDataset:
  """All shards of a dataset directory, verified and checked against a config, held in host memory."""

  def __init__(self, directory: str, config: Config):
    if not os.path.isdir(directory):
      raise FileNotFoundError(f"dataset directory {directory} does not exist")
    paths = sorted(glob.glob(os.path.join(directory, "shard_*.npz")))
    if not paths:
      raise FileNotFoundError(f"dataset directory {directory} holds no shard_*.npz files")
    manifest = _read_manifest(directory)
    listed = (manifest or {}).get("files")
    if listed is None:
      warnings.warn(f"{directory} has no shard manifest ({MANIFEST} with 'files'): its shards are not verified",
                    stacklevel=2)
    else:
      names = {os.path.basename(p) for p in paths}
      unlisted, missing = sorted(names - set(listed)), sorted(set(listed) - names)
      if unlisted:
        raise DatasetError(f"{os.path.join(directory, unlisted[0])} is not in {MANIFEST} (left by a crashed "
                           f"recording?); move it away or re-record")
      if missing:
        raise DatasetError(f"{os.path.join(directory, missing[0])} is listed in {MANIFEST} but missing")
    shapes, ranges = _shapes(config), _ranges(config)
    fields: dict[str, list[np.ndarray]] = {}
    dtypes: dict[str, tuple[str, str]] = {}  # field -> (dtype, first shard with it)
    for path in paths:
      name = os.path.basename(path)
      if listed is not None and sha256_file(path) != listed[name]["sha256"]:
        raise DatasetError(f"{path} is corrupted: its sha256 differs from the one in {MANIFEST}")
      try:
        shard = np.load(path)
        arrays = {key: shard[key] for key in shard.files}
      except Exception as error:  # zip or npy damage
        raise DatasetError(f"{path} cannot be read: {error}") from None
      frames = {len(value) for value in arrays.values()}
      if len(frames) != 1:
        raise DatasetError(f"{path}: fields hold different frame counts {sorted(frames)}")
      for key, value in arrays.items():
        if key in dtypes and dtypes[key][0] != str(value.dtype):
          raise DatasetError(f"{path}: field {key} is {value.dtype}, but {dtypes[key][1]} stores it as "
                             f"{dtypes[key][0]}; a dataset must not mix dtypes")
        dtypes.setdefault(key, (str(value.dtype), name))
        if key in shapes and value.shape[1:] != shapes[key]:
          raise DatasetError(f"{path}: field {key} has frame shape {value.shape[1:]}, config {config.name!r} "
                             f"needs {shapes[key]}")
        if key == "inputs/image" and value.dtype == np.uint8:
          value = value.astype(np.float32) / 255.0  # explicit: uint8 images are 0-255
        _check_values(path, key, value, ranges)
        fields.setdefault(key, []).append(value)
    for key in shapes:
      if key not in fields:
        raise DatasetError(f"dataset {directory} lacks field {key}")
    self.arrays = {key: np.concatenate(values) for key, values in fields.items()}
    self.num_frames = len(self.arrays["inputs/image"])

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
