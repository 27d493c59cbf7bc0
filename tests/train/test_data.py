"""Replay buffer and offline shards: exact ring semantics, round trips, clear errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.synthetic import random_batch
from mfjax.train.dataset import ShardDataset, write_shard
from mfjax.train.replay import replay_add, replay_init, replay_sample


def test_replay_ring_overwrites_the_oldest_and_samples_only_filled_rows():
  buffer = replay_init({"x": jnp.zeros(2), "id": jnp.zeros((), jnp.int32)}, capacity=5)
  add = jax.jit(replay_add)
  buffer = add(buffer, {"x": jnp.ones((3, 2)), "id": jnp.arange(3)})
  assert int(buffer.size) == 3 and int(buffer.insert) == 3
  sample = jax.jit(replay_sample, static_argnums=2)(buffer, jax.random.key(0), 200)
  assert set(np.asarray(sample["id"]).tolist()) == {0, 1, 2}
  buffer = add(buffer, {"x": jnp.ones((3, 2)), "id": jnp.arange(3, 6)})
  assert int(buffer.size) == 5 and int(buffer.insert) == 1
  np.testing.assert_array_equal(buffer.data["id"], [5, 1, 2, 3, 4])  # frame 5 replaced frame 0
  with pytest.raises(ValueError, match="capacity"):
    replay_add(buffer, {"x": jnp.ones((6, 2)), "id": jnp.arange(6)})


def test_shards_round_trip_and_batches_are_a_function_of_the_step(tmp_path):
  config = get_config("tiny")
  for index in range(2):
    inputs, labels = random_batch(jax.random.key(index), config, 3)
    write_shard(str(tmp_path), index, inputs, labels, config)
  with pytest.raises(FileExistsError):
    write_shard(str(tmp_path), 0, inputs, labels, config)
  data = ShardDataset(str(tmp_path), config)
  assert data.num_frames == 6
  batch = data.batch_fn(2, seed=1)
  a, b = batch(4), batch(4)
  np.testing.assert_array_equal(a[0].image, b[0].image)
  seen = np.concatenate([batch(step)[0].target_point for step in range(3)])  # one epoch: every frame once
  assert len({tuple(row) for row in seen.round(6)}) == 6
  np.testing.assert_array_equal(data.frames(np.array([5]))[0].image[0], np.asarray(inputs.image[2]))


def test_bad_datasets_are_reported(tmp_path):
  config = get_config("tiny")
  with pytest.raises(FileNotFoundError, match="does not exist"):
    ShardDataset(str(tmp_path / "missing"), config)
  with pytest.raises(FileNotFoundError, match="no shard"):
    ShardDataset(str(tmp_path), config)
  inputs, labels = random_batch(jax.random.key(0), config, 2)
  write_shard(str(tmp_path), 0, inputs, labels, config)
  with pytest.raises(ValueError, match="inputs/image has frame shape"):
    ShardDataset(str(tmp_path), get_config("cpu"))
  bad = tmp_path / "nan"
  write_shard(str(bad), 0, inputs.replace(image=inputs.image.at[0, 0, 0, 0].set(jnp.nan)), labels, config)
  with pytest.raises(ValueError, match="NaN"):
    ShardDataset(str(bad), config)


def test_masked_input_augmentation_blanks_whole_patches_per_sample():
  from mfjax.train.step import augment_inputs

  config = get_config("tiny")
  inputs, _ = random_batch(jax.random.key(0), config, 2)
  inputs = inputs.replace(image=inputs.image + 1.0)  # no pixel is 0 before masking
  out = augment_inputs(inputs, jax.random.key(1), jnp.arange(2), 0.5, 32, lidar=config.lidar)
  zero_patches = (np.asarray(out.image).reshape(2, 1, 32, 4, 32, 3) == 0).all(axis=(2, 4, 5))
  assert zero_patches.sum(axis=(1, 2)).tolist() == [2, 2]  # 4 - int(4 * 0.5) of 4 camera patches each
  alone = jax.tree.map(lambda x: x[1:], inputs)
  again = augment_inputs(alone, jax.random.key(1), jnp.array([1]), 0.5, 32, lidar=config.lidar)  # sample 1 alone: same damage
  np.testing.assert_array_equal(again.image[0], out.image[1])


def test_uniform_augmentation_draws_each_samples_ratio_and_blanks_its_count():
  from mfjax.train.step import augment_inputs, augment_ratios

  config = get_config("tiny")  # 32 x 128 camera, 32-px patches: 4 camera patches
  inputs, _ = random_batch(jax.random.key(0), config, 8)
  inputs = inputs.replace(image=inputs.image + 1.0)  # no pixel is 0 before masking
  ids = jnp.arange(8)
  assert augment_ratios(jax.random.key(2), ids, 0.75, "fixed") == 0.75
  ratios = np.asarray(augment_ratios(jax.random.key(2), ids, 0.75, "uniform"))
  assert ratios.shape == (8,) and ratios.dtype == np.float32
  assert (ratios >= 0).all() and (ratios < 0.75).all() and len(set(ratios.tolist())) == 8
  out = augment_inputs(inputs, jax.random.key(1), ids, jnp.asarray(ratios), 32, lidar=config.lidar)
  zero_patches = (np.asarray(out.image).reshape(8, 1, 32, 4, 32, 3) == 0).all(axis=(2, 4, 5)).sum(axis=(1, 2))
  expected = 4 - np.floor(4 * (1 - ratios)).astype(int)  # MAE's count at each sample's own ratio
  np.testing.assert_array_equal(zero_patches, expected)
  assert len(set(expected.tolist())) > 1  # the draw spreads the damage over counts (a fixed ratio gives one)
  # Each sample's ratio depends only on (rng, its global id): sample 5 alone draws the same.
  alone = np.asarray(augment_ratios(jax.random.key(2), jnp.array([5]), 0.75, "uniform"))
  assert alone.tolist() == ratios[5:6].tolist()
  with pytest.raises(ValueError, match="augment_ratio_draw"):
    augment_ratios(jax.random.key(2), ids, 0.75, "beta")
