"""Two devices: 1 vs 2 devices (shard_map and pmap) give the same losses and parameters; in-loop training shards.

Both run in one subprocess (`two_device_check.py`, with 2 forced host devices)
that starts from the tiny parameters of this process (`tiny_state`, written
to a file), so it compiles no initialiser of its own.
"""

import json
import os
import subprocess
import sys

import flax.serialization
import jax
import numpy as np
import pytest


@pytest.fixture(scope="module")
def two_devices(subprocess_env, tiny_state, tmp_path_factory):
  env = subprocess_env("--xla_force_host_platform_device_count=2")
  script = os.path.join(os.path.dirname(__file__), "two_device_check.py")
  state_file = tmp_path_factory.mktemp("two_devices") / "tiny_state.msgpack"
  state_file.write_bytes(flax.serialization.msgpack_serialize(
      jax.device_get({"params": tiny_state.params, "rng": tiny_state.rng})))
  result = subprocess.run([sys.executable, script, "pretrain", "2", str(state_file)], capture_output=True, text=True,
                          env=env, timeout=1200)
  assert result.returncode == 0, result.stderr[-3000:]
  out = json.loads(result.stdout.strip().splitlines()[-1])
  assert out["devices"] == 2
  return out


@pytest.mark.slow(seconds=200)
def test_one_and_two_devices_agree(two_devices):
  out = two_devices["update"]
  for mode in ("shard_map_2", "pmap_2"):
    # Tolerance: float32 sums in a different order (per-device partial sums + pmean).
    np.testing.assert_allclose(out[mode]["losses"], out["reference"], rtol=1e-5)
    assert out[mode]["max_param_change"] > 1e-3  # the step really moved the parameters
    assert out[mode]["max_param_diff"] < 1e-5 + 1e-3 * out[mode]["max_param_change"], out[mode]


def test_in_loop_training_shards_envs_and_replay_over_two_devices(two_devices):
  out = two_devices["in_loop"]
  assert out["steps"] == 3
  # [devices, capacity per device, H, W, 3]: the tiny preset's ring of 64 split over the 2 devices.
  assert out["image_shape"] == [2, 32, 32, 128, 3] and out["image_sharding_devices"] == 2
  assert out["image_shard_shape"] == [1, 32, 32, 128, 3]
  # 3 iterations, no warm-up: each device writes its 2 of the 4 envs x 1 frame per iteration.
  assert out["buffer_size"] == [6, 6] and out["buffer_size_metric"] == 12.0
  assert out["envs_differ"] and out["params_replicated"]
  assert all(np.isfinite(out["losses"]))
  # The update is the 2-device shard_map program of the test above: 3 iterations, one compile of each program.
  assert out["cache_sizes"] == {"collect": 1, "sample": 1, "step": 1}
