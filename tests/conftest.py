"""Shared test setup: a bytecode cache, XLA CPU compile flags, strict rank promotion, a compilation cache, tiny configs.

The suite is dominated by XLA CPU compiles of small programs, so tests run
with XLA's cheapest backend settings (`TEST_XLA_FLAGS`: XLA CPU's older
LLVM-IR fusion emitters instead of the MLIR ones, LLVM at -O0, no expensive
LLVM passes). They change how fast code is generated, not what it computes
(the tiny imitation update's new parameters are bit-identical either way);
subprocess tests get them from the `subprocess_env` fixture.
"""

import os
import sys
import tempfile

# Where the environment turns Python's bytecode cache off (PYTHONDONTWRITEBYTECODE, as this project's machines do),
# the suite keeps one anyway, outside the source trees (a mirror of their paths under the temporary directory). Else
# every process of a run (pytest, its workers, the subprocess tests; each writes nothing with the install's
# --no-compile) compiles jax, flax, brax, matplotlib and mfjax from source on import: 8.8 s of CPU against 3.8 s
# from the cache (BUILD_NOTES "Test suite speed"). The environment is passed on to the workers and subprocesses.
# Python checks each cached file against its source's size and time, so a stale one is compiled again.
if sys.dont_write_bytecode:
  sys.pycache_prefix = sys.pycache_prefix or os.path.join(tempfile.gettempdir(), "mfjax_pycache")
  sys.dont_write_bytecode = False
  os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
  os.environ["PYTHONPYCACHEPREFIX"] = sys.pycache_prefix

# The MLIR fusion emitters spend much of a compile uniquing MLIR attributes: the tiny imitation update compiled in
# 44.6 s with them and 10.2 s without, and ran in 251 against 225 ms (`python -m experiments.bench_compile_flags`).
TEST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0 "
                  "--xla_llvm_disable_expensive_passes=true")
# Read by XLA when the CPU backend starts, i.e. at the first computation: before any test runs.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()
# mfjax compiles its training and closed-loop programs with XLA CPU's YNNPACK limited to single dots
# (`mfjax.compile_options`): faster at XLA's -O3, but the tiny update compiles slower with it at the tests' -O0
# (BUILD_NOTES "XLA CPU's YNNPACK fusions"), and compiling is a third of the suite. So the suite, its workers
# and subprocesses keep XLA's defaults; tests/test_compile_options.py checks the options themselves.
os.environ["MFJAX_XLA_OPTIONS"] = "xla"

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


# Programs that run many model steps in one call (updates inside `lax.scan`) are compiled at -O1 instead: with the
# flags above, a scan of 10 tiny imitation updates compiled in 10.7 s at -O0 and ran 1.68 s an update, against 43.5 s
# and 0.22 s at -O1, so -O1 wins from about 23 steps on. One-shot programs stay at -O0: the update alone compiles in
# 10.2 s against 35.7 s at -O1 (`python -m experiments.bench_compile_flags`, BUILD_NOTES "Test suite speed").
LONG_RUN_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}


@pytest.fixture(scope="session")
def long_run_jit():
  """long_run_jit(fn, **jit_kwargs) -> `jax.jit(fn)` compiled at -O1 (see LONG_RUN_COMPILER_OPTIONS)."""

  def jit(fn, **kwargs):
    return jax.jit(fn, compiler_options=LONG_RUN_COMPILER_OPTIONS, **kwargs)

  return jit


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
def tiny_state(tiny_config):
  """The tiny preset's initial TrainState (params with the MAE decoder, AdamW state), key 0.

  From the initialiser `run_training` runs for the preset (`config_initialiser` on `example_inputs`), so the
  suite compiles the tiny network's initialiser once per worker and reads it back from the persistent cache
  after the first: tests that need some tiny parameters take these instead of compiling `model.init` again.
  """
  from mfjax.train.state import config_initialiser, example_inputs

  _, _, init, _ = config_initialiser(tiny_config)
  return init(example_inputs(tiny_config), jax.random.key(0))


@pytest.fixture(scope="session")
def tiny_sensor_env(tiny_config):
  """(reset, step) of 2 envs of the tiny world (every town) that observe through the tiny preset's sensors at
  25 % damage, labels in `info`, the expert on: `env.reset` and `env.step` jitted once for the session.

  The files that drive it (`tests/test_integration.py`, `tests/sensors/test_observe.py`) share one xdist work
  unit, `work_unit("tiny_sensor_env")`, so its reset and step (with the sensors: about 20 s of compiling) are
  traced and compiled once for both.
  """
  from mfjax.sensors import LabelsToInfo, SensorConfig, make_observation_fn
  from mfjax.sim import create_env, get_world_config

  world = get_world_config("tiny")
  sensors = SensorConfig(tiny_config, damage_ratio=0.25)
  env = LabelsToInfo(create_env(world, batch_size=2, split="all", observation_fn=make_observation_fn(sensors, world)))
  return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="session")
def host_params():
  """host_params(abstract, seed=0) -> parameters for an abstract param tree (`jax.eval_shape` of a Flax `init`),
  drawn with numpy: LeCun-normal kernels, unit scales, zero biases.

  For tests that need some parameters of a network other than the tiny preset's (`tiny_state`): Flax's own
  initialisers are traced by `eval_shape` but not compiled, and compiling them costs about as much as a forward
  and backward pass (the pillar-encoder network's initialiser: 26 s in the suite).
  """
  import numpy as np

  def draw_all(abstract, seed: int = 0):
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
      name = jax.tree_util.keystr(path[-1:])
      if "scale" in name:
        return np.ones(leaf.shape, leaf.dtype)
      if "bias" in name or leaf.ndim < 2:
        return np.zeros(leaf.shape, leaf.dtype)
      fan_in = int(np.prod(leaf.shape[:-1]))
      return (rng.standard_normal(leaf.shape) / np.sqrt(fan_in)).astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, abstract)

  return draw_all


