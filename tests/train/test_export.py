"""Run directories and exported driving models load back to the same network."""

import json

import jax
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.synthetic import random_batch
from mfjax.train import Checkpointer, create_train_state, load_run, make_optimizer
from mfjax.train.export import export_driving_model, load_driving_model, load_model


def test_a_saved_run_exports_to_a_driving_model_with_the_same_waypoints(tmp_path):
  config = get_config("tiny", overrides=["model.early_fusion=plain", "model.late_fusion=cnn"])  # no MAE decoder at all
  model = MaskFuser(config)
  inputs = random_batch(jax.random.key(0), config, 2)[0]
  state = create_train_state(model, make_optimizer(config.optimizer, 4), inputs, 0)
  run = tmp_path / "run"
  checkpointer = Checkpointer(str(run), config)
  checkpointer.save(3, state, force=True)
  checkpointer.close()

  loaded_config, params, step = load_run(str(run))
  assert loaded_config == config and step == 3
  export_driving_model(str(run), str(tmp_path / "model"))
  assert sorted(json.loads((tmp_path / "model" / "sha256.json").read_text())["sha256"]) == sorted(
      ["config.json", "meta.json", "params.msgpack"])
  exported_config, exported, meta = load_driving_model(str(tmp_path / "model"))
  assert exported_config == config and meta["step"] == 3 and meta["parameters"] > 0
  waypoints = jax.jit(lambda p: model.apply(p, inputs)[0].waypoints)
  expected = waypoints(state.params)
  for p in (params, exported, load_model(str(tmp_path / "model"))[1], load_model(str(run))[1]):
    np.testing.assert_array_equal(waypoints(p), expected)

  with pytest.raises(FileExistsError):
    export_driving_model(str(run), str(tmp_path / "model"))
  with pytest.raises(FileNotFoundError, match="neither"):
    load_model(str(tmp_path))
  (tmp_path / "model" / "config.json").write_text(json.dumps({"model": {"stem_widht": 8}}))
  from mfjax.configs import ConfigError
  from mfjax.train.export import FILES
  from mfjax.integrity import IntegrityError, write_checksums

  with pytest.raises(IntegrityError, match="config.json is corrupted"):  # an edited file no longer matches
    load_driving_model(str(tmp_path / "model"))
  write_checksums(str(tmp_path / "model"), FILES)  # edited on purpose: unknown fields are still named
  with pytest.raises(ConfigError, match="model.stem_widht"):
    load_driving_model(str(tmp_path / "model"))


def test_the_embedded_model_loads_when_shipped():
  from mfjax.train.export import EMBEDDED_MODEL

  import os

  if not os.path.exists(os.path.join(EMBEDDED_MODEL, "params.msgpack")):
    pytest.skip("no embedded model in this checkout")
  config, params, meta = load_driving_model(EMBEDDED_MODEL)
  inputs = random_batch(jax.random.key(0), config, 1)[0]
  waypoints = jax.jit(MaskFuser(config).apply)(params, inputs)[0].waypoints
  assert waypoints.shape == (1, config.model.num_waypoints, 2) and np.all(np.isfinite(np.asarray(waypoints)))
