"""Training on the driving world in the loop: the CLI stages, exact resume, the behaviour policy, bad input, learning.

The tests share the tiny preset's compiled programs (run_training keeps them
per program config in a process), so they stay in one file, in this order: the
entry-point test compiles both stages, the later ones reuse them. The file is
one xdist work unit with the other files that run those programs
(their `work_unit` mark, tests/conftest.py), so whichever of them runs first
compiles what they share.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.checkpoints import driving_params, load_run
from mfjax.configs import ConfigError, get_config
from mfjax.models import MaskFuser
from mfjax.train import program_config, read_metrics, run_training
from experiments.training_cli import main
from mfjax.train.driving import DrivingWorld
from mfjax.train.export import export_driving_model
from mfjax.train.loop import _programs
from mfjax.train.parallel import data_mesh
from mfjax.train.rollout import make_rollout

# One xdist work unit with the other files that run the tiny preset's training programs (tests/conftest.py).
pytestmark = pytest.mark.work_unit("tiny_training")


# Device 0's slice of a sharded loop state: one compiled program (indexing eagerly compiles one per leaf).
_device0 = jax.jit(lambda tree: jax.tree.map(lambda x: x[0], tree))


def _max_diff(a, b):
  return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.slow(seconds=340)
def test_pretrain_then_train_through_the_entry_points(tmp_path):
  pre, imi = str(tmp_path / "pre"), str(tmp_path / "imi")
  main("pretrain", ["--config", "tiny", "--out_dir", pre, "--no_progress"])
  rows = read_metrics(os.path.join(pre, "metrics.jsonl"))
  assert [r["step"] for r in rows] == [1, 2, 3, 4]
  assert all(r["reconstruction_image"] > 0 and r["reconstruction_lidar"] > 0 for r in rows)
  # 56 warm-up frames, then 4 envs x 1 frame per iteration into a ring of 64.
  assert [r["buffer_size"] for r in rows] == [60.0, 64.0, 64.0, 64.0]
  assert all(np.isfinite(r["total"]) and r["samples_per_s"] > 0 and r["frames_per_s"] > 0 for r in rows)
  assert sorted(os.listdir(os.path.join(pre, "checkpoints"))) == ["2", "4"]
  assert os.path.getsize(os.path.join(pre, "loss_curves.png")) > 5_000
  saved = json.load(open(os.path.join(pre, "config.json")))
  assert saved["world"]["name"] == "tiny" and "world" not in saved["rollout"]  # the world is a section of the tree

  # The tiny preset's 4 steps: the same programs as the in-loop resume test below, which reuses them.
  main("imitation", ["--config", "tiny", "--init_from", pre, "--out_dir", imi, "--no_progress"])
  rows = read_metrics(os.path.join(imi, "metrics.jsonl"))
  assert [r["step"] for r in rows] == [1, 2, 3, 4] and "reconstruction_image" not in rows[0]
  assert rows[0]["waypoints"] > 0

  # From the pretraining's exported driving model (no MAE decoder: a study cell's store) imitation trains the same
  # driving weights as from the run itself.
  exported, imi_exported = str(tmp_path / "pre_exported"), str(tmp_path / "imi_exported")
  export_driving_model(pre, exported, extra={"curve": [{"step": 4, "total": 1.5}]})
  assert json.load(open(os.path.join(exported, "meta.json")))["curve"] == [{"step": 4, "total": 1.5}]
  main("imitation", ["--config", "tiny", "--init_from", exported, "--out_dir", imi_exported, "--no_progress"])
  config, from_run, _ = load_run(imi)
  _, from_exported, _ = load_run(imi_exported)
  assert _max_diff(driving_params(config, from_run), driving_params(config, from_exported)) == 0.0

  # A second pretraining run into the same directory refuses before touching anything.
  before = sorted(os.listdir(os.path.join(pre, "checkpoints")))
  with pytest.raises(FileExistsError, match="--resume"):
    main("pretrain", ["--config", "tiny", "--out_dir", pre, "--no_progress"])
  assert sorted(os.listdir(os.path.join(pre, "checkpoints"))) == before


@pytest.mark.slow(seconds=240)
def test_in_loop_run_killed_and_resumed_ends_where_an_uninterrupted_one_does(tmp_path):
  """Resume restores the envs, the replay ring and the rollout rng, so later frames and updates match.

  All runs of one config in a process (here three, and any earlier test's) share one compiled program each for
  collecting frames (warm-up and iterations), sampling and updating: run_training keeps its programs.
  The uninterrupted run's saved ring also checks `mfjax.train.data_stream`'s sensor-free replay of its frames
  (the tiny preset rotates the imitation frames' LiDAR and waypoint labels, so the rotation is covered).
  """
  import orbax.checkpoint as ocp

  from mfjax.train.data_stream import replay_label_stream, ring_means

  config = get_config("tiny")
  full = run_training(config, "imitation", str(tmp_path / "full"), progress=False)
  run_training(config, "imitation", str(tmp_path / "split"), stop_at=2, progress=False)
  resumed = run_training(config, "imitation", str(tmp_path / "split"), resume=True, progress=False)
  programs = _programs(program_config(config), "imitation", data_mesh(1), "shard_map")
  assert programs.loop.cache_sizes() == {"collect": 1, "sample": 1, "step": 1}
  assert programs.world.init_cache_sizes() == {1: 1}  # the envs' and ring's init: traced once for all the runs
  # Another world of the same init key (a dataset recorder's: no stage, no LiDAR rotation) runs that same program.
  recorder = DrivingWorld(config)
  assert recorder.init_key(1) == programs.world.init_key(1)
  recorder.init_loop(None, data_mesh(1), seed=0)
  assert recorder._init_programs[1] is programs.world._init_programs[1] and recorder.init_cache_sizes() == {1: 1}
  assert int(resumed.step) == int(full.step) == 4
  assert _max_diff(resumed.params, full.params) == 0.0
  full_rows = read_metrics(str(tmp_path / "full" / "metrics.jsonl"))
  split_rows = read_metrics(str(tmp_path / "split" / "metrics.jsonl"))
  assert [r["total"] for r in split_rows] == [r["total"] for r in full_rows]

  # The replay: the finished run's ring holds exactly the replay's last frames.
  assert config.train.lidar_rotation_deg > 0 and config.train.lidar_rotation_prob > 0
  buffer = ocp.PyTreeCheckpointer().restore(str(tmp_path / "full" / "checkpoints" / "4" / "loop"))["buffer"]
  waypoints = np.asarray(buffer["data"][1]["waypoints"])[0]  # [capacity, T, 2], device 0 (the only one)
  insert, size = int(np.asarray(buffer["insert"])[0]), int(np.asarray(buffer["size"])[0])
  stream = replay_label_stream(config, "imitation", 4)
  assert stream.label_abs_m.shape == (1, (14 + 4) * 4) and size == 64  # 14 warm-up collects + 4, 4 envs x 1 frame
  oldest_first = (insert - size + np.arange(size)) % size
  np.testing.assert_allclose(np.abs(waypoints[oldest_first]).mean(axis=(1, 2)), stream.label_abs_m[0, -size:],
                             rtol=0, atol=1e-6)
  ring = ring_means(stream, config.rollout, 4)
  assert ring["ring_frames"].tolist() == [60, 64, 64, 64]
  assert ring["zero_l1_m"][-1] == pytest.approx(float(np.abs(waypoints).mean()), rel=1e-5)


def test_bad_arguments_fail_before_anything_is_written(tmp_path):
  out = tmp_path / "run"
  with pytest.raises(ConfigError, match="rollout.num_envs"):
    main("pretrain", ["--config", "tiny", "--set", "rollout.num_envs=0", "--out_dir", str(out)])
  with pytest.raises(ConfigError, match="no field"):
    main("pretrain", ["--config", "tiny", "--set", "rollout.num_env=2", "--out_dir", str(out)])
  with pytest.raises(FileNotFoundError, match="--init_from"):
    main("imitation", ["--config", "tiny", "--init_from", str(tmp_path / "missing"), "--out_dir", str(out)])
  with pytest.raises(FileNotFoundError, match="does not exist"):
    main("imitation", ["--config", "tiny", "--dataset", str(tmp_path / "missing"), "--out_dir", str(out)])
  with pytest.raises(ConfigError, match="replay_capacity"):
    get_config("tiny", overrides=["rollout.replay_capacity=1"])
  assert not out.exists()


def test_behaviour_policy_expert_dagger_and_noise(tiny_state):
  """beta 0: exactly the expert; beta 1: the learner's waypoints through the PID; noise stays in the action box."""
  from mfjax.control import ControllerConfig, init_controller, pid_control

  config = get_config("tiny", overrides=["rollout.dagger_beta=1.0"])
  model, state = MaskFuser(config), tiny_state  # the tiny network (dagger_beta is not a network field)
  world = DrivingWorld(config)
  loop = world.init_loop(state, data_mesh(1), seed=0)
  env_state, policy_state = _device0((loop.env_state, loop.policy_state))
  assert bool(np.all(policy_state.learner_drives))
  frames = jax.jit(world.frame_fn)(env_state)
  inputs, labels = frames
  assert inputs.image.shape == (4, 32, 128, 3) and labels.waypoints.shape == (4, 4, 2)
  np.testing.assert_array_equal(labels.waypoints, env_state.info["expert_waypoints"])
  key = jax.random.key(3)

  actions, _ = jax.jit(world.policy_fn)(state.params, env_state, frames, policy_state, key)
  waypoints = jax.jit(model.apply)(state.params, inputs)[0].waypoints
  controller = ControllerConfig()
  expected = jax.vmap(lambda w, v: jnp.stack(pid_control(w, v, init_controller(controller), controller)[:3]))(
      waypoints, env_state.pipeline_state.ego.speed)
  np.testing.assert_allclose(actions, expected, atol=1e-5)

  expert = DrivingWorld(get_config("tiny"))
  actions, _ = jax.jit(expert.policy_fn)(state.params, env_state, frames, policy_state, key)
  np.testing.assert_array_equal(actions, env_state.info["expert_action"])

  noisy = DrivingWorld(get_config("tiny", overrides=["rollout.action_noise=2.0"]))
  actions, _ = jax.jit(noisy.policy_fn)(state.params, env_state, frames, policy_state, key)
  actions, reference = np.asarray(actions), np.asarray(env_state.info["expert_action"])
  assert np.all(np.abs(actions[:, 0]) <= 1) and np.all((actions[:, 1] >= 0) & (actions[:, 1] <= 1))
  assert np.any(actions[:, :2] != reference[:, :2]) and np.array_equal(actions[:, 2], reference[:, 2])


@pytest.mark.slow(seconds=95)
def test_recorded_dataset_trains_through_the_entry_point(tmp_path):
  from experiments import record_dataset

  data, run = str(tmp_path / "data"), str(tmp_path / "run")
  record_dataset.main(["--config", "tiny", "--frames", "6", "--shard_frames", "4", "--out", data])
  assert sorted(os.listdir(data)) == ["meta.json", "shard_00000.npz", "shard_00001.npz"]
  assert json.load(open(os.path.join(data, "meta.json")))["frames"] == 6
  with pytest.raises(FileExistsError, match="already holds shards"):
    record_dataset.main(["--config", "tiny", "--frames", "4", "--out", data])
  main("imitation", ["--config", "tiny", "--dataset", data, "--steps", "2", "--out_dir", run, "--no_progress"])
  rows = read_metrics(os.path.join(run, "metrics.jsonl"))
  assert [r["step"] for r in rows] == [1, 2] and "frames_per_s" not in rows[0]


# Learning in the loop: 120 pretraining then 120 imitation steps of the tiny model at batch 4 on frames
# rendered in the loop (the preset's 4 envs, one frame each per update, a ring of 64), after 64 warm-up
# frames. Only the length and warm-up differ from the preset: the same programs as the tests above.
LEARNING_LOOP = ["train.steps=120", "train.checkpoint_every=120", "rollout.warmup_frames=64"]


def _first_last(rows, key):
  values = np.array([row[key] for row in rows])
  return float(values[:10].mean()), float(values[-10:].mean())


def _held_out_frames(config, seed=123):
  """64 expert frames of 4 other envs, every 9th of their first 136 (the span 16 + 120 training frames cover)."""
  world = DrivingWorld(config)
  loop = world.init_loop(None, data_mesh(1), seed)
  env_state, policy = _device0((loop.env_state, loop.policy_state))
  rollout = jax.jit(make_rollout(world.env, world.frame_fn, world.policy_fn, 136, config.rollout.action_repeat))
  _, _, frames, _ = rollout(None, env_state, policy, jax.random.key(seed))
  rows = (jnp.arange(0, 136, 9)[:, None] * 4 + jnp.arange(4)[None, :]).reshape(-1)  # time-major rows
  return jax.jit(lambda tree: jax.tree.map(lambda x: x[rows], tree))(frames)


@pytest.mark.slow(seconds=200)
def test_reconstruction_and_held_out_waypoint_losses_fall(tmp_path):
  """The MAE reconstruction losses and the held-out waypoint error fall.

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
  config = get_config("tiny", overrides=LEARNING_LOOP)
  assert config.rollout.num_envs == 4 and config.rollout.replay_capacity == 64 and config.train.batch_size == 4
  run_training(config, "pretrain", str(tmp_path / "pre"), progress=False)
  rows = read_metrics(str(tmp_path / "pre" / "metrics.jsonl"))
  assert len(rows) == 120
  for key in ("reconstruction_image", "reconstruction_lidar"):
    first, last = _first_last(rows, key)
    assert last < 0.7 * first, (key, first, last)

  run_training(config, "imitation", str(tmp_path / "imi"), init_from=str(tmp_path / "pre"), progress=False)
  for stage in ("pretrain", "imitation"):  # one compile of each program, whichever runs of the file came first
    programs = _programs(program_config(config), stage, data_mesh(1), "shard_map")
    assert programs.loop.cache_sizes() == {"collect": 1, "sample": 1, "step": 1}, stage
  inputs, labels = _held_out_frames(config)
  model = MaskFuser(config)
  l1 = jax.jit(lambda p: jnp.mean(jnp.abs(model.apply(p, inputs)[0].waypoints - labels.waypoints)))
  start, end = float(l1(load_run(str(tmp_path / "pre"))[1])), float(l1(load_run(str(tmp_path / "imi"))[1]))
  print(f"held-out waypoint L1: {start:.3f} m -> {end:.3f} m (ratio {end / start:.3f})")
  assert end < 0.85 * start, ("held-out waypoint L1 (m)", start, end)
