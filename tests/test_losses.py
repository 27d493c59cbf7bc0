"""Loss terms against plain numpy references; zero at the target; NaN-free edge cases."""

import jax
import jax.numpy as jnp
import numpy as np

from mfjax import losses
from mfjax.configs import LossConfig
from mfjax.types import Labels, Predictions

RNG = np.random.default_rng(0)


def _np_log_softmax(x):
  x = x - x.max(-1, keepdims=True)
  return x - np.log(np.exp(x).sum(-1, keepdims=True))


def test_focal_loss_matches_numpy():
  logits = RNG.normal(size=(2, 8, 8)) * 2
  target = RNG.uniform(0, 0.9, size=(2, 8, 8))
  target[0, 2, 3] = target[1, 5, 5] = target[1, 0, 7] = 1.0
  p = 1 / (1 + np.exp(-logits))
  pos = target == 1
  ref = (-np.log(p + 1e-12) * (1 - p) ** 2 * pos - np.log(1 - p + 1e-12) * p**2 * (1 - target) ** 4 * ~pos).sum() / 3
  got = losses.centernet_focal(jnp.asarray(logits, jnp.float32), jnp.asarray(target, jnp.float32))
  np.testing.assert_allclose(got, ref, rtol=1e-5)
  no_centres = losses.centernet_focal(jnp.asarray(logits), jnp.zeros((2, 8, 8)))
  assert np.isfinite(float(no_centres)) and float(no_centres) > 0


def test_cross_entropies_match_numpy():
  logits = RNG.normal(size=(2, 6, 6, 3))
  labels = RNG.integers(0, 3, size=(2, 6, 6))
  ce = -np.take_along_axis(_np_log_softmax(logits), labels[..., None], -1)[..., 0]
  w = np.array([1.0, 1.0, 3.0])[labels]
  np.testing.assert_allclose(losses.bev_ce(jnp.asarray(logits), jnp.asarray(labels), (1.0, 1.0, 3.0)),
                             (w * ce).sum() / w.sum(), rtol=1e-5)
  np.testing.assert_allclose(losses.semantic_ce(jnp.asarray(logits), jnp.asarray(labels)), ce.mean(), rtol=1e-5)
  mask = (RNG.uniform(size=(2, 6, 6)) < 0.2).astype(np.float32)
  np.testing.assert_allclose(losses.yaw_ce_at_centres(jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(mask)),
                             (ce * mask).sum() / mask.sum(), rtol=1e-5)


def test_reconstruction_mse_matches_numpy():
  pred, target = RNG.normal(size=(2, 10, 12)), RNG.normal(size=(2, 10, 12)) * 3 + 1
  mask = (RNG.uniform(size=(2, 10)) < 0.75).astype(np.float32)
  for norm_pix in (False, True):
    t = target
    if norm_pix:
      t = (target - target.mean(-1, keepdims=True)) / np.sqrt(target.var(-1, keepdims=True) + 1e-6)
    per_patch = ((pred - t) ** 2).mean(-1)
    got = losses.reconstruction_mse(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask), True, norm_pix)
    np.testing.assert_allclose(got, (per_patch * mask).sum() / mask.sum(), rtol=1e-5)
    got_all = losses.reconstruction_mse(jnp.asarray(pred), jnp.asarray(target), None, False, norm_pix)
    np.testing.assert_allclose(got_all, per_patch.mean(), rtol=1e-5)
  # No masked token: zero, finite, finite gradient.
  fn = lambda p: losses.reconstruction_mse(p, jnp.asarray(target), jnp.zeros((2, 10)), True, True)
  assert float(fn(jnp.asarray(pred))) == 0.0
  assert bool(jnp.all(jnp.isfinite(jax.grad(fn)(jnp.asarray(pred)))))


