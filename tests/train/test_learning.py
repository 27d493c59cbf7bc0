"""Learning in the loop: the MAE reconstruction losses and the held-out waypoint error fall.

The tiny preset's model at a batch of 4 on frames of the tiny driving world,
rendered in the loop (4 envs, one frame each per update, a ring of 64), 120
pretraining then 120 imitation steps.

Reconstruction: means of the first and last 10 logged training losses must
fall below 0.7x. Waypoints: the training loss is not comparable over time
here, because the episodes start at rest (near-zero waypoints) and speed up,
so the frames get harder as the run goes on. The waypoint L1 is measured
instead on a fixed set of held-out frames (other envs, spread over the same
span of episode time as training saw), with the parameters imitation starts
from and ends with; it must fall below 0.85x. Both thresholds were chosen
for the cpu preset (0.85 after one measured run there: 2.14 m -> 1.51 m) and
kept unchanged when the test moved to the tiny preset, before its first run.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.models import MaskFuser
from mfjax.train import load_run, read_metrics, run_training
from mfjax.train.driving import DrivingWorld
from mfjax.train.parallel import data_mesh
from mfjax.train.rollout import make_rollout

SMALL_LOOP = ["train.batch_size=4", "train.steps=120", "train.log_every=1", "train.checkpoint_every=120",
              "rollout.num_envs=4", "rollout.frames_per_iteration=1", "rollout.replay_capacity=64",
              "rollout.warmup_frames=64"]


def _first_last(rows, key):
  values = np.array([row[key] for row in rows])
  return float(values[:10].mean()), float(values[-10:].mean())


def _held_out_frames(config, seed=123):
  """64 expert frames of 4 other envs, every 9th of their first 136 (the span 16 + 120 training frames cover)."""
  world = DrivingWorld(config)
  loop = world.init_loop(None, data_mesh(1), seed)
  env_state, policy = jax.tree.map(lambda x: x[0], (loop.env_state, loop.policy_state))
  rollout = jax.jit(make_rollout(world.env, world.frame_fn, world.policy_fn, 136, config.rollout.action_repeat))
  _, _, frames, _ = rollout(None, env_state, policy, jax.random.key(seed))
  rows = (jnp.arange(0, 136, 9)[:, None] * 4 + jnp.arange(4)[None, :]).reshape(-1)  # time-major rows
  return jax.tree.map(lambda x: x[rows], frames)


@pytest.mark.slow(seconds=400)
def test_reconstruction_and_held_out_waypoint_losses_fall(tmp_path):
  config = get_config("tiny", overrides=SMALL_LOOP)
  run_training(config, "pretrain", str(tmp_path / "pre"), progress=False)
  rows = read_metrics(str(tmp_path / "pre" / "metrics.jsonl"))
  for key in ("reconstruction_image", "reconstruction_lidar"):
    first, last = _first_last(rows, key)
    assert last < 0.7 * first, (key, first, last)

  run_training(config, "imitation", str(tmp_path / "imi"), init_from=str(tmp_path / "pre"), progress=False)
  inputs, labels = _held_out_frames(config)
  model = MaskFuser(config)
  l1 = jax.jit(lambda p: jnp.mean(jnp.abs(model.apply(p, inputs)[0].waypoints - labels.waypoints)))
  start, end = float(l1(load_run(str(tmp_path / "pre"))[1])), float(l1(load_run(str(tmp_path / "imi"))[1]))
  print(f"held-out waypoint L1: {start:.3f} m -> {end:.3f} m (ratio {end / start:.3f})")
  assert end < 0.85 * start, ("held-out waypoint L1 (m)", start, end)
