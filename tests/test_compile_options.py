"""mfjax's XLA compile options: only dots go to YNNPACK on CPU, and the switches that turn the options off."""

import re

import jax
import jax.numpy as jnp
import pytest
from jax.sharding import Mesh

from mfjax import compile_options
from mfjax.train import parallel


def _ynn_op_names(compiled_text: str) -> list[str]:
  """The op_name of every YNNPACK fusion in a compiled module's text."""
  names = []
  for line in compiled_text.splitlines():
    if '"kind":"__ynn_fusion"' in line and " fusion(" in line:
      match = re.search(r'op_name="([^"]*)"', line)
      names.append(match.group(1) if match else "")
  return names


def _dense_norm_sum(x, w, b):
  y = jax.nn.gelu(x @ w + b[None])  # a dot, a bias, an elementwise chain
  return (y - y.mean(-1, keepdims=True)).sum()  # two reductions


@pytest.fixture
def mfjax_options(monkeypatch):
  """The options as a user gets them (the suite itself runs with MFJAX_XLA_OPTIONS=xla, tests/conftest.py)."""
  monkeypatch.setenv(compile_options.ENV_VAR, "mfjax")
  monkeypatch.setenv("XLA_FLAGS", "")  # read at build time only: the running backend keeps the suite's flags


def test_on_cpu_only_single_dots_go_to_ynnpack(mfjax_options):
  args = (jnp.ones((512, 64)), jnp.ones((64, 128)), jnp.ones((128,)))
  default = _ynn_op_names(jax.jit(_dense_norm_sum).lower(*args).compile().as_text())
  if not any("reduce" in name for name in default):
    pytest.skip(f"this XLA sends no reduction to YNNPACK by default ({default}): nothing for the option to change")
  assert compile_options.compiler_options() == compile_options.CPU_OPTIONS
  ours = _ynn_op_names(compile_options.jit(_dense_norm_sum).lower(*args).compile().as_text())
  assert ours and all(name.endswith("dot_general") for name in ours), ours
  assert float(compile_options.jit(_dense_norm_sum)(*args)) == pytest.approx(float(jax.jit(_dense_norm_sum)(*args)),
                                                                           rel=1e-6)


def test_switches_keep_xlas_defaults(monkeypatch, mfjax_options):
  assert compile_options.compiler_options("cpu") == {"xla_cpu_experimental_ynn_fusion_type":
                                                     "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}
  assert compile_options.compiler_options("gpu") is None  # CPU options only
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type= --xla_cpu_enable_fast_math=false")
  assert compile_options.compiler_options("cpu") is None  # the user's own choice of the flag wins
  monkeypatch.setenv("XLA_FLAGS", "")
  monkeypatch.setenv(compile_options.ENV_VAR, "xla")
  assert compile_options.compiler_options("cpu") is None
  monkeypatch.setenv(compile_options.ENV_VAR, "fast")
  with pytest.raises(ValueError, match="MFJAX_XLA_OPTIONS='fast'"):
    compile_options.compiler_options("cpu")
  with pytest.raises(TypeError, match="compiler_options"):
    compile_options.jit(_dense_norm_sum, compiler_options={})


def test_the_shard_map_update_is_built_with_the_options(monkeypatch, mfjax_options):
  built = []
  monkeypatch.setattr(compile_options, "jit", lambda fn, **kw: built.append(fn.__name__) or jax.jit(fn, **kw))
  mesh = Mesh(jax.devices()[:1], (parallel.DATA_AXIS,))
  step = parallel.parallel_update(lambda state, inputs, labels, ids: (state, {"n": ids.sum()}), mesh, "shard_map")
  assert built == ["step"]
  state, metrics = step(jnp.zeros(()), jnp.ones((4, 2)), jnp.ones((4,)))
  assert int(metrics["n"]) == 6
