"""Shared test setup: XLA CPU compile flags, strict rank promotion, a compilation cache, tiny configs.

The suite is dominated by XLA CPU compiles of small programs, so tests run
with XLA's cheapest backend settings (`TEST_XLA_FLAGS`: LLVM at -O0, no
expensive LLVM passes). They change how fast code is generated, not what it
computes; subprocess tests get them from the `subprocess_env` fixture.
"""

import os
import tempfile

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
# Read by XLA when the CPU backend starts, i.e. at the first computation: before any test runs.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
# Identical programs compiled by different tests (each training run builds its
# own closures) are read back from a persistent cache shared by the pytest-xdist
# workers of one run (same PYTEST_XDIST_TESTRUNUID) and fresh for every run.
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID")
_CACHE = os.environ.get("MFJAX_TEST_JAX_CACHE") or (
    os.path.join(tempfile.gettempdir(), f"mfjax_jax_cache_{_RUN}") if _RUN else tempfile.mkdtemp(prefix="mfjax_jax_cache_"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session")
def subprocess_env():
  """env(xla_flags='') -> the environment for a subprocess test: this one's, the cache shared, `xla_flags` added."""

  def env(xla_flags: str = "") -> dict:
    return dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=_CACHE,
                JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
                XLA_FLAGS=f"{os.environ['XLA_FLAGS']} {xla_flags}".strip())

  return env


@pytest.fixture(scope="session")
def tiny_config():
  from mfjax.configs import get_config

  return get_config("tiny")


@pytest.fixture(scope="session")
def paper_config():
  from mfjax.configs import get_config

  return get_config("paper")


def pytest_collection_modifyitems(config, items):
  """Files with slow tests first, so that the long ones start early on the xdist workers (order otherwise kept)."""
  slow_files = {item.path for item in items if item.get_closest_marker("slow")}
  items.sort(key=lambda item: item.path not in slow_files)
