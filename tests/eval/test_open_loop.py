"""The open-loop proxy: IoU / mIoU / L1 against numpy on random arrays (absent classes, padding), the frame set
(deterministic, from the eval towns, cached with a checksum that refuses corruption), damage reaching the network,
and one compile for every ratio. One tiny frame set (SMOKE on the tiny world, 8 frames) serves the module."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.checkpoints import param_shapes
from mfjax.configs import get_config
from mfjax.eval import SMOKE
from mfjax.eval import open_loop as ol
from mfjax.eval.sensing import route_damage
from mfjax.integrity import IntegrityError
from mfjax.sensors.scene import SEMANTIC_NAMES
from mfjax.sim import get_world_config
from mfjax.types import Labels, Predictions

WORLD = get_world_config("tiny")
FRAMES = 8


# ----------------------------------------------------------------------------- metrics vs numpy


def _numpy_iou(labels, preds, num_classes):
  """Per-class IoU straight from the label and prediction arrays (NaN for a class in neither)."""
  out = []
  for c in range(num_classes):
    inter = np.sum((labels == c) & (preds == c))
    union = np.sum((labels == c) | (preds == c))
    out.append(inter / union if union else np.nan)
  return np.array(out)


def _random_batch(rng, batch, config, absent=()):
  """Random Predictions and Labels of `batch` frames; semantic classes in `absent` appear in neither."""
  m = config.model
  h, w, s = config.camera.height // m.perception_stride, config.camera.width // m.perception_stride, m.bev_label_size
  sem_logits = rng.normal(size=(batch, h, w, 7)).astype(np.float32)
  sem_logits[..., list(absent)] = -1e9
  allowed = [c for c in range(7) if c not in absent]
  labels = Labels(
      waypoints=rng.normal(size=(batch, m.num_waypoints, 2)).astype(np.float32) * 3,
      depth=rng.uniform(size=(batch, h, w)).astype(np.float32), semantics=rng.choice(allowed, size=(batch, h, w)),
      bev=rng.integers(0, 3, size=(batch, s, s)), heatmap=None, yaw_class=None, box_regression=None, center_mask=None)
  preds = Predictions(
      waypoints=rng.normal(size=(batch, m.num_waypoints, 2)).astype(np.float32) * 3,
      depth=rng.uniform(size=(batch, h, w)).astype(np.float32), semantics=sem_logits,
      bev=rng.normal(size=(batch, s, s, 3)).astype(np.float32), heatmap=None, yaw_class=None, box_regression=None)
  return preds, labels


def test_sums_and_ious_match_numpy_with_padding_and_absent_classes(tiny_config):
  rng = np.random.default_rng(0)
  config = tiny_config
  absent = (3, 4)  # red light and pedestrian: in neither labels nor predictions
  batches = [_random_batch(rng, 4, config, absent) for _ in range(3)]
  valid = [np.ones(4, bool), np.ones(4, bool), np.array([True, False, False, False])]  # 9 frames, 3 padded
  totals, per_frame = {}, []
  sums_fn = jax.jit(ol.frame_sums, static_argnums=3)
  for (preds, labels), v in zip(batches, valid):
    sums = jax.tree.map(np.asarray, sums_fn(preds, labels, v, config.loss.depth_max))
    per_frame.append(sums.pop("waypoint_l1")[v])
    for k, x in sums.items():
      totals[k] = totals.get(k, 0) + x.astype(np.float64 if x.dtype.kind == "f" else np.int64)
  got = ol.metrics_from_sums(totals, np.concatenate(per_frame))

  def cat(field, which):
    return np.concatenate([getattr(b[which], field)[v] for b, v in zip(batches, valid)])

  assert got["frames"] == 9
  assert got["waypoint_l1_m"] == pytest.approx(np.mean(np.abs(cat("waypoints", 0) - cat("waypoints", 1))), rel=1e-5)
  assert got["depth_l1_m"] == pytest.approx(config.loss.depth_max * np.mean(np.abs(cat("depth", 0) - cat("depth", 1))),
                                            rel=1e-5)
  sem = _numpy_iou(cat("semantics", 1), np.argmax(cat("semantics", 0), -1), 7)
  bev = _numpy_iou(cat("bev", 1), np.argmax(cat("bev", 0), -1), 3)
  assert np.isnan(sem[list(absent)]).all() and np.isfinite(np.delete(sem, absent)).all()
  for name, value in zip(SEMANTIC_NAMES, sem):
    assert got["semantics_iou"][name] is None if np.isnan(value) else got["semantics_iou"][name] == pytest.approx(value)
  assert got["semantics_miou"] == pytest.approx(np.nanmean(sem))  # the absent classes are left out of the mean
  assert got["semantics_miou"] > np.nansum(sem) / 7
  assert [got["bev_iou"][c] for c in ol.BEV_CLASS_NAMES] == pytest.approx(list(bev))
  assert got["bev_miou"] == pytest.approx(np.mean(bev))
  assert np.sum(got["bev_confusion"]) == 9 * config.model.bev_label_size ** 2  # padding counts nowhere


def test_iou_of_a_confusion_matrix():
  confusion = np.array([[5, 1, 0], [2, 3, 0], [0, 0, 0]])  # class 2 in neither labels nor predictions
  iou = ol.iou_from_confusion(confusion)
  np.testing.assert_allclose(iou[:2], [5 / 8, 3 / 6])
  assert np.isnan(iou[2]) and ol.mean_iou(confusion) == pytest.approx((5 / 8 + 3 / 6) / 2)
  assert np.isnan(ol.mean_iou(np.zeros((3, 3))))


# ----------------------------------------------------------------------------- the frame set


@pytest.fixture(scope="module")
def frames(tiny_config):
  return ol.build_frame_set(SMOKE, WORLD, tiny_config, FRAMES)


@pytest.fixture(scope="module")
def params(tiny_config):
  """Random driving params of the tiny network (no compile: shapes from jax.eval_shape)."""
  rng = np.random.default_rng(1)
  return jax.tree.map(lambda s: (0.1 * rng.standard_normal(s.shape)).astype(s.dtype),
                      param_shapes(tiny_config, driving=True))


def _leaves(frames):
  return jax.tree.leaves((frames.inputs, frames.labels, frames.town, frames.route, frames.sim_step, frames.conditions))


@pytest.mark.slow(seconds=30)  # the module's frame set: reset, expert frames and sensors compile
def test_frame_set_comes_from_the_eval_towns_and_is_deterministic(frames, tiny_config):
  assert frames.num_frames == FRAMES and frames.inputs.image.shape == (FRAMES, 32, 128, 3)
  assert np.all(frames.town >= WORLD.num_train_towns)  # held-out towns only
  specs = SMOKE.routes(WORLD)
  assert set(frames.suite_index) == {s.index for s in specs}
  np.testing.assert_array_equal(frames.conditions, [specs[i].conditions for i in frames.suite_index])
  # Time-major, every route at 2 s, 3 s, ...: 20 Hz frames after the warm-up, one stride apart.
  np.testing.assert_array_equal(frames.sim_step, np.repeat(40 + 20 * np.arange(FRAMES // 2), 2))
  image = frames.inputs.image
  assert all(not np.array_equal(image[0], image[i]) for i in range(1, FRAMES))  # no two frames alike
  # The training labeller's labels: expert waypoints ahead of a moving car, depth / depth_max, class ids.
  labels = frames.labels
  assert np.all(labels.waypoints[:, -1, 0] > labels.waypoints[:, 0, 0])
  assert 0.0 <= labels.depth.min() and labels.depth.max() <= 1.0
  assert set(np.unique(labels.semantics)) <= set(range(7)) and set(np.unique(labels.bev)) <= {0, 1, 2}
  again = ol.build_frame_set(SMOKE, WORLD, tiny_config, FRAMES)  # rendered again
  for a, b in zip(_leaves(frames), _leaves(again)):
    np.testing.assert_array_equal(a, b)
  assert again.spec == frames.spec


def test_frame_set_cache_is_verified_before_use(frames, tiny_config, tmp_path):
  path = str(tmp_path / "frames.npz")
  ol.save_frame_set(frames, path)
  spec = ol.frame_set_spec(SMOKE, WORLD, tiny_config, FRAMES)
  cached = ol.build_frame_set(SMOKE, WORLD, tiny_config, FRAMES, cache=path)  # read back, not rendered
  for a, b in zip(_leaves(frames), _leaves(cached)):
    np.testing.assert_array_equal(a, b)
  assert cached.inputs.lidar_points.shape == frames.inputs.lidar_points.shape
  with pytest.raises(ol.FrameSetMismatch, match="num_frames"):
    ol.load_frame_set(path, dict(spec, num_frames=FRAMES + 1))
  with pytest.raises(ol.FrameSetMismatch, match="seed"):
    ol.build_frame_set(SMOKE, WORLD, tiny_config, FRAMES, seed=1, cache=path)
  data = bytearray(open(path, "rb").read())
  data[len(data) // 2] ^= 0xFF
  open(path, "wb").write(bytes(data))
  with pytest.raises(IntegrityError, match="corrupted"):
    ol.build_frame_set(SMOKE, WORLD, tiny_config, FRAMES, cache=path)
  (tmp_path / "frames.npz.sha256.json").unlink()
  with pytest.raises(IntegrityError, match="no checksum"):
    ol.load_frame_set(path)
  assert json.loads(cached.spec) == spec


# ----------------------------------------------------------------------------- the network on the frames


@pytest.fixture(scope="module")
def patch_result(tiny_config, params, frames):
  before = ol._batch._cache_size()
  # batch 3: 8 frames in 3 minibatches, the last with one padded frame
  result = ol.open_loop_metrics(tiny_config, params, frames, [0.0, 0.75], damage="patch", batch=3)
  return result, ol._batch._cache_size() - before


@pytest.mark.slow(seconds=15)  # the tiny network's minibatch compiles
def test_metrics_are_finite_and_damage_reaches_the_network(patch_result):
  result, _ = patch_result
  clean, damaged = result["ratios"]["0.0"], result["ratios"]["0.75"]
  for row in (clean, damaged):
    assert row["frames"] == FRAMES and len(row["per_frame_waypoint_l1_m"]) == FRAMES
    for name in ("waypoint_l1_m", "depth_l1_m", "bev_miou", "semantics_miou"):
      assert np.isfinite(row[name]), name
    assert all(v is None or 0.0 <= v <= 1.0 for v in row["bev_iou"].values())
  assert not np.allclose(clean["per_frame_waypoint_l1_m"], damaged["per_frame_waypoint_l1_m"])
  assert json.dumps(result)  # JSON-ready


def test_one_compile_serves_every_ratio(patch_result, tiny_config, params, frames):
  result, compiles = patch_result
  assert compiles == 1  # two ratios, three minibatches (one padded): one program
  size = ol._batch._cache_size()
  again = ol.open_loop_metrics(tiny_config, params, frames, [0.25, 0.5, 0.0], damage="patch", batch=3)
  assert ol._batch._cache_size() == size  # new ratios: no recompilation
  assert again["ratios"]["0.0"] == result["ratios"]["0.0"]  # the same frames, keys and program
  assert all(np.isfinite(again["ratios"][r]["waypoint_l1_m"]) for r in ("0.25", "0.5"))


def test_ratio_zero_leaves_the_inputs_undamaged(tiny_config, frames):
  inputs, _ = frames.take(np.arange(4))
  keys = ol.frame_keys(0, 4)
  for damage in ("patch", "token"):
    damaged, _, _, keep = jax.jit(route_damage, static_argnums=(3, 4))(keys, inputs, jnp.zeros(4), damage,
                                                                         tiny_config)
    for a, b in zip(jax.tree.leaves(inputs), jax.tree.leaves(damaged)):
      np.testing.assert_array_equal(a, b)
    assert keep is None if damage == "patch" else bool(np.all(keep))


def test_bad_damage_is_refused_by_name(frames, params):
  transfuser = get_config("tiny", "transfuser")
  with pytest.raises(ValueError, match="'token' damage masks the joint tokens"):
    ol.open_loop_metrics(transfuser, params, frames, [0.5], damage="token")
  with pytest.raises(ValueError, match="damage must be one of"):
    ol.open_loop_metrics(transfuser, params, frames, [0.5], damage="blur")
  with pytest.raises(ValueError, match="mask ratios"):
    ol.open_loop_metrics(get_config("tiny"), params, frames, [1.0])


def test_entry_point_writes_new_json_only(patch_result, tmp_path):
  from experiments import open_loop as cli

  result, _ = patch_result
  print(cli.table({"patch": result}))
  assert len(cli.table({"patch": result}).splitlines()) == 3  # header + 2 ratios
  path = str(tmp_path / "out.json")
  cli.write_new_json(path, {"a": 1})
  with pytest.raises(FileExistsError, match="never overwritten"):
    cli.write_new_json(path, {"a": 2})
  with pytest.raises(FileExistsError, match="never overwritten"):
    cli.main(["--out", path])  # refused before any work
  assert json.loads(open(path).read()) == {"a": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
