"""Every row of the paper's Tables I-III: each variant trains one step; TransFuser matches the reference's shapes and size.

Only `test_variant_trains_one_step` compiles a network (one forward + backward
per distinct variant config, with XLA's optimisations off); the
shape and size checks run on `jax.eval_shape`, the layer checks on tiny
modules against numpy.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import VARIANT_ROWS, VARIANTS, ConfigError, LidarConfig, get_config
from mfjax.layers import GPTBlock, GPTFusion, MaskedSwin, window_partition
from mfjax.models import MaskFuser, TransFuser, build_model, parameter_count, target_point_bev
from mfjax.objective import objective
from mfjax.synthetic import random_batch, random_sensor_input

# Distinct configs only: aliases (none_cnn = late_transfuser, plain_cnn = transfuser) compile once.
_FIRST_NAME = {}
for _name in VARIANTS:
  _FIRST_NAME.setdefault(get_config("tiny", _name), _name)
UNIQUE_VARIANTS = sorted(_FIRST_NAME.values())


def gpt_block_params(c: int, mlp_ratio: int = 4) -> int:
  """TransFuser's Block: q, k, v, proj Linear(c, c) + 2 LayerNorm(c) + Linear(c, 4c) + Linear(4c, c)."""
  return 4 * (c * c + c) + 2 * 2 * c + (c * mlp_ratio * c + mlp_ratio * c) + (mlp_ratio * c * c + c)


def count(tree) -> int:
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(tree)))


def test_every_variant_has_a_paper_row_and_its_network():
  assert set(VARIANTS) == set(VARIANT_ROWS)
  for name in VARIANTS:
    config = get_config("tiny", name)
    expected = TransFuser if config.model.architecture == "transfuser" else MaskFuser
    assert type(build_model(config)) is expected, name
  assert get_config("tiny", "none_cnn") == get_config("tiny", "late_transfuser")
  assert get_config("tiny", "plain_cnn") == get_config("tiny", "transfuser")
  assert get_config("paper", "mbt_cnn").model.early_fusion == "mbt"
  assert get_config("paper", "latent_transfuser").model.modalities == "camera"


def test_transfuser_at_paper_scale_has_the_reference_stages_fusion_and_size():
  config = get_config("paper", "transfuser")
  model = build_model(config)
  inputs = jax.eval_shape(lambda: random_sensor_input(jax.random.key(0), config, 1))
  (pred, aux), params = jax.eval_shape(lambda x: model.init_with_output(jax.random.key(0), x), inputs)
  widths = (72, 216, 576, 1512)  # RegNetY-3.2GF
  image_hw = ((40, 176), (20, 88), (10, 44), (5, 22))
  bev_hw = ((64, 64), (32, 32), (16, 16), (8, 8))
  for i, c in enumerate(widths):
    assert aux[f"image_stage{i + 1}"].shape == (1, *image_hw[i], c)
    assert aux[f"bev_stage{i + 1}"].shape == (1, *bev_hw[i], c)
    assert aux[f"fusion_tokens_stage{i + 1}"].shape == (1, 5 * 22 + 8 * 8, c)  # anchors 5x22 + 8x8 at the stage's width
    gpt = params["params"][f"transformer{i + 1}"]
    assert sorted(k for k in gpt if k.startswith("block_")) == [f"block_{j}" for j in range(4)]
    for j in range(4):
      assert count(gpt[f"block_{j}"]) == gpt_block_params(c)
    assert count(gpt) == 4 * gpt_block_params(c) + 174 * c + 2 * c  # blocks + positional embedding + ln_f
  assert aux["image_features"].shape == (1, 5, 22, 512) and aux["bev_features"].shape == (1, 8, 8, 512)
  assert aux["fused"].shape == (1, 512) and aux["bev_top_down"].shape == (1, 64, 64, 64)
  join = params["params"]["waypoint_head"]
  assert [join[f"join_{k}"]["kernel"].shape for k in range(3)] == [(512, 256), (256, 128), (128, 64)]
  assert join["gru"]["hn"]["kernel"].shape == (64, 64)  # GRU hidden size 64
  assert params["params"]["lidar_stem"]["conv"]["kernel"].shape == (3, 3, 3, 32)  # histogram (2) + target point (1)
  assert pred.waypoints.shape == (1, 4, 2) and pred.bev.shape == (1, 64, 64, 3) and pred.depth.shape == (1, 160, 704)
  total = count(params)
  gpts = sum(count(params["params"][f"transformer{i + 1}"]) for i in range(4))
  print(f"paper TransFuser: {total / 1e6:.2f} M parameters, of which the four GPTs {gpts / 1e6:.2f} M")
  assert 165e6 <= total <= 170e6  # the released model: 4-layer GPTs ~128 M + two RegNetY-3.2GF ~36 M
  assert parameter_count(get_config("paper")) < total  # the paper's claim: MaskFuser is smaller


