"""mfjax.compile_cache: which directory the entry points' cache uses; it writes, reads and refuses entries."""

import contextlib
import os

import jax
import numpy as np
import pytest
from jax.experimental.compilation_cache import compilation_cache as jax_cache

from mfjax import compile_cache


@contextlib.contextmanager
def _jax_cache_restored():
  """Puts back the suite's cache directory, its size threshold and JAX's use of them (tests/conftest.py)."""
  saved = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs,
           jax.config.jax_enable_compilation_cache)
  try:
    yield
  finally:
    jax.config.update("jax_compilation_cache_dir", saved[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", saved[1])
    jax.config.update("jax_enable_compilation_cache", saved[2])
    jax_cache.reset_cache()


def test_the_directory_an_argument_the_environment_or_jax_names(monkeypatch):
  monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
  assert compile_cache.resolve("some/dir") == "some/dir"
  assert compile_cache.resolve("off") is None and compile_cache.resolve(" OFF ") is None
  with pytest.raises(ValueError, match="directory is empty"):
    compile_cache.resolve(" ")
  # Nothing given: the directory JAX already has (the suite's, tests/conftest.py), else runs/jax_cache.
  assert compile_cache.resolve(None) == jax.config.jax_compilation_cache_dir is not None
  with _jax_cache_restored():
    jax.config.update("jax_compilation_cache_dir", None)
    assert compile_cache.resolve(None) == os.path.join("runs", "jax_cache")
  monkeypatch.setenv(compile_cache.ENV_VAR, "from/env")
  assert compile_cache.resolve(None) == "from/env" and compile_cache.resolve("arg") == "arg"
  monkeypatch.setenv(compile_cache.ENV_VAR, "off")
  assert compile_cache.resolve(None) is None


def _program():
  """A new jitted function each call (so jit's in-memory cache misses) with the same program."""
  return jax.jit(lambda x: jax.numpy.sin(x) * 3.0 + 1.0)


def test_enabled_after_earlier_compiles_it_writes_reads_refuses_a_damaged_entry_and_turns_off(tmp_path):
  hits = []
  listener = lambda event, **kwargs: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None
  x = np.linspace(0.0, 1.0, 7, dtype=np.float32)
  jax.monitoring.register_event_listener(listener)
  with contextlib.ExitStack() as stack:
    stack.callback(jax.monitoring.unregister_event_listener, listener)
    stack.enter_context(_jax_cache_restored())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # this tiny program is cached too
    np.asarray(jax.jit(lambda x: x + 1.0)(x))  # a compile before enable(), as in the suite: enable() still takes effect
    assert compile_cache.enable(str(tmp_path / "cache")) == str(tmp_path / "cache")
    first = np.asarray(_program()(x))
    entries = sorted(os.listdir(tmp_path / "cache"))
    assert len(entries) >= 1 and not hits
    again = np.asarray(_program()(x))  # compiled again by jit, read back from the directory
    assert len(hits) == 1 and sorted(os.listdir(tmp_path / "cache")) == entries
    np.testing.assert_array_equal(again, first)
    # A damaged entry (a run killed while writing it) is not run: JAX warns and compiles the program again.
    for name in entries:
      path = tmp_path / "cache" / name
      path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.warns(UserWarning, match="Error reading persistent compilation cache entry"):
      np.testing.assert_array_equal(np.asarray(_program()(x)), first)
    assert compile_cache.enable("off") is None
    np.asarray(jax.jit(lambda x: x * 5.0)(x))  # a new program: neither read nor written
    assert len(hits) == 1 and sorted(os.listdir(tmp_path / "cache")) == entries
