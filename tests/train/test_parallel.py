"""1 device vs 2 devices (shard_map and pmap) give the same losses and parameters for the same global batch."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["pretrain"])
def test_one_and_two_devices_agree(stage):
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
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