def test_regression_l1_weights_and_zero_at_target():
  pred = jnp.zeros((1, 4, 4, 5))
  target = jnp.zeros((1, 4, 4, 5)).at[0, 1, 1].set(jnp.array([2.0, 2.0, 0.4, 0.4, 0.1]))
  mask = jnp.zeros((1, 4, 4)).at[0, 1, 1].set(1.0).at[0, 2, 2].set(1.0)
  # Centre 1: size 2 + offset 0.4 + yaw 0.1; centre 2: 0. Averaged over 2 centres.
  np.testing.assert_allclose(losses.regression_l1_at_centres(pred, target, mask), (2.0 + 0.4 + 0.1) / 2, rtol=1e-6)
  assert float(losses.regression_l1_at_centres(target, target, mask)) == 0.0
  assert float(losses.regression_l1_at_centres(pred, target, jnp.zeros((1, 4, 4)))) == 0.0


def _batch(b=2, s=8, h=4, w=6, n=5, p=12):
  keys = iter(jax.random.split(jax.random.key(0), 16))
  normal = lambda *shape: jax.random.normal(next(keys), shape)
  pred = Predictions(
      waypoints=normal(b, 4, 2), depth=jax.nn.sigmoid(normal(b, h, w)), semantics=normal(b, h, w, 7),
      bev=normal(b, s, s, 3), heatmap=normal(b, s, s), yaw_class=normal(b, s, s, 12),
      box_regression=normal(b, s, s, 5), reconstruction_image=normal(b, n, p), reconstruction_lidar=normal(b, n, p))
  labels = Labels(
      waypoints=normal(b, 4, 2), depth=jax.random.uniform(next(keys), (b, h, w)),
      semantics=jax.random.randint(next(keys), (b, h, w), 0, 7), bev=jax.random.randint(next(keys), (b, s, s), 0, 3),
      heatmap=jnp.zeros((b, s, s)), yaw_class=jnp.zeros((b, s, s), jnp.int32),
      box_regression=jnp.zeros((b, s, s, 5)), center_mask=jnp.zeros((b, s, s)))
  targets = (normal(b, n, p), normal(b, n, p))
  return pred, labels, targets


def test_total_loss_terms_weights_and_edge_cases():
  pred, labels, targets = _batch()
  config = LossConfig()
  masks = (jnp.zeros((2, 5)), jnp.ones((2, 5)))  # no masked image token; all LiDAR tokens masked

  @jax.jit
  def run(pred):
    return jax.value_and_grad(lambda p: losses.total_loss(p, labels, targets, masks, config), has_aux=True)(pred)

  (total, terms), grads = run(pred)
  assert set(terms) == {"waypoints", "depth", "semantics", "bev", "detection_heatmap", "detection_yaw",
                        "detection_regression", "reconstruction_image", "reconstruction_lidar", "total"}
  assert all(np.isfinite(float(v)) for v in terms.values())
  # Zero centres and zero masked image tokens give exact zeros, not NaN.
  assert float(terms["detection_yaw"]) == 0.0 and float(terms["reconstruction_image"]) == 0.0
  expected = sum(getattr(config, k) * float(v) for k, v in terms.items() if k != "total")
  np.testing.assert_allclose(float(total), expected, rtol=1e-5)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))

  # Pretraining without labels: reconstruction only. Driving without reconstruction: no such terms.
  _, pre = jax.eval_shape(lambda: losses.total_loss(pred, None, targets, masks, config))
  assert set(pre) == {"reconstruction_image", "reconstruction_lidar", "total"}
  driving = pred.replace(reconstruction_image=None, reconstruction_lidar=None)
  _, drive = jax.eval_shape(lambda: losses.total_loss(driving, labels, None, None, config))
  assert "reconstruction_image" not in drive and "waypoints" in drive


def test_losses_zero_at_target():
  _, labels, targets = _batch()
  assert float(losses.waypoint_l1(labels.waypoints, labels.waypoints)) == 0.0
  assert float(losses.depth_l1(labels.depth, labels.depth)) == 0.0
  assert float(losses.reconstruction_mse(targets[0], targets[0], jnp.ones((2, 5)))) == 0.0
  # Focal loss of a near-perfect heatmap is ~0.
  target = jnp.zeros((1, 8, 8)).at[0, 3, 3].set(1.0)
  assert float(losses.centernet_focal(jnp.where(target > 0, 20.0, -20.0), target)) < 1e-6
