"""The replayed label stream's ring arithmetic against a plain FIFO, and its refusals (no compiles).

That the replay reproduces a real run's ring frame for frame is checked in
tests/train/test_driving.py, on the programs that file has compiled.
"""

import dataclasses

import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.train.data_stream import AT_REST_MPS, LabelStream, check_expert_behaviour, ring_means


def fifo_means(values, speeds, per_collect, warm_collects, capacity, updates_per_iteration, updates):
  """Plain replay: a list as the ring, collect by collect, the means at each update."""
  ring, out, frame = [], [], 0
  for _ in range(warm_collects):
    ring.extend(range(frame, frame + per_collect))
    frame += per_collect
  for u in range(updates):
    if u % updates_per_iteration == 0:
      ring.extend(range(frame, frame + per_collect))
      frame += per_collect
    ring = ring[-capacity:]
    out.append((len(ring), values[ring].mean(), speeds[ring].mean(), (speeds[ring] < AT_REST_MPS).mean()))
  return np.array(out)


@pytest.mark.parametrize("m", [1, 3])
def test_ring_means_match_a_plain_fifo(m):
  rollout = dataclasses.replace(get_config("tiny").rollout, num_envs=3, frames_per_iteration=2, replay_capacity=20,
                                warmup_frames=10, updates_per_iteration=m)
  rng = np.random.default_rng(0)
  frames = 6 * (2 + 12)  # 2 warm-up collects (10 frames asked, 6 per collect), then 12 collects
  stream = LabelStream(rng.uniform(0, 5, frames), rng.uniform(0, 2, frames), frames_per_collect=6)
  updates = 12 * m
  ring = ring_means(stream, rollout, updates)
  reference = fifo_means(stream.label_abs_m, stream.speed_mps, 6, 2, 20, m, updates)
  np.testing.assert_array_equal(ring["update"], np.arange(1, updates + 1))
  np.testing.assert_array_equal(ring["ring_frames"], reference[:, 0])
  np.testing.assert_allclose(ring["zero_l1_m"], reference[:, 1], rtol=1e-12)
  np.testing.assert_allclose(ring["speed_mps"], reference[:, 2], rtol=1e-12)
  np.testing.assert_allclose(ring["at_rest"], reference[:, 3], rtol=1e-12)
  with pytest.raises(ValueError, match=f"covers {updates} updates"):
    ring_means(stream, rollout, updates + 1)


def test_only_the_expert_behaviour_is_replayed():
  check_expert_behaviour(get_config("cpu"), "imitation")
  check_expert_behaviour(get_config("cpu"), "pretrain")
  with pytest.raises(ValueError, match="DAgger beta 0.5"):
    check_expert_behaviour(get_config("cpu", overrides=["rollout.dagger_beta=0.5"]), "imitation")
  with pytest.raises(ValueError, match="action noise 0.2"):
    check_expert_behaviour(get_config("cpu", overrides=["rollout.pretrain_behaviour=noisy_expert"]), "pretrain")
