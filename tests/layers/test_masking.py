import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfjax.layers import MaskedViT, num_kept, random_masking, restore_tokens


@pytest.mark.parametrize("length, ratio", [(174, 0.75), (12, 0.5), (10, 0.25), (7, 0.9)])
def test_random_masking_invariants(length, ratio):
  batch, dim = 3, 5
  tokens = jax.random.normal(jax.random.key(0), (batch, length, dim))
  visible, mask, ids_restore = random_masking(jax.random.key(1), tokens, ratio)
  len_keep = int(length * (1 - ratio))
  assert num_kept(length, ratio) == len_keep
  assert visible.shape == (batch, len_keep, dim)
  ids_restore = np.asarray(ids_restore)
  ids_shuffle = np.argsort(ids_restore, axis=1)
  # ids_restore inverts ids_shuffle.
  np.testing.assert_array_equal(np.take_along_axis(ids_shuffle, ids_restore, axis=1), np.tile(np.arange(length), (batch, 1)))
  # Exactly L - int(L (1 - r)) tokens are masked, and they are the ones not kept.
  mask = np.asarray(mask)
  np.testing.assert_array_equal(mask.sum(axis=1), length - len_keep)
  ids_keep = ids_shuffle[:, :len_keep]
  for b in range(batch):
    assert set(np.flatnonzero(mask[b] == 0)) == set(ids_keep[b])
  # visible == tokens[ids_keep].
  np.testing.assert_array_equal(np.asarray(visible), np.take_along_axis(np.asarray(tokens), ids_keep[:, :, None], axis=1))


def test_restore_puts_every_visible_token_back_and_fills_the_rest():
  tokens = jax.random.normal(jax.random.key(2), (2, 20, 4))
  visible, mask, ids_restore = random_masking(jax.random.key(3), tokens, 0.6)
  mask_token = jnp.full((4,), 7.0)
  restored = np.asarray(restore_tokens(visible, mask_token, ids_restore))
  keep = np.asarray(mask) == 0
  np.testing.assert_array_equal(restored[keep], np.asarray(tokens)[keep])
  np.testing.assert_array_equal(restored[~keep], 7.0)


def test_masking_is_random_per_key_and_per_sample():
  tokens = jnp.zeros((4, 50, 1))
  _, mask_a, _ = random_masking(jax.random.key(0), tokens, 0.5)
  _, mask_b, _ = random_masking(jax.random.key(1), tokens, 0.5)
  assert not np.array_equal(mask_a, mask_b)
  assert len({tuple(row) for row in np.asarray(mask_a)}) == 4


def test_bad_ratio_is_rejected():
  with pytest.raises(ValueError, match="mask_ratio"):
    random_masking(jax.random.key(0), jnp.zeros((1, 4, 2)), 1.0)


def test_nothing_leaks_from_masked_tokens():
  """d(encoder output) / d(masked token) is exactly zero; visible tokens do get gradient."""
  vit = MaskedViT(num_layers=2, num_heads=2)
  tokens = jax.random.normal(jax.random.key(0), (2, 12, 8))
  params = jax.jit(vit.init, static_argnums=2)({"params": jax.random.key(1), "masking": jax.random.key(2)}, tokens, 0.5)
  weights = jax.random.normal(jax.random.key(3), (2, 12, 8))

  def encoder_output(t):
    restored, aux = vit.apply(params, t, 0.5, rngs={"masking": jax.random.key(4)})
    return (restored * weights).sum(), aux["mask"]

  grad, mask = jax.jit(jax.grad(encoder_output, has_aux=True))(tokens)  # one compile, not one per op
  grad, mask = np.asarray(grad), np.asarray(mask)
  assert mask.sum() == 2 * (12 - 6)
  np.testing.assert_array_equal(grad[mask == 1], 0.0)
  assert np.all(np.abs(grad[mask == 0]).sum(axis=-1) > 0)


def test_masked_vit_params_do_not_depend_on_the_ratio():
  vit = MaskedViT(num_layers=1, num_heads=2)
  tokens = jnp.ones((1, 8, 8))
  a = jax.eval_shape(lambda t: vit.init({"params": jax.random.key(0), "masking": jax.random.key(0)}, t, 0.75), tokens)
  b = jax.jit(vit.init, static_argnums=2)({"params": jax.random.key(0)}, tokens, 0.0)
  assert jax.tree.map(lambda x: (x.shape, x.dtype), a) == jax.tree.map(lambda x: (x.shape, x.dtype), b)
  out, aux = jax.jit(vit.apply, static_argnums=2)(b, tokens, 0.0)
  assert np.asarray(aux["mask"]).sum() == 0 and out.shape == tokens.shape


def test_explicit_noise_fixes_the_mask_and_per_sample_noise_ignores_batch_position():
  from mfjax.layers import per_sample_noise

  tokens = jax.random.normal(jax.random.key(0), (4, 10, 3))
  noise = per_sample_noise(jax.random.key(5), jnp.arange(4), 10)
  _, mask_a, ids_a = random_masking(jax.random.key(1), tokens, 0.5, noise)
  _, mask_b, ids_b = random_masking(jax.random.key(2), tokens, 0.5, noise)
  np.testing.assert_array_equal(mask_a, mask_b)
  np.testing.assert_array_equal(ids_a, ids_b)
  # Sample 2's noise is the same whether it sits in a batch of 4 or alone in a shard of 2.
  np.testing.assert_array_equal(per_sample_noise(jax.random.key(5), jnp.arange(2, 4), 10)[0], noise[2])
  with pytest.raises(ValueError, match="noise has shape"):
    random_masking(jax.random.key(1), tokens, 0.5, noise[:, :5])
