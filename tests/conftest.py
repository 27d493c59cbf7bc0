"""Shared test setup: strict numpy-style rank promotion, float32, tiny configs."""

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="session")
def tiny_config():
  from mfjax.configs import get_config

  return get_config("tiny")


@pytest.fixture(scope="session")
def paper_config():
  from mfjax.configs import get_config

  return get_config("paper")
