"""Entry points run end to end with the tiny preset and fail clearly on bad arguments."""

import json
import os
import subprocess
import sys

import pytest

from experiments import model_demo


def test_model_demo_runs_and_writes_its_pictures(tmp_path):
  model_demo.main(["--config", "tiny", "--steps", "3", "--batch_size", "2", "--out_dir", str(tmp_path)])
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["tokens"] == 8 and summary["steps"] == 3
  assert summary["loss_last"]["total"] < summary["loss_first"]["total"]
  for picture in ("mbt_geometry.png", "masking.png"):
    assert (tmp_path / picture).stat().st_size > 10_000


def test_model_demo_rejects_a_bad_override(tmp_path, capsys):
  from mfjax.configs import ConfigError

  with pytest.raises(ConfigError, match="no field 'vit_layer'"):
    model_demo.main(["--config", "tiny", "--set", "model.vit_layer=2", "--out_dir", str(tmp_path)])
  assert not os.listdir(tmp_path)  # nothing written before the config is known to be good


@pytest.mark.parametrize(
    "module",
    [
        "experiments.model_demo",
        "experiments.bench_model",
        "experiments.bench_env",
        "experiments.bench_sensors",
        "experiments.render_sensors",
        "experiments.pretrain",
        "experiments.train",
        "experiments.record_dataset",
        "experiments.bench_train",
        "mfjax.sim.evaluate",
        "mfjax.sim.render",
    ],
)
def test_help(module):
  result = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=120)
  assert result.returncode == 0 and "usage" in result.stdout
