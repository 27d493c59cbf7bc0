"""The training loop: resume equivalence, no recompilation, checkpoints kept safe, init_from."""

import json

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.train import make_update_fn, parallel_update, read_metrics, run_training, synthetic_batch_fn
from mfjax.train.parallel import data_mesh, replicate, shard_batch

# One xdist work unit with the other files that run the tiny preset's training programs (tests/conftest.py).
pytestmark = pytest.mark.work_unit("tiny_training")


def _max_diff(a, b):
  return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def config():
  return get_config("tiny")


@pytest.mark.slow(seconds=170)
def test_killed_and_resumed_run_ends_where_an_uninterrupted_one_does(config, tmp_path):
  batches = synthetic_batch_fn(config)
  full = run_training(config, "pretrain", str(tmp_path / "full"), batches, progress=False)
  run_training(config, "pretrain", str(tmp_path / "split"), batches, stop_at=2, progress=False)
  with pytest.raises(FileExistsError, match="--resume"):
    run_training(config, "pretrain", str(tmp_path / "split"), batches, progress=False)
  resumed = run_training(config, "pretrain", str(tmp_path / "split"), batches, resume=True, progress=False)
  assert int(resumed.step) == int(full.step) == config.train.steps
  assert _max_diff(resumed.params, full.params) == 0.0
  rows = read_metrics(str(tmp_path / "split" / "metrics.jsonl"))
  assert [row["step"] for row in rows] == [1, 2, 3, 4]
  assert json.loads((tmp_path / "split" / "config.json").read_text())["name"] == "tiny"
  kept = sorted(p.name for p in (tmp_path / "split" / "checkpoints").iterdir() if p.name.isdigit())
  assert kept == ["2", "4"][-config.train.keep_checkpoints :]

  # Imitation from the pretraining run starts from its parameters.
  imitation = run_training(config, "imitation", str(tmp_path / "imitation"), batches, init_from=str(tmp_path / "full"),
                           stop_at=1, progress=False)
  assert int(imitation.step) == 1


def test_the_update_compiles_once():
  """Imitation with masked-input augmentation (a ratio drawn per sample): three steps, one compilation."""
  from mfjax.train.state import config_initialiser, example_inputs

  config = get_config("tiny", overrides=["train.augment_mask_ratio=0.25", "train.augment_ratio_draw=uniform"])
  model, optimizer, init, _ = config_initialiser(config)  # the tiny network's initialiser, shared with the test above
  batches = synthetic_batch_fn(config)
  mesh = data_mesh(1)
  state = replicate(init(example_inputs(config), jax.random.key(0)), mesh)
  step = parallel_update(make_update_fn(model, optimizer, "imitation", axis_name="data"), mesh)
  for i in range(3):
    inputs, labels = batches(i)
    state, metrics = step(state, shard_batch(inputs, mesh), shard_batch(labels, mesh))
  assert step._cache_size() == 1
  assert np.isfinite(float(metrics["total"])) and int(state.step) == 3 and float(metrics["finite"]) == 1.0
  # A corrupted optimizer state: the step's one flag goes down (same program, no new compile).
  poisoned = state.replace(opt_state=jax.tree.map(
      lambda x: x * np.nan if np.issubdtype(x.dtype, np.floating) else x, state.opt_state))
  inputs, labels = batches(3)
  _, metrics = step(poisoned, shard_batch(inputs, mesh), shard_batch(labels, mesh))
  assert float(metrics["finite"]) == 0.0 and step._cache_size() == 1


def test_resume_with_a_different_model_is_refused(config, tmp_path):
  from mfjax.train import Checkpointer

  Checkpointer(str(tmp_path), config).close()
  other = get_config("tiny", overrides=["model.vit_layers=3"])
  with pytest.raises(ValueError, match="model.vit_layers"):
    Checkpointer(str(tmp_path), other, resume=True)


def test_a_run_saved_before_a_config_field_existed_resumes_and_keeps_its_recipe_key(config, tmp_path):
  """A field added since (here train.augment_ratio_draw) reads as its default; a changed field is still refused."""
  from mfjax.configs import config_to_dict
  from mfjax.study.cell import recipe_keys
  from mfjax.train import Checkpointer

  Checkpointer(str(tmp_path), config).close()
  saved = json.loads((tmp_path / "config.json").read_text())
  del saved["train"]["augment_ratio_draw"]
  (tmp_path / "config.json").write_text(json.dumps(saved))
  with pytest.warns(UserWarning, match="no complete checkpoint"):  # no mismatch: the missing field is at its default
    Checkpointer(str(tmp_path), config, resume=True).close()
  assert recipe_keys({"imitation": saved}) == recipe_keys({"imitation": config_to_dict(config)})
  drawn = get_config("tiny", overrides=["train.augment_ratio_draw=uniform"])
  with pytest.raises(ValueError, match="train.augment_ratio_draw"):
    Checkpointer(str(tmp_path), drawn, resume=True)
