"""Small timing helpers shared by the benchmark scripts in experiments/.

The machine is shared and noisy: report medians of repeated runs and ratios
measured in the same process (e.g. against `matmul_peak_flops`), never single
timings.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def block(tree: Any) -> Any:
  """Waits for every array in `tree`."""
  return jax.tree.map(lambda x: x.block_until_ready() if hasattr(x, "block_until_ready") else x, tree)


def time_calls(fn: Callable[..., Any], *args: Any, repeats: int = 5, warmup: int = 1) -> list[float]:
  """Wall seconds of `repeats` calls of fn(*args), after `warmup` untimed calls (compilation)."""
  for _ in range(warmup):
    block(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    block(fn(*args))
    times.append(time.perf_counter() - start)
  return times


def median(values: list[float]) -> float:
  return statistics.median(values)


def compile_with_flops(jitted: Any, *args: Any) -> tuple[Any, float]:
  """Compiles a jitted function for `args` once; returns (the compiled callable, the FLOPs XLA counts).

  Time the returned callable: calling `jitted` itself would compile again.
  """
  compiled = jitted.lower(*args).compile()
  analysis = compiled.cost_analysis()
  if isinstance(analysis, list):  # older jax returned one dict per device
    analysis = analysis[0] if analysis else {}
  return compiled, float((analysis or {}).get("flops", 0.0))


def compiled_flops(jitted: Any, *args: Any) -> float:
  """FLOPs XLA counts for one call of a jitted function (0 if the backend does not say)."""
  return compile_with_flops(jitted, *args)[1]


def matmul_peak_flops(size: int = 2048, repeats: int = 7, dtype=jnp.float32) -> float:
  """Measured FLOP/s of a square fp32 matmul: this machine's practical peak, in this process."""
  a = jax.random.normal(jax.random.key(0), (size, size), dtype)
  b = jax.random.normal(jax.random.key(1), (size, size), dtype)
  matmul = jax.jit(lambda x, y: x @ y)
  return 2.0 * size**3 / median(time_calls(matmul, a, b, repeats=repeats, warmup=2))
