"""The whole network: paper shapes, input errors, learning on one batch (every variant: tests/models/test_variants.py)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mfjax.configs import get_config
from mfjax.encodings import num_tokens
from mfjax.layers import MaskedViT, MBTAttention, PositionSegmentEmbedding, stage_polar_grid
from mfjax.models import MaskFuser
from mfjax.objective import objective
from mfjax.synthetic import random_batch, random_sensor_input
from mfjax.types import SensorInput


def abstract_inputs(config, batch=2):
  cam, lid = config.camera, config.lidar
  return SensorInput(
      image=jax.ShapeDtypeStruct((batch, cam.height, cam.width, 3), jnp.float32),
      lidar_bev=jax.ShapeDtypeStruct((batch, lid.bev_size, lid.bev_size, 2), jnp.float32),
      target_point=jax.ShapeDtypeStruct((batch, 2), jnp.float32),
  )


def test_paper_shapes(paper_config):
  model = MaskFuser(paper_config)
  rngs = {"params": jax.random.key(0), "masking": jax.random.key(1)}
  (pred, aux), params = jax.eval_shape(lambda x: model.init_with_output(rngs, x, 0.75, True), abstract_inputs(paper_config))
  assert num_tokens(paper_config) == 174
  assert aux["tokens"].shape == (2, 174, 512) and aux["encoded"].shape == (2, 174, 512)
  assert aux["visible"].shape == (2, int(174 * 0.25), 512)
  assert aux["polar_stage1"].shape == (2, 25, 176, 512) and aux["polar_stage2"].shape == (2, 13, 176, 512)
  assert aux["image_stage1"].shape == (2, 40, 176, 72) and aux["image_stage2"].shape == (2, 20, 88, 216)
  assert aux["bev_stage1"].shape == (2, 64, 64, 72) and aux["bev_stage2"].shape == (2, 32, 32, 216)
  assert aux["image_features"].shape == (2, 20, 88, 512) and aux["bev_features"].shape == (2, 32, 32, 512)
  assert pred.waypoints.shape == (2, 4, 2)
  assert pred.depth.shape == (2, 160, 704) and pred.semantics.shape == (2, 160, 704, 7)
  assert pred.bev.shape == (2, 64, 64, 3) and pred.heatmap.shape == (2, 64, 64)
  assert pred.yaw_class.shape == (2, 64, 64, 12) and pred.box_regression.shape == (2, 64, 64, 5)
  assert pred.reconstruction_image.shape == (2, 110, 32 * 32 * 3)
  assert pred.reconstruction_lidar.shape == (2, 64, 32 * 32 * 2)
  count = sum(x.size for x in jax.tree.leaves(params))
  print(f"paper-preset parameters (with the MAE decoder): {count / 1e6:.1f} M")
  assert 20e6 < count < 200e6


@pytest.fixture(scope="module")
def tiny_batch(tiny_config):
  return random_batch(jax.random.key(0), tiny_config, 2)


def test_driving_mode_is_deterministic_and_needs_no_rng(tiny_config, tiny_batch, tiny_state):
  model = MaskFuser(tiny_config)
  inputs, _ = tiny_batch
  params = tiny_state.params
  apply = jax.jit(model.apply)
  a, aux = apply(params, inputs)
  b, _ = apply(params, inputs)
  np.testing.assert_array_equal(a.waypoints, b.waypoints)
  assert float(aux["mask"].sum()) == 0.0
  assert a.reconstruction_image is None


def test_pillar_encoder_variant(host_params):
  config = get_config("tiny", overrides=["lidar.encoder=pillars"])
  inputs = random_sensor_input(jax.random.key(0), config, 2)
  model = MaskFuser(config)
  params = host_params(jax.eval_shape(lambda x: model.init({"params": jax.random.key(1), "masking": jax.random.key(2)},
                                                           x, 0.5, True), inputs))
  pred, _ = jax.jit(model.apply)(params, inputs)
  assert np.all(np.isfinite(pred.waypoints))
  assert "pillars" in params["params"]["lidar_encoder"]


def test_bad_inputs_name_the_problem(tiny_config, tiny_batch):
  model = MaskFuser(tiny_config)
  inputs, _ = tiny_batch
  with pytest.raises(ValueError, match="inputs.image has shape"):
    model.init(jax.random.key(0), inputs.replace(image=inputs.image[:, :16]))
  with pytest.raises(ValueError, match="inputs.lidar_bev has shape"):
    model.init(jax.random.key(0), inputs.replace(lidar_bev=inputs.lidar_bev[..., :1]))
  with pytest.raises(ValueError, match="floating point"):
    model.init(jax.random.key(0), inputs.replace(target_point=jnp.zeros((2, 2), jnp.int32)))
  with pytest.raises(ValueError, match="mask_ratio"):
    model.init(jax.random.key(0), inputs, 1.0)
  cnn = MaskFuser(get_config("tiny", overrides=["model.early_fusion=plain", "model.late_fusion=cnn"]))
  with pytest.raises(ValueError, match="ViT late fusion"):
    cnn.init({"params": jax.random.key(0), "masking": jax.random.key(0)}, inputs, 0.5)


class UserFusion(nn.Module):
  """A user's own model: MBT early fusion, then the masked shared ViT over both grids."""

  config: object

  @nn.compact
  def __call__(self, image, bev, mask_ratio):
    cfg = self.config
    grid = stage_polar_grid(cfg.model.max_depth, (0.0, 0.625), 4, 16)
    image, bev, aux = MBTAttention(cfg.camera, cfg.lidar, grid, dim=16, num_heads=2, column_layers=1)(image, bev)
    tokens_i = nn.Dense(16)(image).reshape(image.shape[0], -1, 16)
    tokens_b = nn.Dense(16)(bev).reshape(bev.shape[0], -1, 16)
    tokens = jnp.concatenate(PositionSegmentEmbedding((image.shape[1:3], bev.shape[1:3]))([tokens_i, tokens_b]), axis=1)
    restored, vit_aux = MaskedViT(num_layers=1, num_heads=2)(tokens, mask_ratio)
    return restored.mean(), (aux["polar"], vit_aux["mask"])