@pytest.fixture(scope="session")
def paper_config():
  from mfjax.configs import get_config

  return get_config("paper")


def _work_unit(item) -> str:
  """The xdist work unit (`--dist loadgroup`) of a test: the name of its `work_unit` mark, else its file.

  Files whose tests run the same compiled programs in a process (the tiny preset's training programs, which
  `run_training` keeps per program config) mark themselves `pytestmark = pytest.mark.work_unit("tiny_training")`:
  one unit, on one worker, so that those programs are traced, lowered and compiled once for all of them.
  """
  marker = item.get_closest_marker("work_unit")
  if marker is not None:
    return marker.args[0]
  return item.path.relative_to(item.config.rootpath).as_posix()


def pytest_collection_modifyitems(config, items):
  """Work units of whole files (or of the files that share a `work_unit` mark), the costliest first.

  Each test gets the `xdist_group` mark of its unit (`_work_unit`), so `--dist loadgroup` (pyproject.toml) keeps a
  file's tests, its module fixtures and compiled functions on one worker. A unit's cost is the sum of its tests'
  `slow` markers' `seconds` (`@pytest.mark.slow(seconds=300)`: about what the test took in a run of the suite; 60
  where a slow test names none; 0 for other tests). Units go out costliest first, a longest-first schedule over
  the workers; order is otherwise kept (a unit's tests run in collection order, each file's in file order). xdist
  keeps this order only with `--no-loadscope-reorder` (pyproject.toml); by default it sends the units with the most
  tests first.
  """
  units = {item.nodeid: _work_unit(item) for item in items}
  cost: dict = {}
  for item in items:
    unit = units[item.nodeid]
    item.add_marker(pytest.mark.xdist_group(unit))
    marker = item.get_closest_marker("slow")
    cost[unit] = cost.get(unit, 0) + (marker.kwargs.get("seconds", 60) if marker is not None else 0)
  items.sort(key=lambda item: -cost[units[item.nodeid]])


# Where a test's time goes: with MFJAX_TEST_COMPILE_REPORT=FILE, each test appends one JSON line to FILE with its
# wall time, the CPU seconds of its worker and of the subprocesses it waited for (`cpu_s`: all threads, so up to
# the cores times the wall time), and JAX's own measurements while it ran (tracing, lowering to StableHLO, XLA
# compiles and their count, persistent-cache hits, and the name and seconds of each compile of 0.5 s or more, from
# JAX's dispatch log).
# `python -m experiments.suite_report FILE` sums them up.
_COMPILE_REPORT = os.environ.get("MFJAX_TEST_COMPILE_REPORT")
_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s", "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
           "/jax/core/compile/backend_compile_duration": "compile_s"}
_totals: dict = {}

if _COMPILE_REPORT:
  import json
  import logging
  import re
  import time

  def _on_duration(event, seconds, **kwargs):
    key = _EVENTS.get(event)
    if key:
      _totals[key] = _totals.get(key, 0.0) + seconds
      if key == "compile_s":
        _totals["compiles"] = _totals.get("compiles", 0) + 1

  def _on_event(event, **kwargs):
    if event == "/jax/compilation_cache/cache_hits":
      _totals["cache_hits"] = _totals.get("cache_hits", 0) + 1

  _programs: list = []  # [name, seconds] of this test's compiles of 0.5 s or more

  class _CompileLog(logging.Handler):
    def emit(self, record):
      m = re.match(r"Finished XLA compilation of (.*) in ([0-9.]+) sec", record.getMessage())
      if m and float(m.group(2)) >= 0.5:
        _programs.append([m.group(1), round(float(m.group(2)), 2)])

  # JAX logs every compile at DEBUG here; kept from the root logger so pytest's capture does not format them all.
  _dispatch_log = logging.getLogger("jax._src.dispatch")
  _dispatch_log.setLevel(logging.DEBUG)
  _dispatch_log.propagate = False
  _dispatch_log.addHandler(_CompileLog())

  def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system

  jax.monitoring.register_event_duration_secs_listener(_on_duration)
  jax.monitoring.register_event_listener(_on_event)

  @pytest.hookimpl(wrapper=True)
  def pytest_runtest_protocol(item, nextitem):
    _totals.clear()
    _programs.clear()
    start, cpu = time.perf_counter(), _cpu_seconds()
    try:
      return (yield)
    finally:
      row = {"test": item.nodeid, "wall_s": round(time.perf_counter() - start, 2),
             "cpu_s": round(_cpu_seconds() - cpu, 2), "worker": os.environ.get("PYTEST_XDIST_WORKER", "main")}
      row.update({k: round(v, 2) if isinstance(v, float) else v for k, v in _totals.items()})
      row["programs"] = list(_programs)
      with open(_COMPILE_REPORT, "a") as f:
        f.write(json.dumps(row) + "\n")


def pytest_collection_finish(session):
  """After collection (every library and test module imported): the collector's setting (`gc_setting`)."""
  from gc_setting import tune_collector

  tune_collector()