def test_the_closed_loop_agent_and_export_trace_through_transfuser(tiny_config):
  from mfjax.checkpoints import driving_params
  from mfjax.eval.agents import model_agent

  config = get_config("tiny", "transfuser")
  inputs = random_sensor_input(jax.random.key(0), config, 2)
  params = jax.eval_shape(lambda x: build_model(config).init(jax.random.key(0), x), inputs)
  assert count(driving_params(config, jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), params))) == count(params)
  agent = model_agent(config, params)
  obs = {"pixels/camera": inputs.image, "lidar/bev": inputs.lidar_bev, "target_point": inputs.target_point,
         "lidar/points": inputs.lidar_points, "lidar/valid": inputs.lidar_valid}
  state = jax.vmap(lambda k: agent.init(k, 0.25))(jax.random.split(jax.random.key(1), 2))
  env_state = types.SimpleNamespace(pipeline_state=types.SimpleNamespace(ego=types.SimpleNamespace(speed=jnp.zeros(2))))
  _, _, outputs = jax.eval_shape(lambda p, s, o: agent.act(p, env_state, o, s, None), params, state, obs)
  assert outputs["waypoints"].shape == (2, config.model.num_waypoints, 2)


def test_target_point_channel_is_transfusers_ring():
  lidar = LidarConfig()  # 256 x 256 at 8 px/m, LiDAR 1.3 m ahead of the vehicle origin
  target = jnp.array([[1.3 + 16.0, 0.0], [1.3 + 100.0, 4.0]])  # 16 m ahead of the LiDAR; far beyond the grid
  ring = np.asarray(target_point_bev(target, lidar))[..., 0]
  assert ring.shape == (2, 256, 256) and set(np.unique(ring)) <= {0.0, 1.0}
  rows, cols = np.meshgrid(np.arange(256) + 0.5, np.arange(256) + 0.5, indexing="ij")
  # cv2.circle(radius=5, thickness=3) at 8 px/m: pixels 5 +- 1.5 px from the point.
  centre = (128.0, 128.0)  # row (32 - 16) * 8, column 16 * 8
  reference = np.abs(np.hypot(rows - centre[0], cols - centre[1]) - 5.0) <= 1.5
  np.testing.assert_array_equal(ring[0], reference)
  assert ring[0, 128, 128] == 0 and ring[0, 128, 133] == 1
  assert 60 < ring[0].sum() < 130  # about 2 pi 5 x 3 pixels
  far = np.argwhere(ring[1] > 0)
  assert far[:, 0].max() <= 7 and abs(far[:, 1].mean() - (16 - 4) * 8) < 1.0  # clipped to the top edge, 4 m left