def test_a_user_module_composing_mbt_and_the_masked_vit_jits_and_differentiates(tiny_config):
  module = UserFusion(tiny_config)
  image, bev = jnp.ones((2, 4, 16, 8)), jnp.ones((2, 8, 8, 8))
  rngs = {"params": jax.random.key(0), "masking": jax.random.key(1)}
  params = module.init(rngs, image, bev, 0.5)

  @jax.jit
  def loss_and_grad(p, image):
    return jax.value_and_grad(lambda p: module.apply(p, image, bev, 0.5, rngs={"masking": jax.random.key(2)})[0])(p)

  loss, grad = loss_and_grad(params, image)
  assert np.isfinite(float(loss))
  norms = [float(jnp.abs(g).sum()) for g in jax.tree.leaves(grad)]
  assert all(np.isfinite(norms)) and sum(n > 0 for n in norms) > 0.9 * len(norms)
  (_, (polar, mask)) = module.apply(params, image, bev, 0.5, rngs={"masking": jax.random.key(2)})
  assert polar.shape == (2, 4, 16, 16) and mask.shape == (2, 4 * 16 + 8 * 8)


@pytest.mark.slow(seconds=115)
def test_every_loss_term_falls_when_overfitting_one_batch(tiny_config, tiny_batch, tiny_state):
  """Adam on one fixed batch (and one fixed mask): each term ends well below where it started.

  100 calls of one jitted step at the tests' -O0: with XLA CPU's LLVM-IR emitters that compiles and runs in about
  half the time of the 100 steps as one `lax.scan` at -O1 (28 against 52 s, one probe side by side).
  """
  model = MaskFuser(tiny_config)
  inputs, labels = tiny_batch
  params = tiny_state.params
  optimizer = optax.adam(3e-3)
  mask_rng = jax.random.key(3)

  def step(carry, _):
    params, opt_state = carry
    (_, (terms, _, _)), grads = jax.value_and_grad(objective, has_aux=True)(params, model, inputs, labels, mask_rng, 0.5, True)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state), terms

  step = jax.jit(step)
  carry, curves = (params, jax.jit(optimizer.init)(params)), []
  for _ in range(100):
    carry, terms = step(carry, None)
    curves.append(terms)
  terms = jax.tree.map(lambda *steps: np.stack(steps), *jax.device_get(curves))
  assert set(terms) >= {
      "waypoints", "depth", "semantics", "bev", "detection_heatmap", "detection_yaw",
      "detection_regression", "reconstruction_image", "reconstruction_lidar", "total",
  }
  for name, curve in terms.items():
    first, last = float(np.mean(curve[:5])), float(np.mean(curve[-5:]))
    print(f"{name}: {first:.4f} -> {last:.4f}")
    assert last < 0.7 * first, f"{name} did not fall: {first:.4f} -> {last:.4f}"


def test_bfloat16_compute_keeps_float32_params(tiny_batch, tiny_state):
  config = get_config("tiny", overrides=["model.dtype=bfloat16"])
  model = MaskFuser(config)
  inputs, _ = tiny_batch
  # What `init` makes, traced, not compiled: the compute dtype leaves every parameter float32.
  shapes = jax.eval_shape(model.init, jax.random.key(0), inputs)
  assert {leaf.dtype for leaf in jax.tree.leaves(shapes)} == {jnp.dtype(jnp.float32)}
  # The float32 preset's parameters are the same tree (the preset's also hold the MAE decoder's).
  params = {"params": {k: tiny_state.params["params"][k] for k in shapes["params"]}}
  assert jax.tree.map(lambda a: (a.shape, a.dtype), params) == jax.tree.map(lambda a: (a.shape, a.dtype), shapes)
  pred, aux = jax.jit(model.apply)(params, inputs)
  assert aux["encoded"].dtype == jnp.bfloat16
  assert pred.waypoints.dtype == jnp.float32 and np.all(np.isfinite(pred.waypoints))
