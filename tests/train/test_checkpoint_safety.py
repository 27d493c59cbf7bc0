"""Checkpoints carry their config, stage and checksums; bad, foreign or half-written steps are named, not trusted.

A small pytree stands in for the TrainState: the Checkpointer saves any
pytree, so no model is compiled here.
"""

import json
import os

import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from mfjax.checkpoints import read_params, run_info
from mfjax.configs import config_to_dict, get_config
from mfjax.exceptions import CheckpointMismatchError, IntegrityError, RunLockedError
from mfjax.train.checkpoint import Checkpointer, restore_params


def _state(value=1.0):
  return {"params": {"w": jnp.full((4, 3), value), "b": jnp.arange(3.0)}, "step": jnp.zeros((), jnp.int32)}


@pytest.fixture(scope="module")
def config():
  return get_config("tiny")


def _run(path, config, steps=(2,), stage="pretrain"):
  checkpointer = Checkpointer(str(path), config, stage=stage)
  for step in steps:
    checkpointer.save(step, _state(step), force=True)
  checkpointer.close()
  return path


def test_a_second_writer_in_the_same_directory_is_refused(config, tmp_path):
  first = Checkpointer(str(tmp_path), config, stage="pretrain")
  with pytest.raises(RunLockedError, match="already held by this process"):
    Checkpointer(str(tmp_path), config, stage="pretrain")
  first.close()
  Checkpointer(str(tmp_path), config, stage="pretrain").close()  # released by close()


def test_resume_checks_the_stored_config_and_stage_field_by_field(config, tmp_path):
  run = _run(tmp_path / "run", config)
  (run / "config.json").unlink()  # the checkpoint itself carries the config
  with pytest.raises(CheckpointMismatchError, match="'pretrain' run.*cannot continue as 'imitation'"):
    Checkpointer(str(run), config, resume=True, stage="imitation")
  other = get_config("tiny", overrides=["train.steps=8", "model.vit_layers=3", "optimizer.learning_rate=0.01"])
  with pytest.raises(CheckpointMismatchError) as error:
    Checkpointer(str(run), other, resume=True, stage="pretrain")
  for field in ("train.steps: 4 -> 8", "model.vit_layers: 2 -> 3", "optimizer.learning_rate: 0.001 -> 0.01"):
    assert field in str(error.value)
  bookkeeping = get_config("tiny", overrides=["train.log_every=2", "train.checkpoint_every=4"])
  resumed = Checkpointer(str(run), bookkeeping, resume=True, stage="pretrain")
  assert resumed.resume_step == 2
  np.testing.assert_array_equal(resumed.restore(_state())["params"]["w"], np.full((4, 3), 2.0))
  resumed.close()


def test_config_json_is_rewritten_on_a_fresh_start_and_checked_against_the_checkpoint(config, tmp_path):
  stale = get_config("tiny", overrides=["model.vit_layers=3"])
  Checkpointer(str(tmp_path), stale, stage="pretrain").close()  # killed before its first checkpoint
  _run(tmp_path, config)  # a new run in the same directory
  assert json.loads((tmp_path / "config.json").read_text())["model"]["vit_layers"] == 2
  loaded, stage, step = run_info(str(tmp_path))
  assert loaded == config and stage == "pretrain" and step == 2
  data = json.loads((tmp_path / "config.json").read_text())
  data["loss"]["bev"] = 0.5
  (tmp_path / "config.json").write_text(json.dumps(data))
  with pytest.raises(CheckpointMismatchError, match=r"loss\.bev: 1\.0 -> 0\.5"):
    run_info(str(tmp_path))


def test_init_from_a_run_of_another_network_names_the_config_fields(config, tmp_path):
  _run(tmp_path, get_config("tiny", overrides=["model.token_dim=16", "model.decoder_dim=16"]))
  with pytest.raises(CheckpointMismatchError, match=r"model\.decoder_dim: 16 -> 32; model\.token_dim: 16 -> 32"):
    restore_params(str(tmp_path), _state()["params"], config=config)


