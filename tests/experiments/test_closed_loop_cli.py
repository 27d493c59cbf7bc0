"""experiments.closed_loop: a tiny end-to-end run from a training checkpoint to JSON + markdown + GIF (its --help: test_entry_points)."""

import json
import os

import pytest

# One xdist work unit with the other files that run the tiny preset's training programs (tests/conftest.py).
pytestmark = pytest.mark.work_unit("tiny_training")


@pytest.mark.slow(seconds=190)
def test_tiny_end_to_end_writes_json_markdown_and_gif(tmp_path):
  from experiments import closed_loop
  from mfjax.configs import get_config
  from mfjax.train import run_training, synthetic_batch_fn

  config = get_config("tiny")
  run_training(config, "imitation", str(tmp_path / "run"), synthetic_batch_fn(config), progress=False)
  out_dir = str(tmp_path / "eval")
  argv = ["--checkpoint", str(tmp_path / "run"), "--world", "tiny", "--suite", "smoke", "--mask_ratios", "0,0.5",
          "--out_dir", out_dir, "--gif_routes", "0", "--quiet"]
  closed_loop.main(argv)
  with open(os.path.join(out_dir, "results.json")) as f:
    results = json.load(f)
  assert set(results) == {"expert", "model-run-4"}
  model = results["model-run-4"]
  assert model["suite"]["tag"] == "smoke@v1" and set(model["summary"]) == {"0.0", "0.5"}
  assert len(model["routes"]) == 4 and all(r["status"] != "running" for r in model["routes"])
  for r in model["routes"]:
    assert 0.0 <= r["ds"] <= r["rc"] <= 100.0
  table = open(os.path.join(out_dir, "results.md")).read()
  assert "| model-run-4 | 0.5 |" in table and "| expert | 0.0 |" in table
  assert os.path.getsize(os.path.join(out_dir, "model-run-4_r0.5_route0.gif")) > 0
  assert os.path.getsize(os.path.join(out_dir, "expert_r0_route0.gif")) > 0
  with pytest.raises(FileExistsError, match="results.json"):
    closed_loop.main(argv)  # never overwrites
