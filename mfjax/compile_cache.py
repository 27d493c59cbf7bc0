"""The entry points' on-disk cache of compiled programs (JAX's persistent compilation cache).

    from mfjax import compile_cache
    compile_cache.enable()          # runs/jax_cache (or $MFJAX_COMPILE_CACHE); returns the directory in use
    compile_cache.enable("off")     # no cache

On a 2-core CPU each of the `cpu` preset's heavy programs takes tens of
seconds to compile: a training run's initialiser, update and in-loop
programs, and a closed-loop evaluation's loop once per batch width (the
pool's width, then each width it compacts to; a `longset6` evaluation at
4 mask ratios compiles four). A study compiles the same programs again in
every cell of a row and in every resumed session. With the cache, JAX
writes each program that took at least `jax_persistent_cache_min_compile_time_secs`
(JAX's default, 1 s) to compile into the directory and reads it back the
next time the same program is compiled: same StableHLO, jax and jaxlib
versions, backend and devices, `XLA_FLAGS` and compile options (JAX's own
cache key). A cached program is the compiled executable itself, so it
computes exactly what a fresh compile does. Measured in BUILD_NOTES
("The compilation cache").

The entry points that train or drive (`experiments.pretrain`, `.train`,
`.record_dataset`, `.closed_loop`, `.open_loop`, `.study`, `.evaluate_expert`) call
`enable(args.compile_cache)` before they compile anything; their
`--compile_cache DIR|off` flag picks it. The benchmarks do not: they time
compiles, or runs that include them. JAX does not bound the directory's
size (a `longset6` evaluation of the `cpu` model adds 9 programs, 17 MB);
deleting it, or any file in it, only costs recompiles. JAX checks what it reads: an entry it cannot
decompress or load is warned about and compiled again, never run.
"""

from __future__ import annotations

import os
from typing import Optional

import jax
from jax.experimental.compilation_cache import compilation_cache as _jax_cache

DEFAULT_DIR = os.path.join("runs", "jax_cache")  # relative to the working directory, as the runs' own outputs
ENV_VAR = "MFJAX_COMPILE_CACHE"  # a directory, or "off"
OFF = "off"


def resolve(directory: Optional[str] = None) -> Optional[str]:
  """The cache directory `enable(directory)` uses, or None for no cache.

  `directory` wins when given ('off': none). Else `$MFJAX_COMPILE_CACHE`
  ('off': none), else a directory already set for JAX
  (`JAX_COMPILATION_CACHE_DIR` or `jax.config`; the test suite sets one),
  else `DEFAULT_DIR`.
  """
  for choice in (directory, os.environ.get(ENV_VAR) or None):
    if choice is not None:
      if not choice.strip():
        raise ValueError(f"the compilation cache directory is empty; give a directory or {OFF!r}")
      return None if choice.strip().lower() == OFF else choice
  return jax.config.jax_compilation_cache_dir or DEFAULT_DIR


def enable(directory: Optional[str] = None) -> Optional[str]:
  """Turns JAX's persistent compilation cache on at `resolve(directory)` (off for None); returns that directory.

  Takes effect for every later compile in the process, also after earlier
  ones (JAX decides whether to use a cache at its first compile; this
  resets that decision).
  """
  path = resolve(directory)
  if path is not None:
    os.makedirs(path, exist_ok=True)
  if path != jax.config.jax_compilation_cache_dir or (path is not None) != jax.config.jax_enable_compilation_cache:
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_enable_compilation_cache", path is not None)
    _jax_cache.reset_cache()
  return path
