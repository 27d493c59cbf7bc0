"""Learning on the cpu preset, in the loop: the MAE reconstruction loss and the waypoint loss fall.

The cpu preset's model at a batch of 4 on frames of the cpu driving world,
rendered in the loop (4 envs, one frame each per update, a ring of 64).
Thresholds are on means of the first and last 10 logged steps.
"""

import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.train import read_metrics, run_training

SMALL_LOOP = ["train.batch_size=4", "train.steps=120", "train.log_every=1", "train.checkpoint_every=120",
              "rollout.num_envs=4", "rollout.frames_per_iteration=1", "rollout.replay_capacity=64",
              "rollout.warmup_frames=64"]


def _first_last(rows, key):
  values = np.array([row[key] for row in rows])
  return float(values[:10].mean()), float(values[-10:].mean())


@pytest.mark.slow
def test_cpu_preset_reconstruction_and_waypoint_losses_fall(tmp_path):
  config = get_config("cpu", overrides=SMALL_LOOP)
  run_training(config, "pretrain", str(tmp_path / "pre"), progress=False)
  rows = read_metrics(str(tmp_path / "pre" / "metrics.jsonl"))
  for key in ("reconstruction_image", "reconstruction_lidar"):
    first, last = _first_last(rows, key)
    assert last < 0.7 * first, (key, first, last)

  run_training(config, "imitation", str(tmp_path / "imi"), init_from=str(tmp_path / "pre"), progress=False)
  rows = read_metrics(str(tmp_path / "imi" / "metrics.jsonl"))
  first, last = _first_last(rows, "waypoints")
  assert last < 0.7 * first, ("waypoints", first, last)
