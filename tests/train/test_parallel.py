"""1 device vs 2 devices (shard_map and pmap) give the same losses and parameters for the same global batch."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.slow(seconds=180)
@pytest.mark.parametrize("stage", ["pretrain"])
def test_one_and_two_devices_agree(stage, subprocess_env):
  env = subprocess_env("--xla_force_host_platform_device_count=2")
  script = os.path.join(os.path.dirname(__file__), "parallel_check.py")
  result = subprocess.run([sys.executable, script, stage, "2"], capture_output=True, text=True, env=env, timeout=1200)
  assert result.returncode == 0, result.stderr[-3000:]
  out = json.loads(result.stdout.strip().splitlines()[-1])
  assert out["devices"] == 2
  for mode in ("shard_map_2", "pmap_2"):
    # Tolerance: float32 sums in a different order (per-device partial sums + pmean).
    np.testing.assert_allclose(out[mode]["losses"], out["reference"], rtol=1e-5)
    assert out[mode]["max_param_change"] > 1e-3  # the step really moved the parameters
    assert out[mode]["max_param_diff"] < 1e-5 + 1e-3 * out[mode]["max_param_change"], out[mode]


@pytest.mark.slow(seconds=175)
def test_in_loop_training_shards_envs_and_replay_over_two_devices(subprocess_env):
  env = subprocess_env("--xla_force_host_platform_device_count=2")
  script = os.path.join(os.path.dirname(__file__), "rollout_parallel_check.py")
  result = subprocess.run([sys.executable, script], capture_output=True, text=True, env=env, timeout=1200)
  assert result.returncode == 0, result.stderr[-3000:]
  out = json.loads(result.stdout.strip().splitlines()[-1])
  assert out["devices"] == 2 and out["steps"] == 3
  # [devices, capacity per device, H, W, 3], split over the 2 devices.
  assert out["image_shape"] == [2, 8, 32, 128, 3] and out["image_sharding_devices"] == 2
  assert out["image_shard_shape"] == [1, 8, 32, 128, 3]
  # 3 iterations, no warm-up: each device writes its 2 envs x 1 frame per iteration.
  assert out["buffer_size"] == [6, 6] and out["buffer_size_metric"] == 12.0
  assert out["envs_differ"] and out["params_replicated"]
  assert all(np.isfinite(out["losses"]))
