"""Stage 1 as the paper: the pretraining objectives, the pretraining behaviour, token targets, and dropout in training.

Cheap by construction: loss terms on small hand-made arrays, the update's
metric keys and shapes by `jax.eval_shape` / `jax.make_jaxpr` (traced, never
compiled), the behaviour policy on a hand-made env state.
"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.configs import get_config
from mfjax.losses import PERCEPTION_TERMS, RECONSTRUCTION_TERMS, SUPERVISED_TERMS, stage_terms, total_loss
from mfjax.types import Labels, Predictions

B, S, T = 2, 4, 4  # batch, label grid side, waypoints


def _fake(rng, reconstruct=True):
  """Predictions and labels of every term, small shapes, and reconstruction targets + masks."""
  r = np.random.default_rng(rng)
  f = lambda *shape: jnp.asarray(r.normal(size=shape), jnp.float32)  # noqa: E731
  pred = Predictions(waypoints=f(B, T, 2), depth=jax.nn.sigmoid(f(B, S, S)), semantics=f(B, S, S, 7), bev=f(B, S, S, 3),
                     heatmap=f(B, S, S), yaw_class=f(B, S, S, 12), box_regression=f(B, S, S, 5),
                     reconstruction_image=f(B, 3, 6) if reconstruct else None,
                     reconstruction_lidar=f(B, 2, 4) if reconstruct else None)
  centres = jnp.zeros((B, S, S)).at[:, 1, 2].set(1.0)
  labels = Labels(waypoints=f(B, T, 2), depth=jax.nn.sigmoid(f(B, S, S)), semantics=jnp.asarray(r.integers(0, 7, (B, S, S))),
                  bev=jnp.asarray(r.integers(0, 3, (B, S, S))), heatmap=jnp.maximum(jax.nn.sigmoid(f(B, S, S)), centres),
                  yaw_class=jnp.asarray(r.integers(0, 12, (B, S, S))), box_regression=f(B, S, S, 5), center_mask=centres)
  targets = (f(B, 3, 6), f(B, 2, 4))
  masks = (jnp.asarray([[1, 0, 1], [1, 1, 0]], jnp.float32), jnp.asarray([[1, 0], [0, 1]], jnp.float32))
  return pred, labels, targets, masks


def test_stage_terms_name_each_objective():
  loss = get_config("tiny").loss
  assert loss.pretrain_objective == "paper"  # the default is the paper's stage 1
  assert stage_terms("pretrain", loss) == RECONSTRUCTION_TERMS + PERCEPTION_TERMS
  assert "waypoints" not in stage_terms("pretrain", loss)
  assert stage_terms("pretrain", loss.__class__(pretrain_objective="all")) == RECONSTRUCTION_TERMS + SUPERVISED_TERMS
  assert stage_terms("pretrain", loss.__class__(pretrain_objective="reconstruction")) == RECONSTRUCTION_TERMS
  assert stage_terms("imitation", loss) == SUPERVISED_TERMS
  with pytest.raises(ValueError, match="stage"):
    stage_terms("finetune", loss)
  from mfjax.configs import ConfigError

  with pytest.raises(ConfigError, match="loss.pretrain_objective"):
    get_config("tiny", overrides=["loss.pretrain_objective='labels'"])


@pytest.mark.parametrize("objective", ["paper", "all", "reconstruction"])
def test_pretraining_loss_reads_only_the_labels_of_its_objective(objective):
  loss = get_config("tiny", overrides=[f"loss.pretrain_objective='{objective}'"]).loss
  include = stage_terms("pretrain", loss)
  pred, labels, targets, masks = _fake(0)
  total, terms = total_loss(pred, labels, targets, masks, loss, include=include)
  assert set(terms) - {"total"} == set(include)
  np.testing.assert_allclose(total, sum(getattr(loss, k) * terms[k] for k in include), rtol=1e-6)
  everything = total_loss(pred, labels, targets, masks, loss)[1]
  for name in include:  # the same value as without the filter
    np.testing.assert_allclose(terms[name], everything[name], rtol=1e-6)
  # Replace one label field at a time: the total moves exactly when that field's term is included.
  other = _fake(1)[1]
  uses = {"waypoints": ("waypoints",), "depth": ("depth",), "bev": ("bev",), "heatmap": ("detection_heatmap",)}
  for field, names in uses.items():
    changed = total_loss(pred, labels.replace(**{field: getattr(other, field)}), targets, masks, loss, include=include)[0]
    assert (float(changed) != float(total)) == any(n in include for n in names), (objective, field)
  if objective == "reconstruction":  # no labels at all gives the same loss
    np.testing.assert_allclose(total_loss(pred, None, targets, masks, loss, include=include)[0], total, rtol=1e-6)


@pytest.fixture(scope="module")
def tiny_update_shapes():
  """metrics of one pretraining update per objective / target, by eval_shape (traced only)."""
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch
  from mfjax.train import create_train_state, make_optimizer
  from mfjax.train.step import make_update_fn

  def shapes(*overrides, stage="pretrain"):
    config = get_config("tiny", overrides=list(overrides))
    model, optimizer = build_model(config), make_optimizer(config.optimizer, 4)
    inputs, labels = random_batch(jax.random.key(0), config, 2)
    state = jax.eval_shape(lambda: create_train_state(model, optimizer, inputs, 0))
    update = make_update_fn(model, optimizer, stage)
    return jax.eval_shape(update, state, inputs, labels, jnp.arange(2, dtype=jnp.int32))[1]

  return shapes


def test_paper_pretraining_update_has_no_waypoint_term(tiny_update_shapes):
  metrics = tiny_update_shapes()
  assert set(RECONSTRUCTION_TERMS + PERCEPTION_TERMS) <= set(metrics) and "waypoints" not in metrics


def test_token_reconstruction_target_shapes_and_stop_gradient():
  from mfjax.encodings import token_grids
  from mfjax.models import build_model
  from mfjax.models.maskfuser import token_reconstruction_targets
  from mfjax.objective import objective
  from mfjax.synthetic import random_batch

  config = get_config("tiny", overrides=["model.reconstruction_target='tokens'"])
  model = build_model(config)
  inputs, labels = random_batch(jax.random.key(0), config, 2)
  params = jax.eval_shape(lambda: model.init({"params": jax.random.key(0), "masking": jax.random.key(1)}, inputs, 0.75, True))
  (ih, iw), (bh, bw) = token_grids(config)
  d = config.model.token_dim
  _, (terms, pred, aux) = jax.eval_shape(lambda p: objective(p, model, inputs, labels, jax.random.key(2), 0.75, True), params)
  assert pred.reconstruction_image.shape == (2, ih * iw, d) and pred.reconstruction_lidar.shape == (2, bh * bw, d)
  assert aux["patch_tokens"].shape == (2, ih * iw + bh * bw, d) and "reconstruction_image" in terms
  # The targets are the tokeniser's tokens, split by modality, and carry no gradient.
  tokens = jax.random.normal(jax.random.key(3), (2, ih * iw + bh * bw, d))
  image, bev = token_reconstruction_targets({"patch_tokens": tokens}, config)
  np.testing.assert_array_equal(jnp.concatenate([image, bev], axis=1), tokens)
  grad = jax.grad(lambda t: jnp.sum(token_reconstruction_targets({"patch_tokens": t}, config)[0] ** 2))(tokens)
  assert float(jnp.max(jnp.abs(grad))) == 0.0


def _fake_env(num, steer=0.0, throttle=0.5):
  done = jnp.zeros(num, jnp.float32)
  expert = jnp.tile(jnp.asarray([[steer, throttle, 0.0]], jnp.float32), (num, 1))
  return types.SimpleNamespace(done=done, info={"expert_action": expert},
                               pipeline_state=types.SimpleNamespace(ego=types.SimpleNamespace(speed=jnp.zeros(num))))


@pytest.mark.parametrize("stage", ["pretrain", "imitation"])
def test_noisy_pretraining_behaviour_moves_the_actions_by_the_noise_scale(stage):
  from mfjax.control import ControllerConfig, init_controller
  from mfjax.train.driving import BehaviourState, DrivingWorld

  noise = 0.2
  config = get_config("tiny", overrides=["rollout.pretrain_behaviour='noisy_expert'", f"rollout.pretrain_action_noise={noise}"])
  world = DrivingWorld(config, stage=stage)
  num = 4096
  state = BehaviourState(learner_drives=jnp.zeros(num, bool),
                         controller=jax.vmap(lambda _: init_controller(ControllerConfig()))(jnp.arange(num)))

  def act(done, expert, key):
    env = _fake_env(num)
    env.done, env.info["expert_action"] = done, expert
    return world.policy_fn(None, env, None, state, key)[0]

  env = _fake_env(num)
  actions = np.asarray(jax.jit(act)(env.done, env.info["expert_action"], jax.random.key(0)))
  delta = actions - np.asarray(env.info["expert_action"])
  if stage == "imitation":  # pretraining's behaviour does not leak into imitation (its action_noise is 0)
    assert np.array_equal(delta, np.zeros_like(delta))
    return
  # Steer from 0: clipping at +-1 is 5 sigma away, so the difference is the noise itself.
  assert abs(np.std(delta[:, 0]) / noise - 1.0) < 0.05  # 4.5 standard errors of a std from 4096 draws
  assert abs(np.mean(delta[:, 0])) < 4 * noise / np.sqrt(num)
  # Throttle from 0.5 is clipped to [0, 1]: the difference is clip(0.5 + n, 0, 1) - 0.5.
  expected_std = np.std(np.clip(0.5 + noise * np.random.default_rng(0).normal(size=10**6), 0, 1) - 0.5)
  assert abs(np.std(delta[:, 1]) / expected_std - 1.0) < 0.05
  assert np.array_equal(delta[:, 2], np.zeros(num))  # brake untouched
  assert config.rollout.behaviour("pretrain") == (0.0, noise) and config.rollout.behaviour("imitation") == (0.0, 0.0)
  dagger = get_config("tiny", overrides=["rollout.pretrain_behaviour='dagger'", "rollout.pretrain_dagger_beta=0.3"])
  assert dagger.rollout.behaviour("pretrain") == (0.3, 0.0)


def _random_ops(jaxpr) -> int:
  """Number of random-bit draws in a jaxpr, sub-jaxprs included."""
  count = 0
  for eqn in jaxpr.eqns:
    if eqn.primitive.name in ("random_bits", "threefry2x32"):
      count += 1
    for value in eqn.params.values():
      for sub in value if isinstance(value, (list, tuple)) else [value]:
        inner = getattr(sub, "jaxpr", sub)
        if hasattr(inner, "eqns"):
          count += _random_ops(inner)
  return count


@pytest.mark.parametrize("dropout", [0.0, 0.1])
def test_transfuser_training_step_draws_dropout_only_when_dropout_is_on(dropout):
  """The update hands TransFuser's GPT a 'dropout' rng from the step's key: random bits appear iff dropout > 0.

  (Imitation draws no other random numbers: no token masking, no masked augmentation.)
  """
  from mfjax.models import build_model
  from mfjax.synthetic import random_batch
  from mfjax.train import create_train_state, make_optimizer
  from mfjax.train.step import make_update_fn

  config = get_config("tiny", variant="transfuser", overrides=[f"model.gpt_dropout={dropout}"])
  model, optimizer = build_model(config), make_optimizer(config.optimizer, 4)
  inputs, labels = random_batch(jax.random.key(0), config, 2)
  state = jax.eval_shape(lambda: create_train_state(model, optimizer, inputs, 0))
  jaxpr = jax.make_jaxpr(make_update_fn(model, optimizer, "imitation"))(state, inputs, labels, jnp.arange(2, dtype=jnp.int32))
  draws = _random_ops(jaxpr.jaxpr)
  assert (draws > 0) == (dropout > 0), draws


def test_gpt_dropout_rng_changes_the_fusion_only_when_dropout_is_on():
  from mfjax.layers.gpt import GPTFusion

  image, bev = jnp.ones((2, 2, 8, 8)), jnp.ones((2, 4, 4, 8)) * 0.5
  image = image + jax.random.normal(jax.random.key(0), image.shape)
  for dropout in (0.0, 0.5):
    fusion = GPTFusion((1, 4), (2, 2), num_layers=1, num_heads=2, dropout=dropout)
    params = fusion.init(jax.random.key(1), image, bev)
    run = jax.jit(lambda key: fusion.apply(params, image, bev, rngs={"dropout": key})[0])
    a, b, a2 = run(jax.random.key(2)), run(jax.random.key(3)), run(jax.random.key(2))
    np.testing.assert_array_equal(a, a2)
    assert (not np.array_equal(a, b)) == (dropout > 0), dropout
