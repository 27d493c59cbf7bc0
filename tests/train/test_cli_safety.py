"""The training command line: one-line errors with exit codes, refused before any compile or write."""

import argparse
import json
import os
import socket
import subprocess
import sys

import jax.numpy as jnp
import pytest

from mfjax.configs import get_config
from mfjax.errors import exit_code
from mfjax.train.checkpoint import Checkpointer
from experiments.training_cli import run
from mfjax.train.run_lock import LOCK_FILE
from mfjax.exceptions import NonFiniteError, TrainingInterrupted

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _error_line(capsys):
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "Traceback" not in err[0], err
  return err[0]


def test_a_bad_config_field_prints_one_line_and_exits_2(tmp_path, capsys):
  out = tmp_path / "run"
  assert run("pretrain", ["--config", "tiny", "--set", "model.vit_layer=2", "--out_dir", str(out)], prog="p") == 2
  assert _error_line(capsys).startswith("p: error: override model.vit_layer: ModelConfig has no field 'vit_layer'")
  assert run("pretrain", ["--config", "tiny", "--set", "world.traffic.num_vehicles=0", "--out_dir", str(out)], prog="p") == 2
  assert "traffic: need at least one vehicle and pedestrian slot" in _error_line(capsys)
  with pytest.raises(SystemExit) as exit:
    run("pretrain", ["--config", "tiny", "--world", "nope", "--out_dir", str(out)], prog="p")
  assert exit.value.code == 2 and "--world: invalid choice: 'nope'" in capsys.readouterr().err
  assert run("pretrain", ["--config", "tiny", "--set", "optimizer.learning_rate=1e999", "--out_dir", str(out)]) == 2
  assert "optimizer.learning_rate must be finite and > 0, got inf" in _error_line(capsys)
  assert not out.exists()  # nothing written


def test_devices_0_and_resume_of_a_missing_run_are_refused(tmp_path, capsys):
  with pytest.raises(SystemExit) as stop:
    run("pretrain", ["--config", "tiny", "--devices", "0"])
  assert stop.value.code == 2 and "--devices: must be >= 1, got 0" in capsys.readouterr().err
  assert run("pretrain", ["--config", "tiny", "--resume", "--out_dir", str(tmp_path / "typo")], prog="p") == 1
  assert "--resume: " in _error_line(capsys) and not (tmp_path / "typo").exists()


def test_init_from_a_run_of_another_network_names_the_fields(tmp_path, capsys):
  other = get_config("tiny", overrides=["model.vit_layers=3"])
  checkpointer = Checkpointer(str(tmp_path / "pre"), other, stage="pretrain")
  checkpointer.save(2, {"w": jnp.ones(2)}, force=True)
  checkpointer.close()
  argv = ["--config", "tiny", "--init_from", str(tmp_path / "pre"), "--out_dir", str(tmp_path / "imi")]
  assert run("imitation", argv, prog="t") == 1
  assert "its network differs from this run's in: model.vit_layers: 3 -> 2" in _error_line(capsys)
  assert not (tmp_path / "imi").exists()


def test_a_directory_in_use_by_another_live_process_is_refused(tmp_path, capsys):
  child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
  try:
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": child.pid, "host": socket.gethostname(), "started": "x"}))
    assert run("pretrain", ["--config", "tiny", "--out_dir", str(tmp_path), "--no_progress"], prog="p") == 1
    assert f"is in use by pid {child.pid}" in _error_line(capsys)
  finally:
    child.kill()
    child.wait()
  assert not (tmp_path / "checkpoints").exists()


def test_exit_codes_of_early_stops():
  import signal

  assert exit_code(TrainingInterrupted("x", signal.SIGINT)) == 130
  assert exit_code(TrainingInterrupted("x", signal.SIGTERM)) == 143
  assert exit_code(NonFiniteError("x")) == 3 and exit_code(KeyboardInterrupt()) == 130


def test_closed_loop_mask_ratios_need_a_value_in_range():
  from experiments.closed_loop import _mask_ratios

  assert _mask_ratios("0,0.25, 0.5") == [0.0, 0.25, 0.5]
  for text, message in (("", "at least one value"), (",", "at least one value"), ("0,1.0", r"\[0, 1\), got \[1.0\]")):
    with pytest.raises(argparse.ArgumentTypeError, match=message):
      _mask_ratios(text)


def test_importing_the_world_prints_no_optional_backend_noise():
  out = subprocess.run([sys.executable, "-c", "import mfjax, mujoco.mjx.warp"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  assert "Failed to import" not in out.stdout + out.stderr


def test_run_training_refuses_a_bad_world_before_writing(tmp_path):
  import dataclasses

  from mfjax.configs import ConfigError, get_world_config
  from mfjax.train.loop import run_training

  world = dataclasses.replace(get_world_config("tiny"), num_eval_towns=0)  # not validated until the run starts
  with pytest.raises(ConfigError, match="num_eval_towns"):
    run_training(dataclasses.replace(get_config("tiny"), world=world), "pretrain", str(tmp_path / "run"))
  assert not (tmp_path / "run").exists()
