"""XLA compile options for mfjax's heavy programs: on XLA CPU, only dots go to YNNPACK.

    from mfjax import compile_options
    step = compile_options.jit(fn, donate_argnums=0)   # jax.jit(fn, compiler_options=compiler_options(), ...)

XLA CPU hands dots, convolutions, elementwise chains and reductions to the
YNNPACK library by default (`xla_cpu_experimental_ynn_fusion_type`). At
mfjax's CPU presets many of those kernels are slow (the trunks'
convolution weight gradients, the normalisation sums), so the training
update, the in-loop collect and sample programs and the closed-loop
programs are compiled with YNNPACK for single dots only
(`LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT`); XLA's own emitters do the rest. It
changes which kernels run, not what they compute (float rounding aside).
Measured in BUILD_NOTES ("XLA CPU's YNNPACK fusions").

The options are XLA CPU's: on any other backend `compiler_options()` is
None. They are not applied either when `XLA_FLAGS` already sets
`xla_cpu_experimental_ynn_fusion_type` (that choice wins), or when the
environment variable `MFJAX_XLA_OPTIONS=xla` asks for XLA's defaults
(the test suite does: its -O0 programs compile slower with the option, and
compiling is a third of the suite's time). Both are read when
a program is built (`jit`), not when it runs; `choose('xla')` (a context
manager) overrides them for the programs built inside it, so a benchmark
can time both settings in one process.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any, Optional

import jax

ENV_VAR = "MFJAX_XLA_OPTIONS"  # "xla": XLA's defaults; unset or "mfjax": the options below on CPU
CHOICES = ("mfjax", "xla")
YNN_FLAG = "xla_cpu_experimental_ynn_fusion_type"
CPU_OPTIONS: dict[str, str] = {YNN_FLAG: "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
_CHOSEN: list[str] = []  # the innermost `choose` block's choice last


@contextlib.contextmanager
def choose(choice: str) -> Iterator[None]:
  """Programs built inside the block get `choice`'s options ('mfjax' or 'xla'), whatever MFJAX_XLA_OPTIONS says."""
  if choice not in CHOICES:
    raise ValueError(f"compile options {choice!r}: expected one of {CHOICES}")
  _CHOSEN.append(choice)
  try:
    yield
  finally:
    _CHOSEN.pop()


def compiler_options(backend: Optional[str] = None) -> Optional[dict[str, str]]:
  """The compile options mfjax's heavy programs get on `backend` (default: JAX's default backend), or None."""
  choice = _CHOSEN[-1] if _CHOSEN else os.environ.get(ENV_VAR, "mfjax")
  if choice not in CHOICES:
    raise ValueError(f"{ENV_VAR}={choice!r}: expected 'mfjax' (mfjax's compile options) or 'xla' (XLA's defaults)")
  if choice == "xla" or YNN_FLAG in os.environ.get("XLA_FLAGS", ""):
    return None
  if (backend or jax.default_backend()) != "cpu":
    return None
  return dict(CPU_OPTIONS)


def key() -> tuple:
  """A hashable form of `compiler_options()`, for caches of built programs."""
  return tuple(sorted((compiler_options() or {}).items()))


def jit(fun: Callable, **kwargs: Any):
  """`jax.jit(fun, **kwargs)` compiled with `compiler_options()` (read now, at build time)."""
  if "compiler_options" in kwargs:
    raise TypeError("compile_options.jit sets compiler_options itself; call jax.jit to pass your own")
  return jax.jit(fun, compiler_options=compiler_options(), **kwargs)