def swin_cyclic_attends(h: int, w: int, window: int, shift: int) -> np.ndarray:
  """Swin's rule: roll by -shift, partition into windows, mask pairs from different regions; [L, L] bool."""
  region = np.zeros((h, w), int)
  cnt = 0
  for rs in (slice(0, -window), slice(-window, -shift), slice(-shift, None)):
    for cs in (slice(0, -window), slice(-window, -shift), slice(-shift, None)):
      region[rs, cs] = cnt
      cnt += 1
  r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  rr, cc = (r - shift) % h, (c - shift) % w  # where torch.roll(x, (-shift, -shift)) puts each token
  win = (rr // window) * (w // window) + cc // window
  lab = region[rr, cc]
  win, lab = win.reshape(-1), lab.reshape(-1)
  return (win[:, None] == win[None, :]) & (lab[:, None] == lab[None, :])


@pytest.mark.parametrize("grid", [(8, 8), (8, 12)])
def test_swin_windows_are_swins_shifted_windows(grid):
  h, w = grid
  for shift in (0, 2):
    index, valid, slot = window_partition(grid, 4, shift)
    window_of = slot // 16  # each token's window
    assert sorted(index[valid].tolist()) == list(range(h * w))  # every token in exactly one window
    mine = window_of[:, None] == window_of[None, :]
    if shift == 0:
      reference = ((np.arange(h * w) // w // 4) * (w // 4) + np.arange(h * w) % w // 4)
      np.testing.assert_array_equal(mine, reference[:, None] == reference[None, :])
    else:
      np.testing.assert_array_equal(mine, swin_cyclic_attends(h, w, 4, shift))


def test_masked_swin_never_sees_the_removed_tokens():
  swin = MaskedSwin((4, 6), num_layers=2, num_heads=2, window=4)
  tokens = jax.random.normal(jax.random.key(0), (2, 24, 8))
  noise = jax.random.uniform(jax.random.key(1), (2, 24))
  params = swin.init(jax.random.key(2), tokens)
  out, aux = swin.apply(params, tokens, 0.5, noise_BxL=noise)
  changed = jnp.where(aux["mask"][:, :, None] > 0, 100.0, tokens)  # new content only where removed
  out2, _ = swin.apply(params, changed, 0.5, noise_BxL=noise)
  np.testing.assert_allclose(out, out2, atol=1e-6)
  assert aux["visible"].shape == (2, 12, 8) and float(aux["mask"].sum()) == 24.0
  full, _ = swin.apply(params, tokens)
  assert not np.allclose(full, out, atol=1e-3)


def layer_norm(x, scale, bias, eps=1e-6):
  mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
  return (x - mean) / np.sqrt(var + eps) * scale + bias


def test_gpt_block_matches_a_numpy_reference_and_drops_out_only_with_an_rng():
  block = GPTBlock(num_heads=2, mlp_ratio=4.0, dropout=0.5)
  x = np.asarray(jax.random.normal(jax.random.key(0), (1, 6, 8)), np.float64)
  params = block.init(jax.random.key(1), jnp.asarray(x, jnp.float32))
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
  dense = lambda v, name: v @ p[name]["kernel"] + p[name]["bias"]
  y = layer_norm(x, p["ln1"]["scale"], p["ln1"]["bias"])
  q, k, v = (dense(y, n).reshape(1, 6, 2, 4) for n in ("query", "key", "value"))
  logits = np.einsum("bqhd,bkhd->bhqk", q, k) / 2.0
  weights = np.exp(logits - logits.max(-1, keepdims=True))
  weights /= weights.sum(-1, keepdims=True)
  x1 = x + dense(np.einsum("bhqk,bkhd->bqhd", weights, v).reshape(1, 6, 8), "proj")
  y = np.maximum(dense(layer_norm(x1, p["ln2"]["scale"], p["ln2"]["bias"]), "mlp_in"), 0.0)  # ReLU, as TransFuser
  reference = x1 + dense(y, "mlp_out")
  out = block.apply(params, jnp.asarray(x, jnp.float32))
  np.testing.assert_allclose(np.asarray(out), reference, rtol=1e-4, atol=1e-5)
  np.testing.assert_array_equal(out, block.apply(params, jnp.asarray(x, jnp.float32)))
  dropped = block.apply(params, jnp.asarray(x, jnp.float32), rngs={"dropout": jax.random.key(3)})
  assert not np.allclose(dropped, out)

  fusion = GPTFusion((2, 4), (2, 2), num_layers=1, num_heads=2)
  image, bev = jnp.ones((1, 4, 8, 8)), jnp.zeros((1, 4, 4, 8))
  variables = fusion.init(jax.random.key(4), image, bev)
  image_out, bev_out, aux = fusion.apply(variables, image, bev)
  assert image_out.shape == image.shape and bev_out.shape == bev.shape and aux["tokens"].shape == (1, 12, 8)
  assert not np.any(variables["params"]["position_embedding"])  # TransFuser's zeros init


def test_bad_variant_configs_and_calls_name_the_problem(tiny_config):
  with pytest.raises(ConfigError, match="model.late_fusion must be 'cnn'"):
    get_config("tiny", "transfuser", ["model.late_fusion=vit_shared"])
  with pytest.raises(ConfigError, match="gpt_image_anchors"):
    get_config("tiny", "transfuser", ["model.gpt_image_anchors=(2, 8)"])
  with pytest.raises(ConfigError, match="model.architecture"):
    get_config("tiny", overrides=["model.architecture=transfusr"])
  inputs = random_sensor_input(jax.random.key(0), tiny_config, 1)
  transfuser = build_model(get_config("tiny", "transfuser"))
  with pytest.raises(ValueError, match="ViT late fusion"):
    jax.eval_shape(lambda x: transfuser.init({"params": jax.random.key(0), "masking": jax.random.key(1)}, x, 0.5), inputs)
  with pytest.raises(ValueError, match="build_model"):
    jax.eval_shape(lambda x: MaskFuser(get_config("tiny", "transfuser")).init(jax.random.key(0), x), inputs)


@pytest.fixture(scope="module")
def fast_compiles():
  """XLA's optimisations off for this module's compiles: they only have to run once."""
  before = jax.config.read("jax_disable_most_optimizations")
  jax.config.update("jax_disable_most_optimizations", True)
  yield
  jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="module")
def tiny_frames():
  return random_batch(jax.random.key(0), get_config("tiny"), 2)


@pytest.mark.slow(seconds=35)
@pytest.mark.parametrize("variant", UNIQUE_VARIANTS)
def test_variant_trains_one_step(variant, fast_compiles, tiny_frames, host_params):
  """Forward and backward through the training objective in one compile: finite, and both inputs reach the loss.

  The tiny preset with a 1-layer ViT (a test-sized config: every variant's
  blocks, fewer repeats of them); parameters from `host_params`.
  """
  config = get_config("tiny", variant, overrides=["model.vit_layers=1"])
  model = build_model(config)
  inputs, labels = tiny_frames
  masked = config.model.late_fusion != "cnn"
  ratio = 0.5 if masked else 0.0
  rngs = {"params": jax.random.key(1), "masking": jax.random.key(2)}
  params = host_params(jax.eval_shape(lambda x: model.init(rngs, x, ratio, masked), inputs))

  @jax.jit
  def step(params, inputs, labels):
    (loss, (terms, _, _)), grads = jax.value_and_grad(objective, has_aux=True)(
        params, model, inputs, labels, jax.random.key(3), ratio, masked)
    return loss, terms, grads

  loss, terms, grads = jax.device_get(step(params, inputs, labels))
  assert np.isfinite(loss) and all(np.isfinite(v) for v in terms.values()), terms
  assert ("reconstruction_image" in terms) == masked
  assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
  stem = grads["params"]["image_stem"]["conv"]["kernel"]
  assert np.abs(stem).sum() > 0  # the camera reaches the loss
  if config.model.modalities == "camera_lidar":
    assert np.abs(grads["params"]["lidar_stem"]["conv"]["kernel"]).sum() > 0
