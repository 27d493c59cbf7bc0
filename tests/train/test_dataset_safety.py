"""Dataset shards: atomic writes, a manifest that is checked, and every bad shard named with its field."""

import hashlib
import json
import os

import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.exceptions import DatasetError
from mfjax.train.dataset import ShardDataset, write_shard
from mfjax.types import Labels, SensorInput


@pytest.fixture(scope="module")
def config():
  return get_config("tiny")


@pytest.fixture(scope="module")
def frames(config):
  """Two valid frames of the tiny config, drawn with numpy (no JAX work)."""
  rng, cam, lid, m = np.random.default_rng(0), config.camera, config.lidar, config.model
  h, w, s, b = cam.height // m.perception_stride, cam.width // m.perception_stride, m.bev_label_size, 2
  inputs = SensorInput(image=rng.uniform(size=(b, cam.height, cam.width, 3)).astype(np.float32),
                       lidar_bev=rng.uniform(size=(b, lid.bev_size, lid.bev_size, 2)).astype(np.float32),
                       target_point=rng.uniform(5, 20, size=(b, 2)).astype(np.float32))
  labels = Labels(waypoints=rng.normal(size=(b, m.num_waypoints, 2)).astype(np.float32),
                  depth=rng.uniform(size=(b, h, w)).astype(np.float32),
                  semantics=rng.integers(0, m.num_semantic_classes, (b, h, w), dtype=np.int32),
                  bev=rng.integers(0, m.num_bev_classes, (b, s, s), dtype=np.int32),
                  heatmap=rng.uniform(size=(b, s, s)).astype(np.float32),
                  yaw_class=rng.integers(0, m.num_yaw_bins, (b, s, s), dtype=np.int32),
                  box_regression=rng.normal(size=(b, s, s, 5)).astype(np.float32),
                  center_mask=(rng.uniform(size=(b, s, s)) < 0.05).astype(np.float32))
  return inputs, labels


def _write(directory, frames, config, count=2, **changes):
  inputs, labels = frames
  inputs = inputs.replace(**{k: v for k, v in changes.items() if hasattr(inputs, k)})
  labels = labels.replace(**{k: v for k, v in changes.items() if not hasattr(inputs, k)})
  for index in range(count):
    write_shard(str(directory), index, inputs, labels, config)


def test_the_manifest_lists_frames_dtypes_and_checksums_and_no_temp_file_is_left(tmp_path, config, frames):
  _write(tmp_path, frames, config)
  assert sorted(os.listdir(tmp_path)) == ["meta.json", "shard_00000.npz", "shard_00001.npz"]
  meta = json.loads((tmp_path / "meta.json").read_text())
  assert meta["frames"] == 4 and meta["shards"] == 2
  entry = meta["files"]["shard_00001.npz"]
  assert entry["frames"] == 2 and entry["dtypes"]["inputs/image"] == "float32" and entry["dtypes"]["labels/bev"] == "int32"
  assert entry["sha256"] == hashlib.sha256((tmp_path / "shard_00001.npz").read_bytes()).hexdigest()


def test_crash_artifacts_are_never_read_as_shards(tmp_path, config, frames):
  _write(tmp_path, frames, config)
  (tmp_path / ".shard_00002.npz.partial").write_bytes(b"half a shard")  # this writer's temp name: ignored
  assert ShardDataset(str(tmp_path), config).num_frames == 4
  (tmp_path / "shard_00002.npz.tmp.npz").write_bytes(b"half a shard")  # the old writer's temp name matches the glob
  with pytest.raises(DatasetError, match="shard_00002.npz.tmp.npz is not in meta.json"):
    ShardDataset(str(tmp_path), config)


def test_a_corrupted_or_missing_shard_is_named(tmp_path, config, frames):
  _write(tmp_path, frames, config)
  path = tmp_path / "shard_00001.npz"
  data = bytearray(path.read_bytes())
  data[-200:-150] = bytes(b ^ 0xFF for b in data[-200:-150])
  path.write_bytes(bytes(data))
  with pytest.raises(DatasetError, match="shard_00001.npz is corrupted"):
    ShardDataset(str(tmp_path), config)
  path.unlink()
  with pytest.raises(DatasetError, match="shard_00001.npz is listed in meta.json but missing"):
    ShardDataset(str(tmp_path), config)


@pytest.mark.parametrize("field, value, message", [
    ("semantics", 7, r"labels/semantics holds labels in \[0, 7\], the config has classes 0..6"),
    ("bev", -1, r"labels/bev holds labels in \[-1,"),
    ("depth", 1.5, r"labels/depth holds values in \[.*1.5\], expected \[0, 1\]"),
    ("center_mask", 0.5, "labels/center_mask must be 0 or 1"),
    ("image", 255.0, r"inputs/image holds values .* \(images in 0-255\?"),
])
def test_values_out_of_range_are_refused_naming_the_shard(tmp_path, config, frames, field, value, message):
  inputs, labels = frames
  tree = inputs if hasattr(inputs, field) else labels
  bad = getattr(tree, field).copy()
  bad.flat[0] = value
  _write(tmp_path, frames, config, count=1, **{field: bad})
  with pytest.raises(DatasetError, match="shard_00000.npz: field " + message):
    ShardDataset(str(tmp_path), config)


def test_uint8_images_are_converted_explicitly_and_never_mixed_with_floats(tmp_path, config, frames):
  inputs, labels = frames
  raw = (np.arange(inputs.image.size) % 256).astype(np.uint8).reshape(inputs.image.shape)
  write_shard(str(tmp_path / "u8"), 0, inputs.replace(image=raw), labels, config)
  data = ShardDataset(str(tmp_path / "u8"), config)
  np.testing.assert_array_equal(data.frames(np.arange(2))[0].image, raw.astype(np.float32) / 255.0)
  write_shard(str(tmp_path / "u8"), 1, inputs, labels, config)
  with pytest.raises(DatasetError, match="shard_00001.npz: field inputs/image is float32, but shard_00000.npz "
                                         "stores it as uint8"):
    ShardDataset(str(tmp_path / "u8"), config)


def test_a_dataset_without_a_manifest_loads_with_a_warning(tmp_path, config, frames):
  _write(tmp_path, frames, config, count=1)
  (tmp_path / "meta.json").unlink()
  with pytest.warns(UserWarning, match="not verified"):
    assert ShardDataset(str(tmp_path), config).num_frames == 2
