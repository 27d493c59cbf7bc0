"""Shared test setup: strict numpy-style rank promotion, a compilation cache, tiny configs."""

import os
import tempfile

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
# Identical programs compiled by different tests (each training run builds its
# own closures) are read back from a per-session persistent cache.
_CACHE = os.environ.get("MFJAX_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="mfjax_jax_cache_")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def tiny_config():
  from mfjax.configs import get_config

  return get_config("tiny")


@pytest.fixture(scope="session")
def paper_config():
  from mfjax.configs import get_config

  return get_config("paper")
