"""The replayed label stream's ring arithmetic against a plain FIFO, and its refusals (no compiles).

That the replay reproduces a real run's ring frame for frame is checked in
tests/train/test_driving.py, on the programs that file has compiled.
"""

import dataclasses

import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.train.data_stream import AT_REST_MPS, LabelStream, check_expert_behaviour, replay_label_stream, ring_means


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


@pytest.mark.parametrize("m,devices", [(1, 1), (3, 1), (2, 2)])
def test_ring_means_match_a_plain_fifo(m, devices):
  """Each device's ring keeps its newest replay_capacity / D frames; the means average the devices' rings."""
  rollout = dataclasses.replace(get_config("tiny").rollout, num_envs=6, frames_per_iteration=2, replay_capacity=40,
                                warmup_frames=20, updates_per_iteration=m)
  per_device = 12 // devices  # frames per collect and device
  rng = np.random.default_rng(0)
  frames = per_device * (2 + 12)  # 2 warm-up collects (20 frames asked, 12 per collect), then 12 collects
  stream = LabelStream(rng.uniform(0, 5, (devices, frames)), rng.uniform(0, 2, (devices, frames)),
                       frames_per_collect=per_device)
  updates = 12 * m
  ring = ring_means(stream, rollout, updates)
  reference = np.mean([fifo_means(stream.label_abs_m[d], stream.speed_mps[d], per_device, 2, 40 // devices, m, updates)
                       for d in range(devices)], axis=0)
  np.testing.assert_array_equal(ring["update"], np.arange(1, updates + 1))
  np.testing.assert_array_equal(ring["ring_frames"], devices * reference[:, 0])
  np.testing.assert_allclose(ring["zero_l1_m"], reference[:, 1], rtol=1e-12)
  np.testing.assert_allclose(ring["speed_mps"], reference[:, 2], rtol=1e-12)
  np.testing.assert_allclose(ring["at_rest"], reference[:, 3], rtol=1e-12)
  assert ring["ring_frames"][0] == 36 and ring["ring_frames"][-1] == 40  # 3 collects of 12, then full
  with pytest.raises(ValueError, match=f"covers {updates} updates"):
    ring_means(stream, rollout, updates + 1)


def test_only_the_expert_behaviour_is_replayed():
  check_expert_behaviour(get_config("cpu"), "imitation")
  check_expert_behaviour(get_config("cpu"), "pretrain")
  with pytest.raises(ValueError, match="DAgger beta 0.5"):
    check_expert_behaviour(get_config("cpu", overrides=["rollout.dagger_beta=0.5"]), "imitation")
  with pytest.raises(ValueError, match="action noise 0.2"):
    check_expert_behaviour(get_config("cpu", overrides=["rollout.pretrain_behaviour=noisy_expert"]), "pretrain")


def test_the_envs_and_the_ring_must_split_over_the_devices():
  with pytest.raises(ValueError, match="must split over 3 devices"):
    replay_label_stream(get_config("tiny"), "imitation", 4, devices=3)
