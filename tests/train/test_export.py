"""Run directories and exported driving models load back to the same network, without training code."""

import json
import os
import subprocess
import sys

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.checkpoints import EMBEDDED_MODEL, MODEL_FILES, load_driving_model, load_model, load_run
from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.synthetic import random_batch
from mfjax.train import Checkpointer, make_optimizer
from mfjax.train.export import export_driving_model
from mfjax.train.state import TrainState


def test_a_saved_run_exports_to_a_driving_model_with_the_same_waypoints(tmp_path, host_params):
  config = get_config("tiny", overrides=["model.early_fusion=plain", "model.late_fusion=cnn"])  # no MAE decoder at all
  model = MaskFuser(config)
  inputs = random_batch(jax.random.key(0), config, 2)[0]
  params = host_params(jax.eval_shape(lambda x: model.init(jax.random.key(0), x), inputs))  # no initialiser compile
  optimizer = make_optimizer(config.optimizer, 4)
  state = TrainState(params=params, opt_state=jax.jit(optimizer.init)(params), step=jnp.zeros((), jnp.int32),
                     rng=jax.random.key_data(jax.random.key(0)))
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
  from mfjax.exceptions import IntegrityError
  from mfjax.integrity import write_checksums

  with pytest.raises(IntegrityError, match="config.json is corrupted"):  # an edited file no longer matches
    load_driving_model(str(tmp_path / "model"))
  write_checksums(str(tmp_path / "model"), MODEL_FILES)  # edited on purpose: unknown fields are still named
  with pytest.raises(ConfigError, match="model.stem_widht"):
    load_driving_model(str(tmp_path / "model"))


def test_the_embedded_model_loads_when_shipped():
  if not os.path.exists(os.path.join(EMBEDDED_MODEL, "params.msgpack")):
    pytest.skip("no embedded model in this checkout")
  config, params, meta = load_driving_model(EMBEDDED_MODEL)
  inputs = random_batch(jax.random.key(0), config, 1)[0]
  waypoints = jax.jit(MaskFuser(config).apply)(params, inputs)[0].waypoints
  assert waypoints.shape == (1, config.model.num_waypoints, 2) and np.all(np.isfinite(np.asarray(waypoints)))


# Loads a run directory and the embedded model in a fresh interpreter, then checks that no training module
# (nor optax, which builds optimizers) was imported on the way.
_LOAD_SCRIPT = """
import os, sys
import flax.serialization
from mfjax.checkpoints import EMBEDDED_MODEL, load_model
out = sys.argv[2]
for name, path in (("run", sys.argv[1]), ("embedded", EMBEDDED_MODEL)):
  if name == "run" or os.path.exists(os.path.join(path, "params.msgpack")):
    config, params, label = load_model(path)
    open(os.path.join(out, name + ".msgpack"), "wb").write(flax.serialization.msgpack_serialize(params))
    print(name, label)
loaded = sorted(m for m in sys.modules if m.startswith("mfjax.train") or m == "optax")
assert not loaded, loaded
"""


def test_loading_a_model_imports_no_training_code_and_gives_the_saved_params(tmp_path, tiny_config, tiny_state):
  state = tiny_state  # MaskFuser with the MAE decoder: the run holds every pretraining param
  run = tmp_path / "run"
  checkpointer = Checkpointer(str(run), tiny_config)
  checkpointer.save(2, state, force=True)
  checkpointer.close()
  result = subprocess.run([sys.executable, "-c", _LOAD_SCRIPT, str(run), str(tmp_path)], capture_output=True,
                          text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-3000:]
  assert "run run@2" in result.stdout
  restored = flax.serialization.msgpack_restore((tmp_path / "run.msgpack").read_bytes())
  assert jax.tree.structure(restored) == jax.tree.structure(jax.device_get(state.params))
  jax.tree.map(np.testing.assert_array_equal, restored, jax.device_get(state.params))
  if os.path.exists(os.path.join(EMBEDDED_MODEL, "params.msgpack")):
    with open(os.path.join(EMBEDDED_MODEL, "params.msgpack"), "rb") as f:
      shipped = flax.serialization.msgpack_restore(f.read())
    jax.tree.map(np.testing.assert_array_equal, flax.serialization.msgpack_restore(
        (tmp_path / "embedded.msgpack").read_bytes()), shipped)
