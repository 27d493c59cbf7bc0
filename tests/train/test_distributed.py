"""Multi-host data parallelism: two jax.distributed processes on localhost train like one process."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

SCRIPT = os.path.join(os.path.dirname(__file__), "distributed_check.py")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_on_localhost_match_the_single_process_update():
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  reference = subprocess.run([sys.executable, SCRIPT, "reference"], capture_output=True, text=True, env=env,
                             timeout=300)
  assert reference.returncode == 0, reference.stderr[-3000:]
  port = _free_port()
  workers = [subprocess.Popen([sys.executable, SCRIPT, "worker"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=dict(env, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                                  JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)))
             for i in range(2)]
  outs = []
  try:
    for worker in workers:
      stdout, stderr = worker.communicate(timeout=300)
      assert worker.returncode == 0, stderr[-3000:]
      outs.append(json.loads(stdout.strip().splitlines()[-1]))
  finally:
    for worker in workers:
      worker.kill()
  ref = json.loads(reference.stdout.strip().splitlines()[-1])
  assert ref["processes"] == 1 and ref["devices"] == 1
  for out in outs:
    assert out["distributed"] and out["processes"] == 2 and out["devices"] == 2 and out["local_devices"] == 1
    np.testing.assert_allclose(out["losses"], ref["losses"], rtol=1e-6)
    np.testing.assert_allclose(out["w"], ref["w"], rtol=1e-5, atol=1e-7)  # pmean sums in another order
  assert outs[0]["w"] == outs[1]["w"]  # both hosts hold the same replicated params
  assert max(abs(x) for x in ref["w"]) > 0.05  # the two steps moved the params


def test_half_set_environment_variables_are_named(monkeypatch):
  from mfjax.train.parallel import maybe_initialize_distributed

  monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
  monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
  monkeypatch.delenv("JAX_COORDINATOR_ADDRESS", raising=False)
  assert maybe_initialize_distributed() is False
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "127.0.0.1:1")
  monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
  with pytest.raises(ValueError, match="JAX_PROCESS_ID is not"):
    maybe_initialize_distributed()