def test_flipped_bytes_in_any_saved_file_fail_naming_the_file(config, tmp_path):
  _run(tmp_path, config)
  step_dir = tmp_path / "checkpoints" / "2"
  assert (step_dir / "sha256.json").exists()
  chunks = sorted(p for p in (step_dir / "state").rglob("*") if p.is_file() and p.stat().st_size > 64
                  and "ocdbt.process_0/d" in str(p))
  target = chunks[0]
  data = bytearray(target.read_bytes())
  data[10:60] = bytes(255 - b for b in data[10:60])  # 50 flipped bytes, same length
  target.write_bytes(bytes(data))
  with pytest.raises(IntegrityError, match=f"{target.name} is corrupted"):
    read_params(str(tmp_path), _state()["params"], None)
  with pytest.raises(IntegrityError, match=f"{target.name} is corrupted"):
    Checkpointer(str(tmp_path), config, resume=True, stage="pretrain").restore(_state())


def test_a_half_written_step_falls_back_to_the_latest_complete_one(config, tmp_path):
  _run(tmp_path, config, steps=(2, 4))
  os.remove(tmp_path / "checkpoints" / "4" / "sha256.json")  # as if killed before the save finished
  os.makedirs(tmp_path / "checkpoints" / "6" / "state")  # a bare directory with a plain step name
  with pytest.warns(UserWarning) as caught:
    params, step = read_params(str(tmp_path), _state()["params"], None)
  assert step == 2 and float(params["w"][0, 0]) == 2.0
  text = " ".join(str(w.message) for w in caught)
  assert "checkpoints/6" in text and "checkpoints/4" in text and "sha256.json" in text
  with pytest.raises(FileNotFoundError, match="checkpoints/4 cannot be used"):
    read_params(str(tmp_path), _state()["params"], 4)
  with pytest.warns(UserWarning, match="moved it to"):
    resumed = Checkpointer(str(tmp_path), config, resume=True, stage="pretrain")
  assert resumed.resume_step == 2 and sorted(os.listdir(tmp_path / "checkpoints")) == ["2"]
  assert len(os.listdir(tmp_path / "broken_checkpoints")) == 2  # kept, never deleted
  resumed.save(4, _state(9.0), force=True)  # the step number is free again
  resumed.close()
  assert run_info(str(tmp_path))[2] == 4


def test_resume_on_a_missing_or_empty_directory_says_so(config, tmp_path):
  with pytest.raises(FileNotFoundError, match="does not exist; drop --resume"):
    Checkpointer(str(tmp_path / "typo"), config, resume=True)
  with pytest.warns(UserWarning, match="no complete checkpoint; starting the run from step 0"):
    Checkpointer(str(tmp_path), config, resume=True).close()


def test_checkpoints_of_the_first_format_still_load_with_a_warning(config, tmp_path):
  manager = ocp.CheckpointManager(str(tmp_path / "checkpoints"), options=ocp.CheckpointManagerOptions(create=True))
  manager.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave(_state(3.0))), force=True)
  manager.close()
  (tmp_path / "config.json").write_text(json.dumps(config_to_dict(config)))
  assert run_info(str(tmp_path)) == (config, None, 3)
  with pytest.warns(UserWarning, match="without checksums"):
    params, step = read_params(str(tmp_path), _state()["params"], None)
  assert step == 3 and float(params["w"][0, 0]) == 3.0


def test_params_load_from_a_state_of_another_tree_but_resuming_it_is_refused(config, tmp_path):
  """E.g. a run saved before the optimizer state held its decay step: evaluation and init_from read the params only."""
  older = dict(_state(5.0), opt_state={"count": jnp.zeros((), jnp.int32)})
  checkpointer = Checkpointer(str(tmp_path), config, stage="pretrain")
  checkpointer.save(2, older, force=True)
  checkpointer.close()
  params, step = read_params(str(tmp_path), _state()["params"], None)
  assert step == 2 and float(params["w"][0, 0]) == 5.0 and set(params) == {"w", "b"}
  np.testing.assert_array_equal(restore_params(str(tmp_path), _state()["params"], config=config)["b"], np.arange(3.0))
  resumed = Checkpointer(str(tmp_path), config, resume=True, stage="pretrain")
  with pytest.raises(CheckpointMismatchError, match="cannot be resumed.*--init_from"):
    resumed.restore(_state())
  resumed.close()
