"""Damage reaches the network: token masking at test time is MAE's, pillars see LiDAR damage, TransFuser refuses tokens.

Tiny preset, one jitted forward per network, shared through module fixtures.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.encodings import bev_histogram, num_tokens
from mfjax.eval import ModelAgent
from mfjax.eval.sensing import route_damage, token_segments
from mfjax.models import build_model
from mfjax.sensors.damage import keep_from_noise
from mfjax.synthetic import random_batch

RATIO = 0.5


@pytest.fixture(scope="module")
def token_model(tiny_state):
  config = get_config("tiny")
  inputs, _ = random_batch(jax.random.key(0), config, 2)
  return config, inputs, tiny_state.params


def test_test_time_token_masking_is_mae_masking_and_its_attention_is_sown(token_model, tmp_path):
  """token_keep (traced count, every token encoded, attention to visible keys) = MAE's removal at a static ratio."""
  from mfjax.viz.attention import (averaged_attention, default_queries, frame_set_attention, joint_attention,
                                   plot_attention, plot_situations)

  config, inputs, params = token_model
  model = build_model(config)
  noise = jax.random.uniform(jax.random.key(4), (2, num_tokens(config)))
  keep = jax.jit(keep_from_noise, static_argnums=2)(noise, jnp.float32(RATIO), token_segments(config))  # [B, N]
  attention, predictions = joint_attention(config, params, inputs, keep)  # the sown path, with token_keep
  expected, _ = jax.jit(lambda p, x, n: model.apply(p, x, RATIO, mask_noise=n))(params, inputs, noise)
  for name in ("waypoints", "depth", "bev"):  # the waypoint GRU, image and BEV heads all read the restored tokens
    np.testing.assert_allclose(np.asarray(getattr(predictions, name)), np.asarray(getattr(expected, name)), atol=2e-5)

  # The shared ViT's head-averaged attention: [B, layers, N, N], rows sum to 1, removed keys get exactly 0.
  n = num_tokens(config)
  attention = np.asarray(attention)
  assert attention.shape == (2, config.model.vit_layers, n, n)
  np.testing.assert_allclose(attention.sum(-1), 1.0, atol=1e-5)
  removed = ~np.asarray(keep)[:, None, None, :].repeat(n, 2).repeat(config.model.vit_layers, 1)
  np.testing.assert_array_equal(attention[removed], 0.0)
  path = plot_attention(config, np.asarray(inputs.image[0]), np.asarray(inputs.lidar_bev[0]), attention[0, -1],
                        default_queries(config), str(tmp_path / "attention.png"))
  assert (tmp_path / "attention.png").stat().st_size > 1000 and path.endswith("attention.png")
  # The paper's figure averages over the queries: what each key receives, [B, N], a distribution over the keys
  # with nothing on the removed ones.
  received = averaged_attention(attention[:, -1])
  np.testing.assert_allclose(received, attention[:, -1].mean(1), rtol=1e-6)
  np.testing.assert_allclose(received.sum(-1), 1.0, atol=1e-5)
  np.testing.assert_array_equal(received[~np.asarray(keep)], 0.0)
  path = plot_situations(config, inputs, attention[:, -1], predictions, ["red light", "straight"],
                         str(tmp_path / "situations.png"), "title")
  assert (tmp_path / "situations.png").stat().st_size > 10_000
  # A frame set of any length in minibatches of 2 (the last padded; the program above, so no compile): frames 0, 1, 0.
  frames = jax.tree.map(lambda x: np.concatenate([np.asarray(x), np.asarray(x)[:1]]), inputs)
  full, full_predictions = joint_attention(config, params, inputs)
  chunked, chunked_predictions = frame_set_attention(config, params, frames, block=-1, batch=2)
  np.testing.assert_array_equal(chunked, np.asarray(full)[[0, 1, 0], -1])
  np.testing.assert_array_equal(chunked_predictions.waypoints, np.asarray(full_predictions.waypoints)[[0, 1, 0]])


def test_agent_token_damage_keeps_the_ratios_count_per_route(token_model):
  config, inputs, _ = token_model
  keys = jax.random.split(jax.random.key(9), 2)
  out, _, _, keep = jax.jit(lambda k, x, r: route_damage(k, x, r, "token", config))(keys, inputs, jnp.array([0.0, 0.75]))
  n = num_tokens(config)
  assert np.asarray(keep).sum(1).tolist() == [n, int(n * 0.25)]
  np.testing.assert_array_equal(np.asarray(out.image), np.asarray(inputs.image))  # sensors intact


def test_token_damage_is_refused_for_networks_without_tokens():
  with pytest.raises(ValueError, match="joint tokens of a token model"):
    ModelAgent(get_config("tiny", "transfuser"), damage="token")
  with pytest.raises(ValueError, match="nothing would be visible"):
    ModelAgent(get_config("tiny"), damage="token").check_ratios([0.99])
  with pytest.raises(ValueError, match="damage must be one of"):
    ModelAgent(get_config("tiny"), damage="blur")
  ModelAgent(get_config("tiny", "transfuser"), damage="camera_drop").check_ratios([0.99])  # sensor modes apply


def test_pillar_encoder_sees_lidar_damage(host_params):
  """With lidar.encoder=pillars, blanked patches lose their points, and the waypoints change."""
  config = get_config("tiny", overrides=["lidar.encoder=pillars"])
  inputs, _ = random_batch(jax.random.key(0), config, 1)
  points = np.asarray(inputs.lidar_points).copy()
  points[..., 0] = np.abs(points[..., 0]) % 32.0  # in the grid's 0-32 m
  points[..., 1] = np.clip(points[..., 1], -15.9, 15.9)
  inputs = inputs.replace(lidar_points=jnp.asarray(points))
  inputs = inputs.replace(lidar_bev=jax.jit(bev_histogram, static_argnums=2)(inputs.lidar_points, inputs.lidar_valid,
                                                                            config.lidar))
  model = build_model(config)
  params = host_params(jax.eval_shape(lambda x: model.init(jax.random.key(1), x), inputs))

  @jax.jit
  def four(inputs, keys):
    batch = [inputs]
    for damage in ("patch_lidar", "lidar_drop"):
      batch.append(route_damage(keys, inputs, jnp.array([RATIO]), damage, config)[0])
    # The BEV histogram alone blanked (points intact): the pillar net does not read it, so nothing changes.
    batch.append(inputs.replace(lidar_bev=jnp.zeros_like(inputs.lidar_bev)))
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *batch)

  stacked = four(inputs, jax.random.split(jax.random.key(3), 1))
  assert int(stacked.lidar_valid[1].sum()) < int(stacked.lidar_valid[0].sum()) and not stacked.lidar_valid[2].any()
  waypoints = np.asarray(jax.jit(lambda p, x: model.apply(p, x)[0].waypoints)(params, stacked))
  assert np.abs(waypoints[1] - waypoints[0]).max() > 1e-4  # patch_lidar reached the pillars
  assert np.abs(waypoints[2] - waypoints[0]).max() > 1e-4  # so did the empty LiDAR
  np.testing.assert_allclose(waypoints[3], waypoints[0], atol=1e-6)


def test_closed_loop_cli_names_bad_damage_modes(capsys):
  from experiments import closed_loop

  with pytest.raises(SystemExit) as exit:
    closed_loop.main(["--damage", "patch,mud"])
  assert exit.value.code == 2 and "camera_drop" in capsys.readouterr().err  # the choices are listed
