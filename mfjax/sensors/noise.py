"""Cheap counter-based noise for sensor effects (rain speckles, LiDAR range noise and dropout).

Per-pixel and per-ray noise from `jax.random` (threefry) costs more than the
whole renderer on a CPU, so sensors draw one 32-bit seed per frame from their
key and hash (seed, element index) with the murmur3 finaliser. The result is
a deterministic function of the key, uniform enough for visual and sensor
noise, and not meant for anything statistical.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def frame_seed(rng: jax.Array) -> jax.Array:
  """[] uint32 seed of one frame from a key."""
  return jax.random.bits(rng, (), jnp.uint32)


def hash_bits(seed: jax.Array, shape: tuple[int, ...], stream: int = 0) -> jax.Array:
  """32 random-looking bits (uint32) per element of `shape`, a function of (seed, stream, element index)."""
  size = 1
  for n in shape:
    size *= n
  x = jnp.arange(size, dtype=jnp.uint32) * jnp.uint32(0x9E3779B1) + seed + jnp.uint32((stream * 0x632BE5AB) & 0xFFFFFFFF)
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x85EBCA6B)
  x = x ^ (x >> 13)
  x = x * jnp.uint32(0xC2B2AE35)
  x = x ^ (x >> 16)
  return x.reshape(shape)


def hash_uniform(seed: jax.Array, shape: tuple[int, ...], stream: int = 0) -> jax.Array:
  """Uniform [0, 1) float32 noise of `shape`, a function of (seed, stream, element index)."""
  return (hash_bits(seed, shape, stream) >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


def hash_normalish(seed: jax.Array, shape: tuple[int, ...], stream: int = 0) -> jax.Array:
  """Zero-mean, unit-variance triangular noise (sum of two uniforms), float32 of `shape`."""
  a = hash_uniform(seed, shape, 2 * stream + 1)
  b = hash_uniform(seed, shape, 2 * stream + 2)
  return (a + b - 1.0) * 2.449489742783178  # sqrt(6): the variance of a + b - 1 is 1/6
